"""Run a protocol's schedule on a rig, step by step, with a journal that makes it resumable.

The runner knows nothing of loops, buses or models: it hands each planned step to a
:class:`TrialExecutor` (the offline simulation, the simulated rig or the bench) and decides only
what happens between steps — rests, the journal, progress and the abort rules. A run lives in
``<runs_dir>/<run_id>/``:

* ``journal.jsonl`` — one JSON object per line, fsync'd before the next step starts: ``run``
  (protocol name, version, file hash), ``step_started``, ``step_completed`` (status, metrics,
  MCAP path), ``step_failed``, ``aborted``, ``finished``. A step is done when a
  ``step_completed`` record carries its (index, content hash); ``--resume`` skips exactly those,
  so after an abort or a crash no completed trial runs twice and an interrupted one runs again
  (its partial file is kept under its attempt number).
* ``protocol.yaml`` — a copy of the file the run started from;
* one output file per trial or contraction, ``<index>-<kind>-a<attempt>.mcap``.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from enum import StrEnum
from pathlib import Path
from typing import Any, Literal, Protocol

from pydantic import BaseModel, ConfigDict

from hilctl.protocols.errors import ProtocolInputError
from hilctl.protocols.plan import PlannedIsometric, PlannedRest, PlannedTrial, Schedule

JOURNAL = "journal.jsonl"
#: The factor rests may be divided by on a simulated rig: past these a rest's length is no longer
#: a finite number of seconds (1e-320 made it overflow) or is shorter than anything measured.
TIME_SCALE_RANGE = (1e-3, 1e9)
PROTOCOL_COPY = "protocol.yaml"
_RUN_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")


class Provenance(BaseModel):
    """What a step's MCAP metadata and registry row must carry to link it to its run."""

    model_config = ConfigDict(frozen=True)

    run_id: str
    protocol_name: str
    protocol_version: str
    protocol_sha256: str
    protocol_path: str | None
    step_index: int
    step_hash: str
    step_source: str  # path of the step in the protocol file
    attempt: int

    @property
    def trial_id(self) -> str:
        """The step's trial id in the registry and its file, when ``hilctl protocol run`` runs
        it (the service names its trials itself)."""
        return f"{self.run_id}-{self.step_index:03d}-a{self.attempt}"


class StepOutcome(StrEnum):
    COMPLETED = "completed"  # data valid
    COLLAPSED = "collapsed"  # a trial the hopper ended by collapsing: its data is valid too
    FAULT = "fault"  # the rig faulted: the run aborts
    NOT_RUN = "not_run"  # a study's trial its prediction ends on a rig limit: no data, no tissue
    LIMITED = "limited"  # a study's trial the VCM's travel or slew ended, the rig safe: kept


class RunState(StrEnum):
    """Where a run is, as :class:`Progress` tells it; a run ends :attr:`FINISHED` or
    :attr:`ABORTED` (its :class:`RunResult`, and the journal's last record)."""

    RUNNING = "running"  # a step is running
    DONE = "done"  # a step has just been done
    SKIPPED = "skipped"  # a step an earlier invocation completed
    ABORTED = "aborted"  # an abort rule ended the run
    FINISHED = "finished"  # every step is done


#: How a run ends.
RunEnd = Literal[RunState.FINISHED, RunState.ABORTED]


class TrialOutcome(BaseModel):
    """What an executor reports for one trial or isometric contraction.

    ``status``: ``completed`` (data valid), ``collapsed`` (a trial the hopper ended by collapsing;
    its data is valid too), ``fault`` (the rig faulted: the run aborts), ``not_run`` (a study
    left the trial out, its prediction ending on a rig limit), ``limited`` (a study's trial the
    VCM's travel or slew limit ended, the rig made safe: its data up to there is kept and the
    study goes on). ``metrics`` go to the
    journal and the registry; ``peak_force_n`` is read for the force limit and the fatigue rule.
    """

    model_config = ConfigDict(frozen=True)

    status: StepOutcome
    metrics: dict[str, Any] = {}
    mcap_path: Path | None = None


class TrialExecutor(Protocol):
    """A rig that runs planned steps. ``simulated`` rigs may have their rests time-scaled; a
    bench's only with ``allow_short_rests`` (the tissue's own rest is then cut short)."""

    simulated: bool

    def run_trial(self, step: PlannedTrial, out_path: Path, provenance: Provenance
                  ) -> TrialOutcome: ...

    def run_isometric(self, step: PlannedIsometric, out_path: Path, provenance: Provenance
                      ) -> TrialOutcome: ...

    def rest(self, duration_s: float, wait_s: float) -> None:
        """A rest of ``duration_s`` for the tissue, waited out in ``wait_s`` of wall-clock time.

        Under ``--time-scale`` a simulated rig waits ``wait_s`` and its preparation still
        recovers for the whole ``duration_s`` (the lock-step rig waits not at all: it has no
        wall clock); a bench's tissue, which cannot be told, rests only ``wait_s``."""
        ...


@dataclass(frozen=True)
class Progress:
    """A snapshot for the progress bar and ``GET /status``."""

    run_id: str
    state: RunState
    step_index: int  # the step this event is about (n_steps when finished)
    n_steps: int
    kind: str
    steps_done: int  # completed or skipped so far
    planned_done_s: float  # planned duration of those steps
    planned_total_s: float
    message: str = ""


@dataclass(frozen=True)
class RunResult:
    run_id: str
    run_dir: Path
    status: RunEnd
    reason: str
    ran: list[int]  # step indices executed in this invocation
    skipped: list[int]  # step indices already completed in an earlier invocation


class Journal:
    """Append-only JSON lines, synced to disk per record; a torn last line is ignored on read."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def records(self) -> list[dict[str, Any]]:
        if not self.path.exists():
            return []
        out = []
        for line in self.path.read_text().splitlines():
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                continue  # a crash mid-write leaves at most one partial line
        return out

    def append(self, event: str, **fields: Any) -> None:
        record = {"event": event, "time": datetime.now(UTC).isoformat(), **fields}
        with self.path.open("a") as f:
            f.write(json.dumps(record, default=str) + "\n")
            f.flush()
            os.fsync(f.fileno())


def check_time_scale(time_scale: float) -> float:
    """``time_scale`` if within :data:`TIME_SCALE_RANGE`, else a :class:`ProtocolInputError`
    naming it (the CLI checks it as its flag is read, before a run directory is made)."""
    low, high = TIME_SCALE_RANGE
    if not low <= time_scale <= high:
        raise ProtocolInputError(f"--time-scale = {time_scale!r}: must be from {low:g} to "
                                 f"{high:g} (rests are divided by it; 1 keeps them as written)")
    return time_scale


class ProtocolRunner:
    """Walks a :class:`~hilctl.protocols.plan.Schedule` on one executor; see the module
    docstring."""

    def __init__(self, schedule: Schedule, executor: TrialExecutor, runs_dir: str | Path, *,
                 time_scale: float = 1.0, allow_short_rests: bool = False,
                 on_progress: Callable[[Progress], None] | None = None) -> None:
        check_time_scale(time_scale)
        if time_scale > 1.0 and not executor.simulated and not allow_short_rests:
            raise ProtocolInputError(
                f"--time-scale = {time_scale!r}: shortens the protocol's rests, which on a bench "
                "cuts the tissue's recovery short; allowed only with --allow-short-rests "
                "(recorded in the run's journal)")
        self.schedule = schedule
        self.executor = executor
        self.runs_dir = Path(runs_dir)
        self.time_scale = time_scale
        #: A bench run whose rests are shorter than the protocol's (``--allow-short-rests``).
        self.short_rests = time_scale > 1.0 and not executor.simulated
        self.on_progress = on_progress
        self.progress: Progress | None = None

    # -- entry points ------------------------------------------------------------------------------

    def run(self, resume: str | None = None, run_id: str | None = None) -> RunResult:
        """Start a new run (in ``run_id``, a directory :meth:`new_run` made, if given), or
        continue run ``resume`` from where its journal stops."""
        run_id = self._open(resume, run_id)
        journal = Journal(self.runs_dir / run_id / JOURNAL)
        done = self._completed(journal.records())
        first_reference = self._first_reference(journal.records())
        steps = self.schedule.steps
        total_s = self.schedule.total_duration_s
        ran: list[int] = []
        skipped: list[int] = []
        done_s = 0.0
        for step in steps:
            key = (step.index, step.content_hash())
            if key in done:
                skipped.append(step.index)
                done_s += step.duration_s
                self._report(run_id, RunState.SKIPPED, step, len(ran) + len(skipped), done_s,
                             total_s)
                continue
            self._report(run_id, RunState.RUNNING, step, len(ran) + len(skipped), done_s, total_s)
            outcome = self._run_step(run_id, journal, step)
            ran.append(step.index)
            done_s += step.duration_s
            self._report(run_id, RunState.DONE, step, len(ran) + len(skipped), done_s, total_s)
            reason, first_reference = self._abort_reason(step, outcome, first_reference)
            if reason:
                journal.append(RunState.ABORTED, index=step.index, reason=reason)
                self._report(run_id, RunState.ABORTED, step, len(ran) + len(skipped), done_s,
                             total_s, reason)
                return RunResult(run_id, self.runs_dir / run_id, RunState.ABORTED, reason, ran,
                                 skipped)
        journal.append(RunState.FINISHED, ran=ran, skipped=skipped)
        self.progress = Progress(run_id, RunState.FINISHED, len(steps), len(steps), "",
                                 len(steps), done_s, total_s)
        if self.on_progress:
            self.on_progress(self.progress)
        return RunResult(run_id, self.runs_dir / run_id, RunState.FINISHED, "", ran, skipped)

    # -- one step ----------------------------------------------------------------------------------

    def _run_step(self, run_id: str, journal: Journal, step: Any) -> TrialOutcome:
        key = {"index": step.index, "hash": step.content_hash(), "kind": step.kind}
        if isinstance(step, PlannedRest):
            wait_s = step.duration_s / self.time_scale
            journal.append("step_started", **key, attempt=1, wait_s=wait_s)
            self.executor.rest(step.duration_s, wait_s)
            outcome = TrialOutcome(status=StepOutcome.COMPLETED)
        else:
            attempt = 1 + sum(1 for r in journal.records() if r["event"] == "step_started"
                              and (r["index"], r["hash"]) == (key["index"], key["hash"]))
            out_path = self.runs_dir / run_id / f"{step.index:03d}-{step.kind}-a{attempt}.mcap"
            journal.append("step_started", **key, attempt=attempt, out_path=str(out_path))
            provenance = self._provenance(run_id, step, attempt)
            try:
                if isinstance(step, PlannedTrial):
                    outcome = self.executor.run_trial(step, out_path, provenance)
                else:
                    outcome = self.executor.run_isometric(step, out_path, provenance)
            except BaseException as exc:
                journal.append("step_failed", **key, error=f"{type(exc).__name__}: {exc}")
                raise
        journal.append("step_completed", **key, source=step.source, status=outcome.status,
                       metrics=outcome.metrics,
                       mcap_path=str(outcome.mcap_path) if outcome.mcap_path else None)
        return outcome

    def _provenance(self, run_id: str, step: Any, attempt: int) -> Provenance:
        loaded = self.schedule.loaded
        meta = loaded.protocol.metadata
        return Provenance(
            run_id=run_id, protocol_name=meta.name, protocol_version=meta.version,
            protocol_sha256=loaded.sha256, protocol_path=str(loaded.path) if loaded.path else None,
            step_index=step.index, step_hash=step.content_hash(), step_source=step.source,
            attempt=attempt,
        )

    def _abort_reason(self, step: Any, outcome: TrialOutcome, first_reference: float | None
                      ) -> tuple[str, float | None]:
        """Check the protocol's abort rules after a step; returns (reason or '', reference)."""
        abort = self.schedule.loaded.protocol.abort
        where = f"step {step.index} ({step.source})"
        if outcome.status == StepOutcome.FAULT:
            detail = outcome.metrics.get("fault")
            suffix = f": {detail}" if detail else ""
            return f"{where}: the rig faulted{suffix}", first_reference
        peak = outcome.metrics.get("peak_force_n")
        if peak is None:
            return "", first_reference
        if abort.force_limit_n is not None and peak > abort.force_limit_n:
            return (f"{where}: peak force {peak:.4g} N above abort.force_limit_n "
                    f"{abort.force_limit_n:g} N"), first_reference
        if isinstance(step, PlannedIsometric) and step.reference:
            if first_reference is None:
                return "", peak
            if abort.fatigue is not None and peak < abort.fatigue.min_fraction * first_reference:
                return (f"{where}: fatigue: reference twitch peak {peak:.4g} N is below "
                        f"{abort.fatigue.min_fraction:g} × the first ({first_reference:.4g} N)"
                        ), first_reference
        return "", first_reference

    # -- run directory -----------------------------------------------------------------------------

    def new_run(self) -> str:
        """A new run's id, its directory made (with the protocol's copy): the one id of the run,
        known before it starts (the service answers with it, then runs it)."""
        loaded = self.schedule.loaded
        stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
        run_id = f"{stamp}-{loaded.protocol.metadata.name}-{loaded.sha256[:8]}"
        n = 1
        while (self.runs_dir / run_id).exists():
            n += 1
            run_id = f"{stamp}-{loaded.protocol.metadata.name}-{loaded.sha256[:8]}-{n}"
        run_dir = self.runs_dir / run_id
        run_dir.mkdir(parents=True)
        if loaded.path is not None:
            (run_dir / PROTOCOL_COPY).write_bytes(loaded.path.read_bytes())
        return run_id

    def _open(self, resume: str | None, run_id: str | None) -> str:
        loaded = self.schedule.loaded
        meta = loaded.protocol.metadata
        if resume is not None:
            run_dir = self.runs_dir / resume
            if not _RUN_ID.match(resume) or not (run_dir / JOURNAL).exists():
                raise ProtocolInputError(
                    f"--resume {resume}: no run journal at {run_dir / JOURNAL}")
            runs = [r for r in Journal(run_dir / JOURNAL).records() if r["event"] == "run"]
            if runs and runs[0]["protocol_name"] != meta.name:
                raise ProtocolInputError(f"--resume {resume}: that run is of protocol "
                                         f"{runs[0]['protocol_name']!r}, not {meta.name!r}")
            run_id = resume
        else:
            run_id = run_id or self.new_run()
            run_dir = self.runs_dir / run_id
        Journal(run_dir / JOURNAL).append(
            "run", run_id=run_id, resumed=resume is not None, protocol_name=meta.name,
            protocol_version=meta.version, protocol_sha256=loaded.sha256,
            protocol_path=str(loaded.path) if loaded.path else None,
            n_steps=len(self.schedule.steps), time_scale=self.time_scale,
            simulated=self.executor.simulated, short_rests=self.short_rests,
        )
        return run_id

    @staticmethod
    def _completed(records: list[dict[str, Any]]) -> set[tuple[int, str]]:
        return {(r["index"], r["hash"]) for r in records if r["event"] == "step_completed"}

    def _first_reference(self, records: list[dict[str, Any]]) -> float | None:
        """The first reference twitch's peak from an earlier invocation of this run, if any."""
        references = {(s.index, s.content_hash()) for s in self.schedule.steps
                      if isinstance(s, PlannedIsometric) and s.reference}
        for r in records:
            if (r["event"] == "step_completed" and (r["index"], r["hash"]) in references
                    and r["metrics"].get("peak_force_n") is not None):
                return float(r["metrics"]["peak_force_n"])
        return None

    def _report(self, run_id: str, state: RunState, step: Any, steps_done: int, done_s: float,
                total_s: float, message: str = "") -> None:
        self.progress = Progress(run_id, state, step.index, len(self.schedule.steps), step.kind,
                                 steps_done, done_s, total_s, message)
        if self.on_progress:
            self.on_progress(self.progress)
