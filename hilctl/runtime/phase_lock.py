"""Put the loop's tick where the rig's sample clock wants it, before a trial starts.

The rig samples, and applies setpoints, on its own clock. Where the loop's tick falls in the
rig's period decides the force → command → force path: a tick that reads just before a sample
arrives, or writes just after the rig's tick, makes that path one period longer than in
lock-step. A spring force one period late pumps energy into the hop (README, "The thesis's HIL
split"). Which phase that happens at depends on the transport and the rig, so it is measured, not
assumed: the drive echoes the sequence number of the setpoint it last applied, and a sample whose
echo is the previous tick's setpoint (``lag_ticks == 0``) went round the loop in one period.

Before a trial the loop holds the VCM and tries ``CANDIDATES`` evenly spaced phases, counts the
one-period ("prompt") samples at each, and keeps the centre of the best. During the trial a
:class:`PhaseTracker` keeps it: a rig's clock drifts against the host's, and rig-sim re-phases
its own after a stall, so a lock taken once is lost within minutes (a 10-minute soak fell from
90 % prompt samples to 3 % after 80 s). The deadlines stay absolute; the grid only ever moves by
whole candidate steps, at most once per tracking window.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

#: Phases tried, evenly spaced over one period.
CANDIDATES = 10
#: Ticks held at each phase; the first ``SETTLE_TICKS`` of them are not counted, because the
#: setpoints sent at the previous phase are still in flight.
TICKS_PER_CANDIDATE = 24
SETTLE_TICKS = 4
#: During a trial: ticks per look at the prompt share, and the share below which the grid moves.
TRACK_WINDOW_TICKS = 200
TRACK_MIN_SHARE = 0.5


def step_ns(period_ns: int) -> int:
    """The distance between candidate phases: the search's step and the tracker's."""
    return period_ns // CANDIDATES


@dataclass(frozen=True)
class PhaseLock:
    """The outcome of one search, logged as the trial's ``phase_lock`` event."""

    shift_us: float  # the grid's shift from where the search started
    prompt_pct: tuple[int, ...]  # prompt samples per candidate phase, in order, in per cent

    def as_dict(self) -> dict:
        return {"shift_us": self.shift_us, "prompt_pct": list(self.prompt_pct)}


#: A candidate is good when it saw at least this share of the best one's prompt samples.
GOOD_SHARE = 0.8


def best_position(prompt_counts: Sequence[int]) -> float:
    """Where to put the tick, in candidate steps from the first: inside the longest run of good
    candidates (circular: the last is the first's neighbour), half a step before its centre.

    The run's early edge is where samples start arriving in time; its late edge is where the
    setpoint stops reaching the rig's next tick. A trial tick writes later than a held one (it
    runs the controller first, ≈ 50 µs here), so the trial's late edge is about one step
    earlier than the search saw. With no prompt sample at all, the grid stays where it was.
    """
    n, top = len(prompt_counts), max(prompt_counts)
    if top == 0:
        return 0.0
    good = [c >= GOOD_SHARE * top for c in prompt_counts]
    if all(good):
        return 0.0
    best_start, best_len = 0, 0
    for start in range(n):
        if good[start] and not good[start - 1]:  # a run starts here
            length = 1
            while good[(start + length) % n]:
                length += 1
            if length > best_len:
                best_start, best_len = start, length
    return (best_start + max(0.0, (best_len - 2) / 2)) % n


def is_prompt(sample) -> bool:
    """A new sample that already reflects the previous tick's setpoint."""
    return sample.fresh and sample.lag_ticks == 0


class PhaseTracker:
    """While the prompt share of a window is below ``TRACK_MIN_SHARE``, step the grid one
    candidate step per window, always the same way: a scan, not a search for the steepest
    slope, because one window's share is noisy and a good phase is a run of steps wide. A lost
    lock is found again within one period's worth of windows (≤ 1 s at 2 kHz)."""

    def __init__(self, step_ns: int) -> None:
        self.step_ns = step_ns
        self._prompt = 0
        self._ticks = 0

    def update(self, prompt: bool) -> tuple[int, float]:
        """Count one tick; (the shift in ns to add to the next deadline, usually 0; the share
        of the window that just closed, or -1 while it is open)."""
        self._prompt += prompt
        self._ticks += 1
        if self._ticks < TRACK_WINDOW_TICKS:
            return 0, -1.0
        share = self._prompt / self._ticks
        self._prompt = self._ticks = 0
        if share >= TRACK_MIN_SHARE:
            return 0, share
        return self.step_ns, share
