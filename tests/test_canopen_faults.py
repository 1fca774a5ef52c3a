"""Every fault of a CANopen rig ends the tick it is seen, worded from CiA 301/402's error-code
classes, with the rig made safe: quick stop (then disable voltage at shutdown), the trigger low,
the amplitude zero; shutdown walks the drive to switch on disabled and the nodes to
pre-operational however the trial ended. The devices are tests/canopen_master_helpers.py's
in-process slaves; the loop is the real one (LoopRuntime on a virtual clock)."""

from __future__ import annotations

import struct
from collections.abc import Callable

import pytest
from canopen_master_helpers import STATUSWORDS, Bench, Trial, answered_rig, emcy_payload
from loop_helpers import ListRecorder

from hilctl.drivers.canopen.cia402 import Command, State
from hilctl.drivers.canopen.fault_words import emcy_words, error_words
from hilctl.drivers.interfaces import Fault, LifecycleState
from hilctl.runtime.manager import LoopRuntime
from hilctl.runtime.rt import VirtualClock
from hilctl.runtime.safety import SafetyLimits
from hilctl.virtual_env.hil import CouplingParams
from hilctl.virtual_env.params import ModelParams
from hilctl.virtual_env.params import Trial as HopTrial


@pytest.fixture
def trial():
    made: list[Trial] = []

    def make() -> Trial:
        made.append(Trial(Bench(with_master=False)))
        return made[-1]

    yield make
    for t in made:
        t.close()


def _io(bench: Bench, index: int, sub: int, fmt: str) -> int:
    return struct.unpack(fmt, bench.io_node.get_data(index, sub))[0]


def _statusword(word: int) -> Callable[[Bench], None]:
    def inject(bench: Bench) -> None:
        bench.drive_node.set_data(0x6041, 0, struct.pack("<H", word))
    return inject


def _emcy(node_id: int, code: int) -> Callable[[Bench], None]:
    def inject(bench: Bench) -> None:
        bench.syncs.emcy = (node_id, emcy_payload(code))
    return inject


def _tpdos_off(bench: Bench) -> None:
    bench.syncs.tpdos_on = False


def _io_reports_pre_operational(bench: Bench) -> None:
    bench.devices.send_message(0x702, bytes([0x7F]))  # its heartbeat, with the state byte


#: (injection, the tick after it the fault is seen, its flags, its words): a device's answer to
#: the SYNC of the tick after the injection is read at the next tick's read, a frame sent at once
#: at the next read
FAULTS = {
    "emcy from the drive": (
        _emcy(1, 0x2310), 2, Fault.DRIVE_FAULT | Fault.DEVICE,
        "EMCY 0x2310 from node 1 (drive): continuous over-current"),
    "emcy from the i/o node": (
        _emcy(2, 0x8130), 2, Fault.DEVICE,
        "EMCY 0x8130 from node 2 (io): life guard or heartbeat error"),
    "statusword fault bit": (
        _statusword(STATUSWORDS[State.FAULT]), 2, Fault.DRIVE_FAULT | Fault.DEVICE,
        "drive node 1 (drive) reports a fault: statusword 0x0218 (fault)"),
    "leaving operation enabled": (
        _statusword(STATUSWORDS[State.SWITCHED_ON]), 2, Fault.DRIVE_FAULT | Fault.DEVICE,
        "drive node 1 (drive) left operation enabled: statusword 0x0233 (switched on)"),
    "following error": (
        _statusword(STATUSWORDS[State.OPERATION_ENABLED] | 1 << 13), 2,
        Fault.DRIVE_FAULT | Fault.DEVICE,
        "following error: drive node 1 (drive) is more than 750 counts (750 µm) behind its "
        "target (statusword 0x2237 (operation enabled))"),
    "a node leaving nmt operational": (
        _io_reports_pre_operational, 1, Fault.DRIVE_FAULT | Fault.DEVICE,
        "node 2 (io) left NMT operational: its heartbeat reports pre-operational"),
    # the last TPDO is read at the tick after, then 5 ticks without: past 4
    "a tpdo missing for n ticks": (
        _tpdos_off, 6, Fault.TIMEOUT | Fault.DEVICE,
        "TPDO 1 of node 1 (drive) missing for 5 ticks (canopen.tpdo_timeout_ticks = 4)"),
}


@pytest.mark.parametrize("name", list(FAULTS))
def test_each_fault_ends_the_tick_it_is_seen_worded_and_made_safe(trial, name):
    inject, seen, flags, words = FAULTS[name]
    t = trial()
    for k in range(5):
        t.tick(pulse=k == 4, amplitude_mv=1000)
    injected_at = t.rig.tick
    inject(t.bench)
    # a pulse every tick until the fault: the trigger is high and the amplitude set when it hits
    while not (sample := t.tick(pulse=True, amplitude_mv=1000)).faults:
        assert _io(t.bench, 0x6200, 1, "<B") == 1 and _io(t.bench, 0x6411, 1, "<h") > 0
    assert sample.tick - injected_at == seen
    assert sample.faults == flags
    assert t.rig.device_error == words
    # made safe on that tick, at a SYNC of its own: quick stop, trigger low, amplitude zero
    t.bench.syncs.wait_answered(t.rig.syncs)
    drive = t.bench.drive
    assert drive.controlwords[-1] == Command.QUICK_STOP
    assert _io(t.bench, 0x6200, 1, "<B") == 0 and _io(t.bench, 0x6411, 1, "<h") == 0
    assert t.rig.read().faults == flags  # latched
    # shutdown: disable voltage by PDO, then the walk back by SDO and NMT
    t.rig.deactivate()
    assert drive.controlwords[-2:] == [Command.QUICK_STOP, Command.DISABLE_VOLTAGE]
    assert drive.state is State.SWITCH_ON_DISABLED
    assert t.bench.drive_node.nmt.state == t.bench.io_node.nmt.state == "PRE-OPERATIONAL"
    assert all(step.ok for step in t.rig.bringup) and t.rig.device_error == words


def test_a_missed_heartbeat_ends_the_trial_past_the_consumer_time(trial):
    t = trial()
    t.heartbeats_in_sync_time()
    t.bench.syncs.heartbeat_on = False
    activated_tick = t.rig.tick
    sample = t.until_fault(700)
    assert sample.faults == Fault.TIMEOUT | Fault.DEVICE
    # the consumer time is 250 ms, 500 ticks; the last heartbeat was at activation
    assert sample.tick - activated_tick == 501
    assert t.rig.device_error == ("heartbeat of node 1 (drive) missed for 250.5 ms, past the "
                                "consumer time 250 ms")
    t.bench.syncs.wait_answered(t.rig.syncs)
    assert t.bench.drive.controlwords[-1] == Command.QUICK_STOP


def test_after_a_fault_nothing_more_is_sent(trial):
    t = trial()
    for _ in range(3):
        t.tick()
    _statusword(STATUSWORDS[State.FAULT])(t.bench)
    t.tick()
    assert t.rig.read().faults & Fault.DEVICE
    syncs = t.rig.syncs
    t.rig.write(100.0, True, True)
    assert t.rig.syncs == syncs  # the outputs stay safe


def test_a_normal_end_walks_back_too(trial):
    t = trial()
    for _ in range(10):
        assert t.tick().faults == Fault.NONE
    t.rig.deactivate()
    assert t.rig.state is LifecycleState.INACTIVE and t.rig.device_error is None
    drive = t.bench.drive
    assert drive.controlwords[-2:] == [Command.QUICK_STOP, Command.DISABLE_VOLTAGE]
    assert drive.state is State.SWITCH_ON_DISABLED
    assert t.bench.drive_node.nmt.state == t.bench.io_node.nmt.state == "PRE-OPERATIONAL"
    steps = [str(s) for s in t.rig.bringup]
    assert steps[-1].startswith("node 2 (io) NMT: enter pre-operational → heartbeat state")


@pytest.mark.parametrize(("code", "words"), [
    (0x2310, "continuous over-current"), (0x2312, "continuous over-current"),
    (0x3211, "DC link over-voltage"), (0x4399, "drive temperature"),
    (0x8611, "following error"), (0x8130, "life guard or heartbeat error"),
    (0x5ABC, "device hardware"), (0xFF42, "device specific"),
])
def test_error_codes_are_named_by_their_entry_or_class(code, words):
    assert error_words(code) == words
    assert emcy_words(code, 3, "io").startswith(f"EMCY 0x{code:04X} from node 3 (io): ")


# -- the fault in the loop: its events and /status --------------------------------------------

def _runtime(bench: Bench) -> LoopRuntime:
    runtime = LoopRuntime(answered_rig(bench), CouplingParams(),
                          SafetyLimits(overrun_mode="skip"), realtime=False,
                          clock=VirtualClock())
    runtime.configure()
    return runtime


class _EmcyAt:
    """At the loop's tick ``tick``, an EMCY from the I/O node goes out with the SYNC answer."""

    def __init__(self, bench: Bench, tick: int, code: int) -> None:
        self.bench, self.tick, self.code = bench, tick, code

    def __call__(self, tick: int) -> None:
        if tick == self.tick:
            self.bench.syncs.emcy = (2, emcy_payload(self.code))


def test_a_fault_lands_in_the_trial_events_and_status_and_the_rig_walks_back():
    bench = Bench(with_master=False)
    runtime = _runtime(bench)
    try:
        recorder = ListRecorder()
        summary = runtime.run_trial(HopTrial(params=ModelParams(), duration_s=0.5), recorder,
                                    on_tick_boundary=_EmcyAt(bench, 100, 0x3120))
        status = runtime.status()
    finally:
        runtime.close()
        bench.close()
    words = "EMCY 0x3120 from node 2 (io): mains under-voltage"
    assert summary.status == "failed"
    (fault,) = summary.faults
    assert fault["detail"] == words and fault["reason"] == "sensor"
    assert 100 <= fault["tick"] <= 102
    # the ring's event carries the fault without its words (the file's writer adds them)
    assert [e["detail"] for e in recorder.events if e["kind"] == "fault"] == [
        {k: v for k, v in fault.items() if k not in ("driver_fault_names", "text")}]
    assert "DEVICE" in fault["driver_fault_names"] and "LINK_DOWN" not in fault["text"]
    assert status["state"] == "fault" and status["faults"][0]["detail"] == words
    assert bench.drive.state is State.SWITCH_ON_DISABLED
    assert bench.drive_node.nmt.state == bench.io_node.nmt.state == "PRE-OPERATIONAL"


def test_a_trial_that_ends_normally_walks_back():
    bench = Bench(with_master=False)
    runtime = _runtime(bench)
    try:
        summary = runtime.run_trial(HopTrial(params=ModelParams(), duration_s=0.2),
                                    ListRecorder())
    finally:
        runtime.close()
        bench.close()
    assert summary.status in ("done", "collapsed") and not summary.faults
    assert bench.drive.states[-2:] == [State.QUICK_STOP_ACTIVE, State.SWITCH_ON_DISABLED]
    assert bench.drive_node.nmt.state == bench.io_node.nmt.state == "PRE-OPERATIONAL"
