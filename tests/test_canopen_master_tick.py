"""The CANopen rig's tick against in-process devices (tests/canopen_master_helpers.py): SYNC,
RPDOs and TPDOs each tick, and each fault flagged on the tick it is seen, worded, with the rig
made safe."""

from __future__ import annotations

import struct

import pytest
from canopen_master_helpers import STATUSWORDS, Bench

from hilctl.drivers.canopen.cia402 import State
from hilctl.drivers.canopen.rig import CanopenRig
from hilctl.drivers.config import rig_config
from hilctl.drivers.interfaces import Fault, LifecycleState
from hilctl.drivers.rig import open_rig


class Trial:
    """A CanopenRig on the bench's bus, configured and active; ``tick`` runs one loop tick."""

    def __init__(self, bench: Bench) -> None:
        self.bench = bench
        config = bench.config.model_dump()
        config["can"] = {"interface": "virtual", "channel": bench.channel}
        self.rig = open_rig(rig_config(config))
        assert isinstance(self.rig, CanopenRig)
        self.rig.configure()
        self.rig.activate()
        for node in (bench.drive_node, bench.io_node):
            node.nmt.stop_heartbeat()  # heartbeats in SYNC time only, from the responder
        self.writes = 0

    def tick(self, setpoint_um: float = 0.0, pulse: bool = False, amplitude_mv=None):
        sample = self.rig.read()
        self.rig.write(setpoint_um, True, pulse, amplitude_mv)
        self.writes += 1
        self.bench.syncs.wait_answered(self.writes)
        return sample


@pytest.fixture
def trial():
    made: list[tuple[Bench, Trial]] = []

    def make() -> Trial:
        bench = Bench(with_master=False)
        made.append((bench, Trial(bench)))
        return made[-1][1]

    yield make
    for bench, t in made:
        t.rig.close()
        bench.close()


def _io(bench: Bench, index: int, sub: int, fmt: str) -> int:
    return struct.unpack(fmt, bench.io_node.get_data(index, sub))[0]


def test_each_tick_sends_the_target_and_reads_position_and_force(trial):
    t = trial()
    t.bench.io_node.set_data(0x6401, 1, struct.pack("<h", 2000))  # the load cell's counts
    samples = [t.tick(setpoint_um=10.0 * k) for k in range(20)]
    assert [s.faults for s in samples] == [Fault.NONE] * 20
    # the target of tick k is applied at its SYNC and read back at tick k + 1
    assert [s.position_um for s in samples[1:]] == pytest.approx([10.0 * k for k in range(19)])
    assert {s.raw_counts for s in samples[1:]} == {2000}
    assert samples[-1].force_n == pytest.approx(2000 * 1.5e-4)
    assert all(s.fresh and s.lag_ticks == 0 for s in samples[1:])
    assert samples[-1].servo_state == STATUSWORDS[State.OPERATION_ENABLED]
    assert t.rig.syncs == 20 == t.bench.syncs.answered


def test_a_pulse_is_the_trigger_high_for_one_tick_at_its_amplitude(trial):
    t = trial()
    t.tick()
    t.tick(pulse=True, amplitude_mv=2500)
    assert _io(t.bench, 0x6200, 1, "<B") == 0x01
    assert _io(t.bench, 0x6411, 1, "<h") == round(2.5 / 3.0517578125e-4)
    t.tick()
    assert _io(t.bench, 0x6200, 1, "<B") == 0x00
    assert _io(t.bench, 0x6411, 1, "<h") == round(2.5 / 3.0517578125e-4)  # held


def _until_fault(t: Trial, ticks: int):
    for _ in range(ticks):
        sample = t.tick()
        if sample.faults:
            return sample
    raise AssertionError("no fault")


def _made_safe(t: Trial) -> None:
    """Quick stop (this drive then goes on to switch on disabled), trigger low, amplitude 0."""
    t.bench.syncs.wait_answered(t.writes + 1)  # the SYNC that applied the safe outputs
    assert t.bench.drive.states[-2:] == [State.QUICK_STOP_ACTIVE, State.SWITCH_ON_DISABLED]
    assert _io(t.bench, 0x6200, 1, "<B") == 0 and _io(t.bench, 0x6411, 1, "<h") == 0


def test_an_emcy_ends_the_tick_it_arrives_named_in_words(trial):
    t = trial()
    for _ in range(5):
        t.tick()
    t.tick(pulse=True, amplitude_mv=1000)
    t.bench.syncs.emcy = struct.pack("<HB5x", 0x2310, 0x03)
    sample = t.tick()  # the EMCY went out with this tick's answer: seen at the next read
    assert sample.faults == Fault.NONE
    sample = t.rig.read()
    assert sample.faults == Fault.DRIVE_FAULT | Fault.LINK_DOWN
    assert t.rig.link_error == "EMCY 0x2310 from node 1 (drive): continuous over-current"
    assert sample.drive_fault_bits == 0x2310
    _made_safe(t)


@pytest.mark.parametrize(("statusword", "reason"), [
    (STATUSWORDS[State.FAULT], "drive node 1 (drive) reports a fault: statusword 0x0218 "
                               "(fault)"),
    (STATUSWORDS[State.SWITCHED_ON], "drive node 1 (drive) left operation enabled: statusword "
                                     "0x0233 (switched on)"),
    (STATUSWORDS[State.OPERATION_ENABLED] | 1 << 13,
     "following error: drive node 1 (drive) is more than 750 counts (750 µm) behind its target "
     "(statusword 0x2237 (operation enabled))"),
])
def test_the_statusword_ends_the_tick_it_reports_a_fault(trial, statusword, reason):
    t = trial()
    for _ in range(5):
        t.tick()
    t.bench.drive_node.set_data(0x6041, 0, struct.pack("<H", statusword))
    t.tick()  # the SYNC whose TPDO carries it
    sample = t.rig.read()
    assert sample.faults == Fault.DRIVE_FAULT | Fault.LINK_DOWN
    assert t.rig.link_error == reason


def test_a_missed_heartbeat_ends_the_trial_past_the_consumer_time(trial):
    t = trial()
    t.bench.syncs.heartbeat_on = False
    activated_tick = t.rig.tick
    sample = _until_fault(t, 700)
    assert sample.faults == Fault.TIMEOUT | Fault.LINK_DOWN
    # the consumer time is 250 ms, 500 ticks; the last heartbeat was at activation
    assert sample.tick - activated_tick == 501
    assert t.rig.link_error == ("heartbeat of node 1 (drive) missed for 250.5 ms, past the "
                                "consumer time 250 ms")


def test_a_tpdo_missing_for_n_ticks_ends_the_trial(trial):
    t = trial()
    for _ in range(5):
        t.tick()
    t.bench.syncs.tpdos_on = False
    start = t.rig.tick
    sample = _until_fault(t, 20)
    assert sample.tick - start == 6  # the last TPDO was read at tick `start`, then 5 without
    assert sample.faults == Fault.TIMEOUT | Fault.LINK_DOWN
    assert t.rig.link_error == ("TPDO 1 of node 1 (drive) missing for 5 ticks "
                                "(canopen.tpdo_timeout_ticks = 4)")


def test_after_a_fault_nothing_more_is_sent_and_shutdown_walks_back(trial):
    t = trial()
    for _ in range(3):
        t.tick()
    t.bench.drive_node.set_data(0x6041, 0, struct.pack("<H", STATUSWORDS[State.FAULT]))
    t.tick()
    assert t.rig.read().faults & Fault.LINK_DOWN
    syncs = t.rig.syncs
    t.rig.write(100.0, True, True)
    assert t.rig.syncs == syncs  # the outputs stay safe
    t.rig.deactivate()
    assert t.rig.state is LifecycleState.INACTIVE
    assert t.bench.drive.state is State.SWITCH_ON_DISABLED  # fault reset on the way
    assert t.bench.drive_node.nmt.state == t.bench.io_node.nmt.state == "PRE-OPERATIONAL"
    steps = [str(s) for s in t.rig.bringup]
    assert steps[-1].startswith("node 2 (io) NMT: enter pre-operational → heartbeat state")
