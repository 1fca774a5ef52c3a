"""The loop's states and a trial's outcomes, each defined once, and a trial's summary.

Both are ``StrEnum``: the command channel, the summary metadata and the service carry their
values as the strings they are.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum


class LoopState(StrEnum):
    """The lifecycle (docs/design/architecture.md, Safety)."""

    UNCONFIGURED = "unconfigured"  # the rig is not open
    INACTIVE = "inactive"  # sensors read, outputs safe
    ACTIVE = "active"  # VCM and stimulation live: a trial runs
    FAULT = "fault"  # stimulation off, VCM held, until ``recover``


class TrialStatus(StrEnum):
    """How a trial on the loop ended (``RUNNING`` until it does)."""

    RUNNING = "running"
    DONE = "done"  # ran its duration
    COLLAPSED = "collapsed"  # the hopper fell: a valid trial that ended early
    ABORTED = "aborted"  # the operator stopped it
    FAILED = "failed"  # a fault ended it
    INTERRUPTED = "interrupted"  # a signal stopped the process


@dataclass
class TrialSummary:
    ticks: int = 0
    overruns: int = 0
    ring_drops: int = 0  # records the recorder never got (the trial says so: a recorder fault)
    faults: list[dict] = field(default_factory=list)
    status: TrialStatus = TrialStatus.RUNNING
    timing: dict = field(default_factory=dict)

    def as_json(self, out: str | None) -> dict:
        return {"ticks": self.ticks, "overruns": self.overruns, **self.timing,
                "ring_drops": self.ring_drops, "faults": self.faults,
                "status": self.status.value, "out": out}
