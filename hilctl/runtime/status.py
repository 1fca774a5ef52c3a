"""The loop's states and a trial's outcomes, each defined once, the one mapping between the
three vocabularies a trial's end is told in, and a trial's summary.

A trial ends on the loop as a :class:`TrialStatus`; the registry keeps it as a
:class:`~hilctl.registry.RecordStatus`; a protocol run judges it as a
:class:`~hilctl.protocols.runner.StepOutcome`. A protocol run ends as a
:class:`~hilctl.protocols.runner.RunState` and its registry row keeps that as a ``RecordStatus``
too (:func:`record_of_run`). All are ``StrEnum``: the command channel, the summary metadata and
the service carry their values as the strings they are.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum

from hilctl.protocols.runner import RunEnd, RunState, StepOutcome
from hilctl.registry import RecordStatus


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

    @property
    def recorded(self) -> RecordStatus:
        """The registry's status for a trial that ended so (a collapse is a valid trial)."""
        return _RECORDED[self]

    @property
    def outcome(self) -> StepOutcome:
        return _OUTCOMES.get(self, StepOutcome.FAULT)


_RECORDED = {TrialStatus.RUNNING: RecordStatus.RUNNING, TrialStatus.DONE: RecordStatus.DONE,
             TrialStatus.COLLAPSED: RecordStatus.DONE, TrialStatus.ABORTED: RecordStatus.ABORTED,
             TrialStatus.FAILED: RecordStatus.FAILED, TrialStatus.INTERRUPTED: RecordStatus.FAILED}
_OUTCOMES = {TrialStatus.DONE: StepOutcome.COMPLETED, TrialStatus.COLLAPSED: StepOutcome.COLLAPSED}


def outcome_of_record(status: RecordStatus | str | None, collapsed: bool) -> StepOutcome:
    """A protocol step's outcome from its registry row (where a collapse is ``done``)."""
    if status != RecordStatus.DONE:
        return StepOutcome.FAULT
    return StepOutcome.COLLAPSED if collapsed else StepOutcome.COMPLETED


def record_of_outcome(outcome: StepOutcome) -> RecordStatus:
    return RecordStatus.FAILED if outcome == StepOutcome.FAULT else RecordStatus.DONE


def record_of_run(end: RunEnd) -> RecordStatus:
    """A protocol run's registry status from how the runner ended it (a run that raised is
    ``failed``: it has no end of its own)."""
    return RecordStatus.ABORTED if end == RunState.ABORTED else RecordStatus.DONE


@dataclass
class TrialSummary:
    ticks: int = 0
    overruns: int = 0
    ring_drops: int = 0  # records the recorder never got (the trial says so: a recorder fault)
    faults: list[dict] = field(default_factory=list)
    status: TrialStatus = TrialStatus.RUNNING
    timing: dict = field(default_factory=dict)
    #: The first hops against the last (peak force, apex): hilctl.runtime.hop_trend.hop_trend
    hop_trend: dict | None = None

    def as_json(self, out: str | None) -> dict:
        return {"ticks": self.ticks, "overruns": self.overruns, **self.timing,
                "ring_drops": self.ring_drops, "faults": self.faults,
                "hop_trend": self.hop_trend, "status": self.status.value, "out": out}
