"""The simulated CANopen slaves against the canopen library's own master: the CiA 402 power state
machine, the SDO configuration as the slaves' dictionaries record it, NMT, PDOs at SYNC,
heartbeat and EMCY."""

from __future__ import annotations

import struct

import pytest
from canopen_sim_helpers import bring_up, map_pdo, master, sync

from hilctl.drivers.sim.canopen_drive import Cia402Drive, PowerState, Status, next_state
from hilctl.drivers.sim.canopen_emulator import CanopenEmulator
from hilctl.drivers.sim.canopen_io import VOLTS_PER_COUNT
from hilctl.drivers.sim.canopen_slave import NmtState
from hilctl.drivers.sim.faults import FaultSpec
from hilctl.drivers.sim.plant import Plant, PlantConfig

S = PowerState
SHUTDOWN, SWITCH_ON, ENABLE, DISABLE_VOLTAGE, QUICK_STOP, FAULT_RESET = (
    0x06, 0x07, 0x0F, 0x00, 0x02, 0x80)


@pytest.mark.parametrize(("state", "control", "expected"), [
    (S.SWITCH_ON_DISABLED, SHUTDOWN, S.READY_TO_SWITCH_ON),  # 2
    (S.SWITCH_ON_DISABLED, SWITCH_ON, S.SWITCH_ON_DISABLED),  # not a transition from there
    (S.SWITCH_ON_DISABLED, ENABLE, S.SWITCH_ON_DISABLED),
    (S.READY_TO_SWITCH_ON, SWITCH_ON, S.SWITCHED_ON),  # 3
    (S.READY_TO_SWITCH_ON, ENABLE, S.OPERATION_ENABLED),  # 3 + 4
    (S.SWITCHED_ON, ENABLE, S.OPERATION_ENABLED),  # 4
    (S.OPERATION_ENABLED, SWITCH_ON, S.SWITCHED_ON),  # 5
    (S.SWITCHED_ON, SHUTDOWN, S.READY_TO_SWITCH_ON),  # 6
    (S.READY_TO_SWITCH_ON, QUICK_STOP, S.SWITCH_ON_DISABLED),  # 7
    (S.READY_TO_SWITCH_ON, DISABLE_VOLTAGE, S.SWITCH_ON_DISABLED),  # 7
    (S.OPERATION_ENABLED, SHUTDOWN, S.READY_TO_SWITCH_ON),  # 8
    (S.OPERATION_ENABLED, DISABLE_VOLTAGE, S.SWITCH_ON_DISABLED),  # 9
    (S.SWITCHED_ON, QUICK_STOP, S.SWITCH_ON_DISABLED),  # 10
    (S.OPERATION_ENABLED, QUICK_STOP, S.QUICK_STOP_ACTIVE),  # 11
    (S.QUICK_STOP_ACTIVE, DISABLE_VOLTAGE, S.SWITCH_ON_DISABLED),  # 12
    (S.QUICK_STOP_ACTIVE, QUICK_STOP, S.QUICK_STOP_ACTIVE),
    (S.QUICK_STOP_ACTIVE, ENABLE, S.OPERATION_ENABLED),  # 16
    (S.FAULT, ENABLE, S.FAULT),  # only a fault reset leaves it
    (S.FAULT_REACTION_ACTIVE, DISABLE_VOLTAGE, S.FAULT_REACTION_ACTIVE),
])
def test_controlword_transitions(state: PowerState, control: int, expected: PowerState) -> None:
    assert next_state(state, control) is expected


def test_statusword_patterns_and_fault_reset() -> None:
    drive = Cia402Drive(Plant(PlantConfig(), 0))
    assert drive.statusword & 0x4F == 0x40  # switch on disabled
    for control, pattern in ((SHUTDOWN, 0x21), (SWITCH_ON, 0x23), (ENABLE, 0x27)):
        drive.command(control)
        assert drive.statusword & 0x6F == pattern
    assert drive.plant.enabled
    drive.command(QUICK_STOP)
    assert drive.statusword & 0x6F == 0x07 and not drive.statusword & Status.QUICK_STOP
    drive.command(ENABLE)
    drive.fault(0x2310)
    assert drive.statusword & 0x4F == 0x0F  # fault reaction active: the axis still held
    drive.after_step(0.0)
    assert drive.statusword & 0x4F == 0x08 and not drive.plant.enabled  # fault, power off
    drive.command(FAULT_RESET & 0)  # bit 7 low ...
    assert drive.state is S.FAULT
    drive.command(FAULT_RESET)  # ... rising: transition 15
    assert drive.state is S.SWITCH_ON_DISABLED
    drive.command(FAULT_RESET)  # held high: no second reset, no transition
    assert drive.states_seen == [S.SWITCH_ON_DISABLED, S.READY_TO_SWITCH_ON, S.SWITCHED_ON,
                                 S.OPERATION_ENABLED, S.QUICK_STOP_ACTIVE, S.OPERATION_ENABLED,
                                 S.FAULT_REACTION_ACTIVE, S.FAULT, S.SWITCH_ON_DISABLED]


def test_sdo_configuration_as_the_dictionaries_record_it() -> None:
    emu = CanopenEmulator()
    network, drive, io = master(emu)
    bring_up(network, drive, io, window=750)
    d, i = emu.drive_slave.value, emu.io_slave.value
    assert d(0x1600, 0) == 2 and [d(0x1600, s) for s in (1, 2)] == [0x607A0020, 0x60400010]
    assert d(0x1A00, 0) == 2 and [d(0x1A00, s) for s in (1, 2)] == [0x60410010, 0x60640020]
    assert d(0x1400, 1) == 0x201 and d(0x1800, 1) == 0x181 and d(0x1800, 2) == 1
    assert i(0x1600, 1) == 0x62000108 and i(0x1600, 2) == 0x64110110 and i(0x1A00, 1) == 0x64010110
    assert d(0x6060) == 8 and d(0x6061) == 8 and d(0x6065) == 750
    assert d(0x1017) == 100 and i(0x1017) == 100
    assert emu.drive.state is S.OPERATION_ENABLED
    assert emu.drive_slave.nmt_state is NmtState.OPERATIONAL
    assert drive.sdo[0x6041].raw & 0x6F == 0x27  # the live statusword, read back by SDO


def test_tpdos_follow_the_mapping_the_master_wrote() -> None:
    """Whatever the master maps is what the slave sends: swap the objects, the frame follows."""
    frames = []
    for objects in (((0x6041, 0), (0x6064, 0)), ((0x6064, 0), (0x6041, 0))):
        emu = CanopenEmulator()
        network, drive, io = master(emu)
        bring_up(network, drive, io)
        network.send_message(0x000, bytes((0x80, 1)))  # back to pre-operational to remap
        map_pdo(drive.tpdo[1], *objects)
        network.send_message(0x000, bytes((0x01, 1)))
        out = dict(sync(network))
        frames.append(out[0x181])
        assert len(out[0x181]) == 6
    status_first = struct.unpack("<Hl", frames[0])
    position_first = struct.unpack("<lH", frames[1])
    assert status_first[0] & 0x6F == 0x27 and position_first[1] & 0x6F == 0x27


def test_rpdos_apply_at_sync_and_pdos_only_when_operational() -> None:
    emu = CanopenEmulator()
    network, drive, io = master(emu)
    bring_up(network, drive, io)
    target = struct.pack("<lH", 800, ENABLE)
    network.step([(0x201, target)])  # latched, not applied: no SYNC yet
    assert emu.plant.target_m == 0.0
    out = dict(sync(network))
    assert emu.plant.target_m == pytest.approx(800e-6)
    assert set(out) >= {0x181, 0x182}
    amplitude = round(1.5 / VOLTS_PER_COUNT)
    pulses = emu.plant.pulses_seen
    sync(network, (0x202, struct.pack("<Bh", 1, amplitude)))
    sync(network, (0x202, struct.pack("<Bh", 1, amplitude)))  # still high: no second pulse
    assert emu.plant.pulses_seen == pulses + 1 and emu.io.pulses == 1
    network.send_message(0x000, bytes((0x80, 0)))  # all nodes to pre-operational
    assert not [f for f in sync(network) if f[0] in (0x181, 0x182)]
    network.send_message(0x000, bytes((0x02, 0)))  # stopped: not even SDO
    assert emu.drive_slave.nmt_state is NmtState.STOPPED


def test_heartbeat_period_and_boot_up() -> None:
    emu = CanopenEmulator()
    network, drive, io = master(emu)
    boot = [f for f in network.received if f[0] in (0x701, 0x702)]
    assert boot == [] or all(data == b"\x00" for _, data in boot)
    bring_up(network, drive, io)
    network.received.clear()
    for _ in range(400):  # 200 ms at 100 ms: two heartbeats each, "operational"
        network.step([])
    beats = [f for f in network.received if f[0] in (0x701, 0x702)]
    assert sorted(beats) == [(0x701, b"\x05")] * 2 + [(0x702, b"\x05")] * 2
    network.send_message(0x000, bytes((0x81, 1)))  # reset node: boot-up, then pre-op
    assert network.received[-1] == (0x701, b"\x00")
    assert emu.drive_slave.nmt_state is NmtState.PRE_OPERATIONAL
    assert emu.drive_slave.value(0x1017) == 0  # the EDS default again


def test_following_error_faults_with_an_emcy() -> None:
    emu = CanopenEmulator(faults=FaultSpec.parse("following_error_after_s=0.01"))
    network, drive, io = master(emu)
    bring_up(network, drive, io, window=200)
    for _ in range(20):  # the fault is due 20 ticks after the first SYNC
        out = sync(network, (0x201, struct.pack("<lH", 0, ENABLE)))
        assert emu.drive.state is S.OPERATION_ENABLED
        assert not [f for f in out if f[0] == 0x81]
    out = sync(network, (0x201, struct.pack("<lH", 0, ENABLE)))
    emcy = [data for frame_id, data in out if frame_id == 0x81]
    assert emcy and struct.unpack_from("<HB", emcy[0]) == (0x8611, 0x01)
    status = struct.unpack_from("<H", dict(out)[0x181])[0]
    assert status & Status.FOLLOWING_ERROR and status & 0x4F == 0x0F  # fault reaction
    assert emu.drive_slave.value(0x1001) == 0x01
