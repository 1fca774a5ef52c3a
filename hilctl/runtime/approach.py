"""Before a trial's first tick: bring the VCM to the first command, lock the phase, settle.

Every held tick is watched like a trial's (an e-stop, a bad sample or a stop request ends the
approach, :class:`ApproachEnded`) and commands are served in its slack: the approach lasts up to
≈ 0.4 s, too long to leave the operator unanswered.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from hilctl.runtime import phase_lock
from hilctl.runtime.safety import FaultReason, SafetyMonitor

if TYPE_CHECKING:
    from hilctl.drivers.rig import RigSample
    from hilctl.runtime.manager import LoopRuntime

APPROACH_M_PER_S = 0.02  # how fast the VCM is brought to the trial's first length
SETTLE_S = 0.1


class ApproachEnded(Exception):
    """The approach was cut short (an e-stop, a bad sample, a stop request): no trial tick ran.
    ``reason`` is the fault, or NONE for the operator's stop."""

    def __init__(self, reason: FaultReason, sample: RigSample) -> None:
        super().__init__(reason)
        self.reason, self.sample = reason, sample


def approach(rt: LoopRuntime, monitor: SafetyMonitor, target_um: float) -> None:
    """Bring the VCM to ``target_um`` at a gentle rate, lock the tick's phase onto the rig's
    (real clock only), then let the muscle settle. The trial continues on the grid."""
    step = APPROACH_M_PER_S * rt.dt_s * 1e6
    deadline = rt.waiter() + rt.grid.period_ns
    while abs(delta := target_um - rt.setpoint_um) > step:
        rt.setpoint_um += math.copysign(step, delta)
        _, deadline = _hold_tick(rt, monitor, deadline)
    rt.setpoint_um = target_um
    rt.locked_phase = None
    if rt.lock_phase:
        deadline = _lock_phase(rt, monitor, deadline)
    for _ in range(round(SETTLE_S / rt.dt_s) - 1):
        _, deadline = _hold_tick(rt, monitor, deadline)
    rt.grid.origin_ns = deadline - rt.grid.period_ns


def _hold_tick(rt: LoopRuntime, monitor: SafetyMonitor, deadline: int) -> tuple[RigSample, int]:
    """One tick at ``deadline`` that reads and sends the current setpoint, no pulse; the
    sample and the next deadline (re-phased past a stall, never a burst)."""
    rt.waiter.wait_until(deadline)
    sample = rt.rig.read()
    reason = FaultReason.ESTOP if rt.estop_requested else monitor.check_sample(
        sample.force_n, sample.faults)
    if reason:  # nothing more is sent: the runtime's safe state holds the last setpoint
        raise ApproachEnded(reason, sample)
    rt.rig.write(rt.setpoint_um, True, False)
    if rt.stop_requested:
        raise ApproachEnded(FaultReason.NONE, sample)
    return sample, rt.grid.advance(deadline)[0]


def _lock_phase(rt: LoopRuntime, monitor: SafetyMonitor, deadline: int) -> int:
    """Try each candidate phase for a few held ticks; shift the grid to the best one."""
    shift_ns = phase_lock.step_ns(rt.grid.period_ns)
    counts = []
    for _ in range(phase_lock.CANDIDATES):
        prompt = 0
        for i in range(phase_lock.TICKS_PER_CANDIDATE):
            sample, deadline = _hold_tick(rt, monitor, deadline)
            prompt += i >= phase_lock.SETTLE_TICKS and phase_lock.is_prompt(sample)
        counts.append(prompt)
        deadline += shift_ns
    # CANDIDATES shifts make one period: the grid is back where the search started
    shift = round(phase_lock.best_position(counts) * shift_ns)
    counted = phase_lock.TICKS_PER_CANDIDATE - phase_lock.SETTLE_TICKS
    rt.locked_phase = phase_lock.PhaseLock(shift * 1e-3,
                                           tuple(round(100 * c / counted) for c in counts))
    return deadline + shift
