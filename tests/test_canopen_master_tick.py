"""The CANopen rig's tick against in-process devices (tests/canopen_master_helpers.py): SYNC,
the RPDOs and the TPDOs each tick, a pulse as one tick of the trigger at its amplitude. Its
faults are tests/test_canopen_faults.py's."""

from __future__ import annotations

import struct

import pytest
from canopen_master_helpers import STATUSWORDS, Bench, Trial

from hilctl.drivers.canopen.cia402 import State
from hilctl.drivers.interfaces import Fault


@pytest.fixture
def trial():
    made: list[Trial] = []

    def make(**bench) -> Trial:
        made.append(Trial(Bench(with_master=False, **bench)))
        return made[-1]

    yield make
    for t in made:
        t.close()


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


def test_sync_answers_outstanding_are_the_lag_ticks(trial):
    t = trial()
    for _ in range(3):
        t.tick()
    t.bench.syncs.tpdos_on = False
    samples = [t.tick() for _ in range(3)]
    # SYNCs sent that the drive's TPDO has not answered; no sample is fresh meanwhile
    assert [s.lag_ticks for s in samples] == [0, 1, 2]
    assert [s.fresh for s in samples] == [True, False, False]


def test_a_vendor_io_module_with_other_indices_works_by_its_rig_file_alone(trial):
    t = trial(vendor_io=True)  # the force at 0x2100:01, trigger 0x2200:01, amplitude 0x2110:01
    io = t.bench.io_node
    # bring-up mapped the vendor's objects, as its dictionary records
    assert [io.sdo[0x1600][k].raw for k in range(3)] == [2, 0x22000108, 0x21100110]
    assert [io.sdo[0x1A00][k].raw for k in range(2)] == [1, 0x21000110]
    io.set_data(0x2100, 1, struct.pack("<h", 1234))
    t.tick()
    t.tick(pulse=True, amplitude_mv=2500)
    assert _io(t.bench, 0x2200, 1, "<B") == 0x01
    assert _io(t.bench, 0x2110, 1, "<h") == round(2.5 / 3.0517578125e-4)
    sample = t.tick()
    assert sample.raw_counts == 1234 and sample.force_n == pytest.approx(1234 * 1.5e-4)
    assert sample.faults == Fault.NONE and _io(t.bench, 0x2200, 1, "<B") == 0
