"""The tick grid: absolute deadlines one period apart, re-phased after a stall.

A missed deadline never causes a burst of ticks to catch up: the grid moves to the next period
boundary and the missed periods count as one overrun for the overrun policy. The slack before
each deadline serves the command channel (``idle_hook``).
"""

from __future__ import annotations

from collections.abc import Callable

from hilctl.runtime.rt import DeadlineWaiter, VirtualClock


class TickGrid:
    def __init__(self, waiter: DeadlineWaiter | VirtualClock, period_ns: int) -> None:
        self.waiter = waiter
        self.period_ns = period_ns
        self.origin_ns = 0  # a deadline of the last approach: a trial's ticks stay on its grid
        self.idle_hook: Callable[[int], None] | None = None  # given the slack (ns)

    def advance(self, deadline: int) -> tuple[int, int]:
        """(The deadline after ``deadline``, the periods missed); commands run in the slack."""
        deadline += self.period_ns
        now = self.waiter()
        if now < deadline:
            if self.idle_hook is not None:
                self.idle_hook(deadline - now)
            return deadline, 0
        missed = (now - deadline) // self.period_ns + 1
        return deadline + missed * self.period_ns, missed

    def first_deadline(self) -> int:
        """A trial's first deadline: on the approach's grid, at least half a period from now."""
        period = self.period_ns
        periods = -(-(self.waiter() + period // 2 - self.origin_ns) // period)
        return self.origin_ns + max(1, periods) * period
