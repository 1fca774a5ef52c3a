"""Where a protocol run's files sit on the time axis.

A file's messages are stamped from its trial's start (``hilctl.time``). Stamped from the wall
clock, a run whose trials go faster than real time (the lock-step rig, the offline model) or
whose rests are shortened (``--time-scale``) would show its trials overlapping on Foxglove's
timeline: a 15 s trial run in 2 s, then the next one 2 s later. The run's timeline instead
advances by each trial's and rest's model duration, and never falls behind the wall clock, so
a run on a real rig keeps the times its trials ran at, and every run's files follow each other.
"""

from __future__ import annotations

import time
from collections.abc import Callable


class RunTimeline:
    def __init__(self, clock_ns: Callable[[], int] = time.time_ns) -> None:
        self._clock_ns = clock_ns
        self._next_ns = 0

    def start(self, duration_s: float) -> int:
        """The start (ns since the Unix epoch) of a step of ``duration_s`` that starts now."""
        start = max(self._clock_ns(), self._next_ns)
        self._next_ns = start + round(duration_s * 1e9)
        return start

    def rest(self, duration_s: float) -> None:
        """The preparation rests ``duration_s`` of model time before the next step."""
        self._next_ns += round(duration_s * 1e9)
