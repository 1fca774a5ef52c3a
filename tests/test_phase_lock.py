"""Locking the loop's tick phase onto the rig's: where the search puts the tick, and that a trial
then runs at a phase where every sample went round the loop in one period."""

from __future__ import annotations

import pytest
from loop_helpers import ListRecorder, SteppedRig

from hilctl.runtime.manager import LoopRuntime
from hilctl.runtime.phase_lock import (
    CANDIDATES,
    TRACK_WINDOW_TICKS,
    PhaseTracker,
    best_position,
)
from hilctl.runtime.rigs import lockstep_rig
from hilctl.runtime.rt import VirtualClock
from hilctl.runtime.safety import SafetyLimits
from hilctl.virtual_env.hil import CouplingParams
from hilctl.virtual_env.params import Trial

PERIOD_NS = 500_000
STEP_NS = PERIOD_NS // CANDIDATES


@pytest.mark.parametrize(("counts", "position"), [
    ([0, 0, 20, 20, 20, 0, 0, 0, 0, 0], 2.5),  # a run of 3: half a step before its centre
    ([20, 20, 20, 19, 20, 20, 0, 0, 0, 0], 2.0),  # 19 of 20 is still good
    ([20, 0, 0, 0, 0, 0, 0, 0, 20, 20], 8.5),  # the run wraps round the period
    ([0, 20, 0, 0, 0, 0, 0, 0, 0, 0], 1.0),  # a single good phase is taken as it is
    ([0, 0, 20, 20, 0, 0, 18, 20, 20, 20], 7.0),  # the longest run wins, not the first
    ([0] * 10, 0.0),  # nothing prompt anywhere: the grid stays where it was
    ([7] * 10, 0.0),  # everything equally good: likewise
])
def test_best_position(counts, position):
    assert best_position(counts) == position


def _windows(tracker: PhaseTracker, shares: list[float]) -> list[int]:
    """Feed whole windows with these prompt shares; the shift each window ended with."""
    shifts = []
    for share in shares:
        prompt = round(share * TRACK_WINDOW_TICKS)
        out = [tracker.update(i < prompt)[0] for i in range(TRACK_WINDOW_TICKS)]
        assert not any(out[:-1])  # a shift only when a window closes
        shifts.append(out[-1])
    return shifts


def test_the_tracker_scans_while_lost_and_stops_once_found():
    tracker = PhaseTracker(step_ns=STEP_NS)
    assert _windows(tracker, [0.9, 0.6, 0.3, 0.1, 0.2, 0.7, 0.95, 0.49]) == [
        0, 0, STEP_NS, STEP_NS, STEP_NS, 0, 0, STEP_NS]


class PhasedRig(SteppedRig):
    """The lock-step rig, but a sample is prompt (its echo is the previous tick's setpoint)
    only when the loop reads it inside ``window_ns`` of the rig's period, as over a transport
    where the rig samples on its own clock. From ``moves_at_tick`` on, the rig's clock is
    ``moved_ns`` later (rig-sim re-phasing after a stall)."""

    window_ns = (200_000, 350_000)
    moves_at_tick: int | None = None
    moved_ns = 250_000
    clock: VirtualClock

    def read(self):
        sample = super().read()
        lo, hi = self.window_ns
        phase = self.clock()
        if self.moves_at_tick is not None and sample.tick >= self.moves_at_tick:
            phase -= self.moved_ns
        prompt = lo <= phase % PERIOD_NS < hi
        return sample._replace(lag_ticks=0 if prompt else 1)


def _trial_ticks(lock_phase: bool, duration_s: float = 0.2, moves_at_tick: int | None = None
                 ) -> tuple[ListRecorder, LoopRuntime]:
    coupling = CouplingParams()
    rig, _ = lockstep_rig(coupling, 0, None, PhasedRig)
    rig.clock = clock = VirtualClock()
    rig.moves_at_tick = moves_at_tick
    runtime = LoopRuntime(rig, coupling, SafetyLimits(overrun_mode="skip"), realtime=False,
                          clock=clock, lock_phase=lock_phase)
    runtime.configure()
    rec = ListRecorder()
    try:
        assert runtime.run_trial(Trial(duration_s=duration_s), rec).status == "done"
    finally:
        runtime.close()
    return rec, runtime


def test_a_trial_runs_at_the_phase_where_samples_are_prompt():
    rec, runtime = _trial_ticks(lock_phase=True)
    lock = runtime.locked_phase
    # candidates 200, 250 and 300 µs see prompt samples; the tick goes half a step early of 250
    assert lock.prompt_pct == (0, 0, 0, 0, 100, 100, 100, 0, 0, 0)
    assert lock.shift_us == 225.0
    event = next(e for e in rec.events if e["kind"] == "phase_lock")
    assert event["detail"] == lock.as_dict()
    lag = [values.lag_ticks for values in rec.ticks]
    assert len(lag) == 400 and set(lag) == {0}


def test_without_the_lock_the_trial_keeps_the_phase_it_started_at():
    rec, runtime = _trial_ticks(lock_phase=False)
    assert runtime.locked_phase is None
    assert not any(e["kind"] == "phase_lock" for e in rec.events)
    assert {values.lag_ticks for values in rec.ticks} == {1}


def test_a_virtual_clock_has_no_phase_to_lock():
    rig, _ = lockstep_rig(CouplingParams(), 0, None, SteppedRig)
    runtime = LoopRuntime(rig, CouplingParams(), SafetyLimits(), clock=VirtualClock())
    assert runtime.lock_phase is False
    rig.close()


def test_a_lock_lost_mid_trial_is_found_again():
    # rig ticks count the approach too: move the rig's clock 1 s into the trial
    rec, _ = _trial_ticks(lock_phase=True, duration_s=3.0, moves_at_tick=3000)
    lag = [values.lag_ticks for values in rec.ticks]
    assert lag[:1000] == [0] * 1000  # locked before the move
    assert lag.count(1) > 100  # lost when the rig's clock moved
    assert lag[-2000:] == [0] * 2000  # and locked again within a second
    steps = [e for e in rec.events if e["kind"] == "phase_step"]
    assert 1 <= len(steps) <= CANDIDATES
    assert "of the last 200 samples were prompt" in steps[0]["detail"]
