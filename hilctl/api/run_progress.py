"""A protocol run's progress as the API gives it: step i of n, its trial, the rest left, the ETA.

The runner reports events from its worker thread (a step started, a step done, the run ended);
the tracker keeps the last one and when it came, and turns it into time left whenever a client
asks, so a rest counts down between two events without the runner saying anything.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from typing import Any, Literal

from hilctl.protocols.plan import Schedule
from hilctl.protocols.runner import Progress, RunState

#: How a run is going: running a trial (or a contraction), resting, or over.
ProgressState = Literal["trial", "rest", "finished", "aborted", "failed"]
_LABEL_CHARS = 200  # a label is the operator's text: shown, never echoed whole


@dataclass
class RunTracker:
    """The progress of one run, fed by :class:`~hilctl.protocols.runner.ProtocolRunner`."""

    schedule: Schedule
    trial_ids: dict[int, str]
    clock: Callable[[], float] = time.monotonic
    started: float = field(init=False)
    last: Progress | None = field(init=False, default=None)
    step_started: float = field(init=False, default=0.0)
    ended: ProgressState | None = field(init=False, default=None)
    ended_why: str = field(init=False, default="")

    def __post_init__(self) -> None:
        self.started = self.clock()

    def update(self, progress: Progress) -> None:
        """The runner's ``on_progress`` (called from the run's worker thread)."""
        if progress.state == RunState.RUNNING:
            self.step_started = self.clock()
        self.last = progress

    def end(self, state: ProgressState, why: str) -> None:
        """The run ended without the runner's own last word (stopped, or an error)."""
        if self.ended is None and (self.last is None or self.last.state not in (
                RunState.FINISHED, RunState.ABORTED)):
            self.ended, self.ended_why = state, why

    def snapshot(self) -> dict[str, Any] | None:
        """``progress`` of ``GET /protocol-runs/{run_id}`` (docs/reference/http-api.md), or None
        before the first step has started."""
        last = self.last
        if last is None:
            return None
        now = self.clock()
        steps = self.schedule.steps
        step = steps[last.step_index] if last.step_index < len(steps) else None
        over = self.ended is not None or last.state in (RunState.FINISHED, RunState.ABORTED)
        state: ProgressState
        if self.ended is not None:
            state = self.ended
        elif last.state == RunState.FINISHED:
            state = "finished"
        elif last.state == RunState.ABORTED:
            state = "aborted"
        else:
            state = "rest" if last.kind == "rest" else "trial"
        in_step_s = 0.0
        if step is not None and last.state == RunState.RUNNING and not over:
            in_step_s = min(max(now - self.step_started, 0.0), step.duration_s)
        remaining_s = 0.0 if over else max(
            last.planned_total_s - last.planned_done_s - in_step_s, 0.0)
        resting = state == "rest" and last.state == RunState.RUNNING
        label = (step.label or "") if step is not None else ""
        return {
            "state": state,
            "step": min(last.step_index + 1, last.n_steps),
            "n_steps": last.n_steps,
            "step_index": last.step_index,
            "kind": last.kind,
            "label": label[:_LABEL_CHARS],
            "steps_done": last.steps_done,
            "trial_id": self.trial_ids.get(last.step_index)
            if state == "trial" and last.state == RunState.RUNNING else None,
            "rest_remaining_s": (step.duration_s - in_step_s) if resting and step else None,
            "elapsed_s": now - self.started,
            "remaining_s": remaining_s,
            "eta": None if over else (datetime.now(UTC) + timedelta(seconds=remaining_s))
            .isoformat(timespec="milliseconds"),
            "planned_total_s": last.planned_total_s,
            "message": self.ended_why or last.message,
        }
