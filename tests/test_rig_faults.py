"""Every injected fault surfaces in the drivers as a named flag and counter, within a bound.

In-process rig (the same emulator code as ``hilctl rig-sim``), stepped tick by tick, so each
bound is a number of ticks, not a time.
"""

from __future__ import annotations

import pytest
from can import CanOperationError

from hilctl.drivers.interfaces import (
    Fault,
    LifecycleState,
    LinkDown,
    SensorTimeout,
    SequenceGap,
    StaleSample,
    StimulatorNack,
    error_for,
)
from hilctl.drivers.rig import RigIO, RigSample
from hilctl.drivers.sim.can_node import DriveFault, ServoState
from hilctl.drivers.sim.faults import FaultSpec
from hilctl.drivers.sim.inprocess import InProcessRig


def _run(rig: InProcessRig, io: RigIO, ticks: int, pulse_every: int = 0,
         setpoints: bool = True) -> list[RigSample]:
    out = []
    for k in range(ticks):
        if setpoints:
            io.write(100.0, True, bool(pulse_every) and k % pulse_every == 0)
        rig.tick()
        out.append(io.read())
    return out


def _first(samples: list[RigSample], flag: Fault) -> int | None:
    return next((i for i, s in enumerate(samples) if s.faults & flag), None)


@pytest.fixture
def make():
    rigs = []

    def _make(spec: str) -> tuple[InProcessRig, RigIO]:
        rig = InProcessRig(seed=11, faults=FaultSpec.parse(spec))
        io = rig.open()
        rigs.append((rig, io))
        io.configure()
        io.activate()
        return rig, io

    yield _make
    for rig, io in rigs:
        io.close()
        rig.close()


def test_clean_rig_raises_no_fault(make) -> None:
    rig, io = make("")
    samples = _run(rig, io, 600, pulse_every=20)
    assert all(s.faults == Fault.NONE for s in samples)
    assert all(s.fresh for s in samples)
    assert io.counters.sequence_gaps == io.counters.timeouts == io.counters.nacks == 0


def test_dropped_frames_show_as_sequence_gaps(make) -> None:
    rig, io = make("drop=0.1")
    samples = _run(rig, io, 200)
    assert _first(samples, Fault.SEQUENCE_GAP) < 50
    # every drop is seen, except those after the last frame that got through on each stream
    assert 0 <= rig.emulator.link.dropped - io.counters.sequence_gaps <= 4
    assert isinstance(error_for(Fault.SEQUENCE_GAP), SequenceGap)


def test_corrupted_bytes_show_as_crc_errors(make) -> None:
    rig, io = make("corrupt=0.05")
    samples = _run(rig, io, 400, pulse_every=10)
    assert _first(samples, Fault.CRC) < 100
    assert io.counters.crc_errors > 0
    # a reply lost to corruption is not silently forgotten: it times out
    assert io.stimulator.ack_timeouts + io.stimulator.acks + io.stimulator.pending \
        == io.stimulator.triggers_sent + 1  # + the CONFIGURE of activate


def test_added_latency_shows_as_late_samples(make) -> None:
    rig, io = make("latency_ms=3")  # 6 ticks > max_lag_ticks = 3
    samples = _run(rig, io, 100)
    first = _first(samples, Fault.LATE)
    assert first is not None and first < 20
    assert samples[-1].lag_ticks >= 6
    assert isinstance(error_for(Fault.LATE), StaleSample)


def test_stuck_load_cell_shows_as_stale(make) -> None:
    rig, io = make("stuck_loadcell_after_s=0.05")  # 100 ticks
    samples = _run(rig, io, 200)
    first = _first(samples, Fault.STALE)
    stale_after = io.config.timing.stale_after_samples
    assert first is not None and 100 <= first <= 100 + stale_after + 2
    assert io.counters.stale_samples > 0


def test_stimulator_nacks_are_counted_with_reason(make) -> None:
    rig, io = make("nack=0.3")
    samples = _run(rig, io, 400, pulse_every=10)
    assert _first(samples, Fault.NACK) < 150
    assert io.counters.nacks == rig.emulator.stim_node.nacks_sent
    assert io.stimulator.last_nack_reason.name == "DEVICE_FAULT"
    assert isinstance(error_for(Fault.NACK), StimulatorNack)


def test_disconnect_shows_as_timeouts_on_both_links(make) -> None:
    rig, io = make("disconnect_after_s=0.05")  # 100 ticks
    samples = _run(rig, io, 200, pulse_every=10)
    timing = io.config.timing
    first = _first(samples, Fault.TIMEOUT)
    assert first is not None and 100 <= first <= 100 + timing.sample_timeout_ticks + 2
    first_stim = _first(samples, Fault.STIM_TIMEOUT)
    stim_bound = 100 + timing.ack_timeout_ticks + timing.reply_read_ticks + 12
    assert first_stim is not None and first_stim <= stim_bound
    assert isinstance(error_for(Fault.TIMEOUT), SensorTimeout)


def test_setpoint_timeout_holds_position_and_keeps_streaming(make) -> None:
    rig, io = make("")
    _run(rig, io, 200)
    position = io.read().position_um
    quiet = _run(rig, io, 200, setpoints=False)  # the controller goes silent
    first = _first(quiet, Fault.DRIVE_FAULT)
    assert first is not None and 98 <= first <= 102  # 50 ms without a setpoint
    assert quiet[-1].servo_state == ServoState.HOLDING
    assert quiet[-1].drive_fault_bits & DriveFault.SETPOINT_TIMEOUT
    assert quiet[-1].position_um == pytest.approx(position, abs=1.0)
    assert all(s.fresh for s in quiet)  # still streaming
    resumed = _run(rig, io, 5)
    assert resumed[-1].servo_state == ServoState.TRACKING


def test_a_link_that_raises_is_down_from_that_tick_and_closes_cleanly(make) -> None:
    """The bus going away under the driver (python-can raises on a shut-down bus, as on an
    unplugged adapter): LINK_DOWN on that read and every one after, nothing more is sent, and
    deactivate and close still finish instead of raising the known error again."""
    rig, io = make("")
    assert not any(s.faults for s in _run(rig, io, 50))
    io.can.bus.shutdown()
    samples = _run(rig, io, 5)
    assert all(s.faults & Fault.LINK_DOWN for s in samples)
    assert isinstance(error_for(samples[0].faults), LinkDown)
    assert io.counters.link_errors == 1 and "CanOperationError" in io.link_error
    io.close()
    assert io.state is LifecycleState.FINALIZED


def test_a_link_that_fails_while_closing_raises_but_both_links_are_released(make) -> None:
    rig, io = make("")
    _run(rig, io, 10)
    io.can.bus.shutdown()  # found out only by close(): deactivating sends the disable setpoint
    with pytest.raises(CanOperationError):
        io.close()
    assert (io.state, io.can.state, io.stimulator.state) == (LifecycleState.FINALIZED,) * 3
    assert io.counters.link_errors == 1
