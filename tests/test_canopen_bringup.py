"""Bring-up and shutdown against in-process slaves: ``canopen.LocalNode`` devices built from
the example's EDS files on a python-can virtual bus, with a minimal CiA 402 power state machine
written here (not hilctl's). The configuration is asserted as the slaves' object dictionaries
record it; the state machine's transitions, fault reset included, as the drive walks them."""

from __future__ import annotations

import canopen
import pytest
from canopen_master_helpers import STATUSWORDS, Bench, next_channel

from hilctl.drivers.canopen.bringup import BringupError, interpolation_period
from hilctl.drivers.canopen.cia402 import Command, State, next_command, state_of


@pytest.fixture
def bench():
    made: list[Bench] = []

    def make(**kwargs) -> Bench:
        made.append(Bench(**kwargs))
        return made[-1]

    yield make
    for b in made:
        b.close()


def _od(node: canopen.LocalNode, index: int, sub: int = 0) -> int:
    return node.sdo[index][sub].raw if sub or isinstance(
        node.object_dictionary[index], canopen.objectdictionary.ODRecord
        | canopen.objectdictionary.ODArray) else node.sdo[index].raw


def test_configure_writes_the_mapping_and_settings_the_slaves_record(bench):
    b = bench()
    b.master.configure()
    drive, io = b.drive_node, b.io_node
    # the drive: target in RPDO 1, controlword in RPDO 2, statusword + position in TPDO 1
    assert [_od(drive, 0x1600, s) for s in range(2)] == [1, 0x607A0020]
    assert [_od(drive, 0x1601, s) for s in range(2)] == [1, 0x60400010]
    assert [_od(drive, 0x1A00, s) for s in range(3)] == [2, 0x60410010, 0x60640020]
    assert [_od(drive, c, 1) for c in (0x1400, 0x1401, 0x1800)] == [0x201, 0x301, 0x181]
    assert [_od(drive, c, 2) for c in (0x1400, 0x1401, 0x1800)] == [1, 1, 1]
    # the I/O node: trigger + amplitude in RPDO 1, force in TPDO 1
    assert [_od(io, 0x1600, s) for s in range(3)] == [2, 0x62000108, 0x64110110]
    assert [_od(io, 0x1A00, s) for s in range(2)] == [1, 0x64010110]
    assert (_od(io, 0x1400, 1), _od(io, 0x1800, 1), _od(io, 0x1800, 2)) == (0x202, 0x182, 1)
    # every PDO the plan does not use is switched off (COB-ID bit 31)
    for node, unused in ((drive, (0x1402, 0x1403, 0x1801, 0x1802, 0x1803)),
                         (io, (0x1401, 0x1402, 0x1403, 0x1801, 0x1802, 0x1803))):
        assert all(_od(node, c, 1) & 1 << 31 for c in unused)
    # CSP, the tick as interpolation period, heartbeat, following error window
    assert (_od(drive, 0x6060), _od(drive, 0x6061)) == (8, 8)
    assert (_od(drive, 0x60C2, 1), _od(drive, 0x60C2, 2)) == (5, -4)
    assert _od(drive, 0x1017) == _od(io, 0x1017) == 100
    assert _od(drive, 0x6065) == b.plan.following_error_counts == 750
    assert drive.nmt.state == io.nmt.state == "PRE-OPERATIONAL"
    steps = [(s.node, s.object, s.action) for s in b.master.steps]
    assert steps[:2] == [("drive", "NMT", "reset node"), ("io", "NMT", "reset node")]
    assert ("drive", "0x6060:00", "write 8") in steps and all(s.ok for s in b.master.steps)


def test_enable_walks_to_operation_enabled_then_starts_the_nodes(bench):
    b = bench()
    b.master.configure()
    b.master.enable()
    assert b.drive.states == [State.SWITCH_ON_DISABLED, State.READY_TO_SWITCH_ON,
                              State.SWITCHED_ON, State.OPERATION_ENABLED]
    assert _od(b.drive_node, 0x1016, 1) == _od(b.io_node, 0x1016, 1) == 127 << 16 | 250
    assert b.drive_node.nmt.state == b.io_node.nmt.state == "OPERATIONAL"
    walked = [s.action for s in b.master.steps if s.object == "0x6040:00"]
    assert walked == ["controlword shutdown", "controlword switch on",
                      "controlword enable operation"]
    assert str(b.master.steps[-1]) == ("node 2 (io) NMT: enter operational → heartbeat state "
                                       "OPERATIONAL [ok]")


def test_a_drive_in_fault_is_reset_first(bench):
    b = bench(start=State.FAULT)
    b.master.configure()
    b.master.enable()
    assert b.drive.states == [State.FAULT, State.SWITCH_ON_DISABLED, State.READY_TO_SWITCH_ON,
                              State.SWITCHED_ON, State.OPERATION_ENABLED]
    walked = [s.action for s in b.master.steps if s.object == "0x6040:00"]
    assert walked[0] == "controlword fault reset"


def test_disable_walks_back_to_switch_on_disabled_and_pre_operational(bench):
    b = bench()
    b.master.configure()
    b.master.enable()
    b.master.disable()
    assert b.drive.states[-3:] == [State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE,
                                   State.SWITCH_ON_DISABLED]
    assert b.drive_node.nmt.state == b.io_node.nmt.state == "PRE-OPERATIONAL"
    assert _od(b.drive_node, 0x1016, 1) == _od(b.io_node, 0x1016, 1) == 0


def test_a_drive_that_will_not_enable_fails_bring_up_naming_the_step(bench):
    b = bench(refuse_enable=True, state_timeout_s=0.2)
    b.master.configure()
    with pytest.raises(BringupError) as info:
        b.master.enable()
    assert str(info.value) == ("CANopen bring-up: node 1 (drive) 0x6041:00: await operation "
                               "enabled → 0x0233 (switched on) after 0.2 s")
    assert not info.value.steps[-1].ok and b.drive_node.nmt.state == "PRE-OPERATIONAL"


def test_a_node_that_does_not_answer_fails_bring_up(bench):
    b = bench(state_timeout_s=0.2, with_master=True)
    b.devices.disconnect()  # the bus is quiet
    b.devices = canopen.Network()  # (closed again by the fixture)
    b.devices.connect(interface="virtual", channel=next_channel("nobody"))
    with pytest.raises(BringupError, match=r"node 1 \(drive\) NMT: reset node → no boot-up "
                                           r"message in 0.2 s"):
        b.master.configure()


@pytest.mark.parametrize(("state", "word"), list(STATUSWORDS.items()),
                         ids=[s.name for s in STATUSWORDS])
def test_each_state_is_read_from_its_statusword(state, word):
    assert state_of(word) is state
    assert state_of(word | 0xFF00) is state  # the high bits never change the state


def test_the_commands_on_the_way_to_each_goal():
    up = {s: next_command(s, State.OPERATION_ENABLED) for s in State}
    assert up == {State.NOT_READY_TO_SWITCH_ON: None, State.SWITCH_ON_DISABLED: Command.SHUTDOWN,
                  State.READY_TO_SWITCH_ON: Command.SWITCH_ON,
                  State.SWITCHED_ON: Command.ENABLE_OPERATION, State.OPERATION_ENABLED: None,
                  State.QUICK_STOP_ACTIVE: Command.DISABLE_VOLTAGE,
                  State.FAULT_REACTION_ACTIVE: None, State.FAULT: Command.FAULT_RESET}
    down = {s: next_command(s, State.SWITCH_ON_DISABLED) for s in State}
    assert down[State.OPERATION_ENABLED] is Command.QUICK_STOP
    assert down[State.FAULT] is Command.FAULT_RESET and down[State.SWITCH_ON_DISABLED] is None


@pytest.mark.parametrize(("tick_s", "period"), [(0.5e-3, (5, -4)), (1e-3, (1, -3)),
                                                (0.25e-3, (25, -5)), (2.0, (2, 0))])
def test_the_interpolation_period_is_the_tick(tick_s, period):
    assert interpolation_period(tick_s) == period


def test_every_step_is_logged_as_it_happens(bench, caplog):
    b = bench()
    with caplog.at_level("INFO", logger="hilctl.drivers.canopen.bringup"):
        b.master.configure()
    lines = [r.getMessage() for r in caplog.records]
    assert lines == [f"CANopen {step}" for step in b.master.steps]
    assert "CANopen node 1 (drive) 0x6060:00: write 8 → read back 8 [ok]" in lines
