"""The service's view of the loop: cached status, trial bookkeeping and protocol runs.

Routes never talk to the loop directly for reads: one task polls the loop's status a few times a
second and every ``GET /status`` is served from that cache, so fifty clients cost the loop the
same as one. Commands (start, stop, params, e-stop) go straight through the :class:`LoopClient`.
The supervisor notices a trial's end from the loop's status, records it in the registry and then
computes the trial's metrics from its MCAP file off the event loop.

A loop the service started and that exits (a crash, SIGKILL) is started again: its trial is marked
failed and its file recovered first, then the loop is restarted with the same command under the
:class:`~hilctl.api.loop_process.RestartPolicy` (backoff, a limit per window). Until it answers,
new trials are refused with 503 and an e-stop is answered with why the rig is safe without it.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import os
import threading
import time
import uuid
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from hilctl.api.loop_client import LoopClient, LoopRefused, LoopUnavailable
from hilctl.api.loop_process import LoopProcess, LoopProcessState, RestartPolicy, reap_orphans
from hilctl.api.run_progress import RunTracker
from hilctl.api.settings import Settings
from hilctl.errors import UserError
from hilctl.json_values import json_safe
from hilctl.protocols.isometric import isometric_recording, isometric_results, pulse_amplitude_mv
from hilctl.protocols.plan import PlannedIsometric, PlannedTrial, Schedule
from hilctl.protocols.runner import (
    Progress,
    ProtocolRunner,
    Provenance,
    RunState,
    StepOutcome,
    TrialOutcome,
)
from hilctl.recording.trial_log import TrialFileError, read_trial_log
from hilctl.registry import UNFINISHED, RecordStatus, Registry, default_recovery
from hilctl.runs.calibration import CalibrationWatcher
from hilctl.runtime.safety import fault_text
from hilctl.runtime.status import LoopState, TrialStatus, outcome_of_record, record_of_run
from hilctl.virtual_env.controller import Phase
from hilctl.virtual_env.metrics import trial_metrics
from hilctl.virtual_env.params import Trial
from hilctl.virtual_env.stimulation import DEFAULT_STIM_CODE, StimCode, StimulationMap

SHUTDOWN_ERROR = "the service stopped during the trial"
#: How long the recorder may take to finish a trial's file after the loop reports its end.
_RESULTS_WAIT_S = 30.0
_MAX_EVENTS = 2000
#: The loop's trial outcomes; a collapse ends a valid trial (its metrics say ``collapsed``).
#: A started trial the loop has not reported running by then is marked failed.
_START_GUARD_S = 30.0
#: A running trial whose loop has not answered for this long is marked failed; a loop this
#: service started and that is still alive is given longer (a starved machine answers late, and
#: the loop's own safety ends a trial that goes wrong), so a trial it finishes is not called lost.
_LOOP_LOST_S = 10.0
_LIVE_LOOP_LOST_S = 120.0
#: How long a start waits for a protocol run to wind down (its calibration fit takes seconds).
_SETTLE_S = 60.0
#: How long a start waits for a trial that is ending (its recorder closing the file) instead of
#: refusing it.
_WIND_DOWN_S = 10.0
_MAX_LOOP_EVENTS = 50
#: Why an e-stop needs no loop: the rig's own fail-safes once nothing commands it.
RIG_SAFE_WITHOUT_LOOP = (
    "the rig is safe without it: no stimulation pulse is triggered without the loop, and the "
    "VCM drive holds its position once setpoints stop (its setpoint timeout); a loop that "
    "starts comes up inactive, outputs safe")

log = logging.getLogger(__name__)


class TrialConflict(Exception):
    """The request cannot start now (a trial or protocol run is already going)."""


class RunCancelled(Exception):
    """A protocol run was stopped by the operator."""


#: How many ended protocol runs keep their progress for GET /protocol-runs/{run_id}.
_ENDED_RUNS_KEPT = 16
STOPPED_BEFORE_START = "stopped before it started"


@dataclass(frozen=True)
class Stopped:
    """What one stop did: the trial it stopped on the loop, and for a protocol run the run
    and the queued trials it dropped."""

    tick: int | None
    stopped_trial_id: str | None
    protocol_run_id: str | None
    dropped_trial_ids: list[str]
    message: str


def new_id() -> str:
    return uuid.uuid4().hex


class Supervisor:
    def __init__(self, settings: Settings, registry: Registry, client: LoopClient | None) -> None:
        self.settings = settings
        self.registry = registry
        self.client = client
        self.status: dict[str, Any] | None = None
        self.status_error: str | None = "loop not started" if client is None else None
        self.status_at = 0.0
        self._active: str | None = None  # the trial this service started and the loop runs
        self._active_seen = False  # the loop has reported it running (it starts asynchronously)
        self._active_since = 0.0
        self._stopping: str | None = None  # the trial the operator asked the loop to stop
        self._refreshed = asyncio.Event()  # set, and replaced, by each status the loop gives
        self._ended: dict[str, asyncio.Event] = {}
        self._runs: dict[str, threading.Event] = {}  # protocol run id -> cancel flag
        self._run_trials: dict[str, list[str]] = {}  # protocol run id -> its trials
        self._run_tasks: dict[str, asyncio.Task[Any]] = {}
        self._trackers: dict[str, RunTracker] = {}  # protocol run id -> its progress
        self._starting = asyncio.Lock()
        self._tasks: set[asyncio.Task[Any]] = set()
        self._poller: asyncio.Task[None] | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._closing = False
        self._restart_policy = RestartPolicy(
            settings.loop_restart_max, settings.loop_restart_window_s,
            settings.loop_restart_backoff_s, settings.loop_restart_backoff_max_s)
        #: RESTARTING or DOWN once a loop the service started has exited
        self._lost: LoopProcessState | None = None
        self.restarts = 0
        self.last_exit: str | None = None
        self.events: deque[dict[str, str]] = deque(maxlen=_MAX_LOOP_EVENTS)

    # -- life cycle --------------------------------------------------------------------------------

    async def start(self) -> list[str]:
        """Attach, mark trials a crash interrupted, and start polling. Returns those trials."""
        self._loop = asyncio.get_running_loop()
        await self.refresh()
        loop_trial = (self.status or {}).get("trial") or {}
        keep = frozenset({loop_trial["id"]}) if loop_trial.get("id") else frozenset()
        interrupted = await asyncio.to_thread(self.registry.recover_interrupted, None, keep)
        running = self.registry.running()
        if running is not None and running["id"] in keep:
            self._activate(running["id"], seen=True)
        if self.client is not None:
            self._poller = asyncio.create_task(self._poll())
        return interrupted

    async def close(self) -> None:
        self._closing = True
        for cancel in self._runs.values():
            cancel.set()
        tasks = [t for t in (self._poller, *self._tasks) if t is not None]
        for task in tasks:
            task.cancel()
        for task in tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task

    def end_trial_at_shutdown(self) -> None:
        """Once the loop the service owns has stopped (and finished the trial's file): the
        trial it ran ends ``aborted`` with its results, instead of staying ``running`` until
        the next start calls it a crash."""
        trial_id = self._active
        if trial_id is None:
            return
        self._activate(None)
        self.registry.finish(trial_id, RecordStatus.ABORTED, error=SHUTDOWN_ERROR)
        self._results(trial_id)

    def _spawn(self, coro: Any) -> asyncio.Task[Any]:
        task = asyncio.create_task(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)
        return task

    async def settle(self) -> None:
        """Let protocol runs whose every trial has ended finish winding down (keeping the
        calibration they made, closing the run): a client that starts the next trial as soon
        as the last one reports ``done`` is not refused for a run that is only tidying up."""
        ending = [task for run_id, task in self._run_tasks.items()
                  if all((self.registry.get(t) or {}).get("status") not in UNFINISHED
                         for t in self._run_trials.get(run_id, ()))]
        if ending:
            await asyncio.wait(ending, timeout=_SETTLE_S)

    async def ready_for_start(self) -> None:
        """Wait out what is only ending, then refuse (409, before anything is recorded) a start
        the loop would refuse: a trial still running, or the loop in ``fault``.

        A client that starts the next trial as soon as it learns the last one ended (its end
        record on the telemetry, its own stop, a protocol run's last trial) is not refused
        because the loop is still closing that trial's file or the status held here is a poll
        old: the status is asked for afresh, and a trial whose ticks are over or that was told
        to stop is waited for (up to ``_WIND_DOWN_S``). One still running is refused at once.
        """
        await self.settle()
        await self.refresh()
        deadline = time.monotonic() + _WIND_DOWN_S
        while (busy := self._busy()) is not None:
            left_s = deadline - time.monotonic()
            if not self._ending() or left_s <= 0:
                raise TrialConflict(busy)
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._refreshed.wait(), left_s)

    def _busy(self) -> str | None:
        """Why the loop would refuse a start now (None: it would not, or it cannot be asked,
        which the start itself answers with 503)."""
        status = self.status
        if status is None:
            return None
        running = status.get("trial")
        if isinstance(running, dict) or self._active is not None:
            trial_id = running.get("id") if isinstance(running, dict) else self._active
            return f"trial {trial_id} is running; stop it first"
        if status.get("state") != LoopState.INACTIVE:
            return f"start_trial: the loop is {status.get('state')}; recover it first"
        return None

    def _ending(self) -> bool:
        """The trial the loop reports will end without the operator: its ticks are over (the
        loop is back to ``inactive`` while its recorder closes the file), or it was told to
        stop. One ending in ``fault`` is not waited for: a start would be refused after it."""
        status = self.status or {}
        running = status.get("trial")
        if not isinstance(running, dict):
            return False
        return status.get("state") == LoopState.INACTIVE or (
            status.get("state") == LoopState.ACTIVE and running.get("id") == self._stopping)

    # -- status ------------------------------------------------------------------------------------

    async def _poll(self) -> None:
        while not self._closing:
            await asyncio.sleep(self.settings.status_period_s)
            await self.refresh()
            if os.getpid() == 1:  # no init in the container: orphans are ours to reap
                process = self.process
                reap_orphans(() if process is None or process.pid is None else (process.pid,))

    async def refresh(self) -> dict[str, Any] | None:
        if self.client is None:
            return None
        try:
            status = await self.client.request("status")
        except (LoopUnavailable, LoopRefused) as exc:
            process = self.process
            if self._lost is None and process is not None and process.exited and \
                    not self._closing:
                self._loop_exited(process)
            elif self._lost is None:
                self._check_loop_lost(str(exc))
            self.status, self.status_error = None, self._unavailable(str(exc))
            return None
        self.status, self.status_error, self.status_at = status, None, time.monotonic()
        self._check_trial_end(status)
        self._refreshed.set()
        self._refreshed = asyncio.Event()
        return status

    def _activate(self, trial_id: str | None, seen: bool = False) -> None:
        self._active, self._active_seen, self._active_since = trial_id, seen, time.monotonic()
        if trial_id is None:
            self._stopping = None

    def _check_trial_end(self, status: dict[str, Any]) -> None:
        """The loop answers ``start_trial`` before the trial begins, so a trial has ended only
        once the loop reported it running and no longer does (or names it as its last trial)."""
        trial_id = self._active
        if trial_id is None:
            return
        last = status.get("last_trial") or {}
        if (status.get("trial") or {}).get("id") == trial_id:
            self._active_seen = True
            return
        if last.get("id") == trial_id:
            outcome = _recorded(last.get("status"))
            faults = last.get("faults") or []
            error = "; ".join(map(_fault_text, faults)) or None
            if error is None and outcome == RecordStatus.FAILED:
                error = f"the loop reported {last.get('status')!r}"
            self._end(trial_id, outcome, error)
        elif self._active_seen:
            self._end(trial_id, RecordStatus.FAILED, "the loop stopped reporting the trial")
        elif time.monotonic() - self._active_since > _START_GUARD_S:
            self._end(trial_id, RecordStatus.FAILED,
                      f"the loop did not start it within {_START_GUARD_S:g} s")

    def _check_loop_lost(self, why: str) -> None:
        """A trial whose loop stopped answering for a while has ended: its process is gone."""
        if self._active is None:
            return
        silent_s = time.monotonic() - max(self.status_at, self._active_since)
        process = self.process
        alive = process is not None and process.pid is not None and not process.exited
        if silent_s > (_LIVE_LOOP_LOST_S if alive else _LOOP_LOST_S):
            self._end(self._active, RecordStatus.FAILED,
                      f"the loop stopped answering during the trial ({why})")

    def _end(self, trial_id: str, outcome: RecordStatus, error: str | None) -> None:
        self._activate(None)
        self.registry.finish(trial_id, outcome, error=error)
        self._spawn(self._collect_results(trial_id))

    async def _collect_results(self, trial_id: str) -> None:
        try:
            await asyncio.to_thread(self._results, trial_id)
        finally:
            self._signal_end(trial_id)

    def _signal_end(self, trial_id: str) -> None:
        self._ended.setdefault(trial_id, asyncio.Event()).set()

    def _results(self, trial_id: str) -> None:
        """Metrics and events from the trial's MCAP, once the recorder has finished it."""
        row = self.registry.get(trial_id)
        if row is None or not row["mcap_path"]:
            return
        path = Path(row["mcap_path"])
        failed = row["status"] == RecordStatus.FAILED
        if failed and path.exists() and (recover := default_recovery()):
            with contextlib.suppress(Exception):  # a file the recorder finished is left alone
                recover(path)
        deadline = time.monotonic() + _RESULTS_WAIT_S
        delay = 0.05
        while True:
            try:
                trial_log = read_trial_log(path)
                if (problem := trial_log.problem()) is not None:  # never scored as the trial
                    raise TrialFileError(problem)
                break
            except Exception as exc:  # absent or unfinished: the recorder is still closing it
                if time.monotonic() > deadline:
                    self.registry.set_results(trial_id, {"unavailable": f"{path.name}: {exc}"},
                                              None)
                    return
                time.sleep(delay)
                delay = min(delay * 2, 1.0)
        self.registry.set_results(trial_id, trial_results(trial_log, row["params"]),
                                  json_safe(trial_log.events[:_MAX_EVENTS]))

    # -- the loop process --------------------------------------------------------------------------

    @property
    def process(self) -> LoopProcess | None:
        """The loop process this service started, if it did (else it attached, or none runs)."""
        return None if self.client is None else self.client.process

    def loop_info(self) -> dict[str, Any]:
        """``GET /status``'s ``loop``: is it up, restarting or down, and how it last ended.

        A managed loop that has exited since the last poll is taken as lost here already: its
        connection drops a moment before its exit can be seen, and in that moment it must not
        read as ``down`` with only a lost connection as the reason.
        """
        process = self.process
        if self._lost is None and process is not None and process.exited and not self._closing:
            self._loop_exited(process)
        state = (LoopProcessState.RESTARTING  # up once it answered the restart
                 if self._lost == LoopProcessState.RESTARTING
                 else LoopProcessState.UP if self.status is not None or (
                     self._lost is None and process is not None and process.alive)
                 else LoopProcessState.DOWN)
        return {"state": state, "managed": process is not None,
                "pid": process.pid if process is not None and process.alive else None,
                "restarts": self.restarts, "last_exit": self.last_exit,
                "events": list(self.events)}

    def _event(self, event: str, detail: str) -> None:
        self.events.append({"time": datetime.now(UTC).isoformat(timespec="milliseconds"),
                            "event": event, "detail": detail})
        log.warning("loop: %s: %s", event, detail)

    def _unavailable(self, why: str) -> str:
        """Why the loop does not answer, with what the service is doing about it."""
        if self._lost == LoopProcessState.RESTARTING:
            return f"the loop is restarting after it exited ({self.last_exit}): {why}"
        if self._lost == LoopProcessState.DOWN:
            return self._down_text()
        return why

    def _down_text(self) -> str:
        policy = self._restart_policy
        return (f"the loop is down: it exited ({self.last_exit}) and the limit of "
                f"{policy.max_restarts} restarts within {policy.window_s:g} s is reached "
                f"(HILCTL_LOOP_RESTART_MAX, HILCTL_LOOP_RESTART_WINDOW_S); restart the service")

    def _loop_exited(self, process: LoopProcess) -> None:
        self._lost, self.last_exit = LoopProcessState.RESTARTING, process.exit_reason
        self.status, self.status_error = None, self._unavailable("its process has ended")
        self._event("loop_exited", f"pid {process.pid}: {self.last_exit}")
        self._spawn(self._restart(process))

    async def _restart(self, process: LoopProcess) -> None:
        """Fail the exited loop's trial (its file recovered once its recorder is gone), then
        start the loop again with the same command, waiting out the policy's backoff."""
        await process.reap()  # before its trial's file is touched: the recorder finishes it
        if self._active is not None:
            self._end(self._active, RecordStatus.FAILED,
                      await asyncio.to_thread(self._exit_error, self._active))
        while not self._closing:
            delay_s = self._restart_policy.next_delay()
            if delay_s is None:
                self._lost = LoopProcessState.DOWN
                self.status_error = self._down_text()
                self._event("loop_down", self.status_error)
                return
            self._event("loop_restarting", f"restart {self.restarts + 1} in {delay_s:g} s")
            await asyncio.sleep(delay_s)  # the backoff itself
            self.restarts += 1
            try:
                await process.start(self._require_client())
            except (UserError, OSError) as exc:  # it exited again, did not answer, or no exec
                self.last_exit = process.exit_reason or "did not start"
                self._event("loop_restart_failed", str(exc))
                continue
            self._lost = None
            self._event("loop_restarted", f"pid {process.pid} (restart {self.restarts})")
            await self.refresh()
            return

    def _exit_error(self, trial_id: str) -> str:
        """Why a trial ended with its loop: the trial's own fault when its file has one (a loop
        leaves on purpose once its rig link is down), else the exit alone."""
        exited = f"the loop process exited during the trial ({self.last_exit})"
        row = self.registry.get(trial_id)
        if row is None:
            return exited
        with contextlib.suppress(Exception):  # no file yet, or one that recovery must mend
            faults = [e["detail"] for e in read_trial_log(row["mcap_path"]).events
                      if e["kind"] == "fault"]
            if faults:
                return f"{_fault_text(faults[-1])}; then {exited}"
        return exited

    def _require_loop_up(self, what: str) -> None:
        """Refuse (503) to begin anything on a loop that is being restarted or stays down."""
        if self._lost == LoopProcessState.RESTARTING:
            raise LoopUnavailable(f"{what}: the loop is restarting after it exited "
                                  f"({self.last_exit}); try again once GET /status says "
                                  f"loop.state 'up'")
        if self._lost == LoopProcessState.DOWN:
            raise LoopUnavailable(f"{what}: {self._down_text()}")

    async def estop(self) -> dict[str, Any]:
        """E-stop the loop; with no loop process running, say so and why the rig is safe.

        Never refused for a restart: only a loop that may still run and does not answer (one
        the service did not start, or a hung one) gets the 503 of an undelivered command.
        """
        try:
            answer = await self.command("estop")
        except LoopUnavailable as exc:
            process = self.process
            if self._lost is None and (process is None or process.alive):
                raise
            why = ("the loop is down" if self._lost == LoopProcessState.DOWN
                   else "the loop is restarting" if self._lost == LoopProcessState.RESTARTING
                   else "the loop process has exited")
            return {"ok": True, "tick": None, "delivered": False,
                    "message": f"e-stop not delivered: {why} (last exit: {self.last_exit}; "
                               f"{exc}); {RIG_SAFE_WITHOUT_LOOP}"}
        return {"ok": True, "tick": answer.get("tick"), "delivered": True, "message": None}

    # -- trials ------------------------------------------------------------------------------------

    def _require_client(self) -> LoopClient:
        if self.client is None:
            raise LoopUnavailable(self.status_error or "loop not started")
        return self.client

    async def start_trial(self, trial: Trial, trial_id: str | None = None,
                          out: Path | None = None, pulse_ticks: list[int] | None = None,
                          pulse_amplitude_mv: int | None = None,
                          provenance: Provenance | None = None,
                          **protocol: Any) -> tuple[str, int | None]:
        """Start the trial on the loop and record it (unless a protocol run pre-created it).

        A new trial's row is written once the loop has accepted it, so a start the loop refuses
        (409) leaves none; one whose answer never came (503) is recorded failed, as the loop may
        have started it. The row is written before anything else runs on the event loop, so the
        poller cannot see the trial's end first. A stop waits for a start in flight
        (``_starting``): it then finds the trial either still queued or on the loop, never
        between. ``provenance`` links a protocol trial's file to its run.
        """
        async with self._starting:
            return await self._start_trial(trial, trial_id, out, pulse_ticks,
                                           pulse_amplitude_mv, provenance, protocol)

    async def _start_trial(self, trial: Trial, trial_id: str | None, out: Path | None,
                           pulse_ticks: list[int] | None, pulse_amplitude_mv: int | None,
                           provenance: Provenance | None, protocol: dict[str, Any]
                           ) -> tuple[str, int | None]:
        client = self._require_client()
        self._require_loop_up("start_trial")
        if self.status is None:  # known down: refuse before anything is recorded
            raise LoopUnavailable(self.status_error or "loop not answering")
        if self._active is not None:
            raise TrialConflict(f"trial {self._active} is running; stop it first")
        fresh = trial_id is None
        if trial_id is not None and \
                (self.registry.get(trial_id) or {}).get("status") != RecordStatus.QUEUED:
            raise RunCancelled  # its run was stopped between the runner's check and this start
        trial_id = trial_id or new_id()
        out = (out or self.settings.trials_dir / f"{trial_id}.mcap").resolve()
        out.parent.mkdir(parents=True, exist_ok=True)
        self._ended.setdefault(trial_id, asyncio.Event())
        self._activate(trial_id)
        extra: dict[str, Any] = {} if pulse_ticks is None else {"pulse_ticks": pulse_ticks}
        if pulse_amplitude_mv is not None:
            extra["pulse_amplitude_mv"] = pulse_amplitude_mv
        if provenance is not None:
            extra["protocol"] = provenance.model_dump(mode="json")
        try:
            answer = await client.request("start_trial", trial_id=trial_id,
                                          trial=trial.model_dump(mode="json"), out=str(out),
                                          **extra)
        except (LoopUnavailable, LoopRefused) as exc:
            self._activate(None)
            if not (fresh and isinstance(exc, LoopRefused)):
                if fresh:
                    self.registry.create_trial(trial_id, trial.model_dump(mode="json"),
                                               **protocol)
                self.registry.mark_running(trial_id, str(out), None)
                self.registry.finish(trial_id, RecordStatus.FAILED,
                                     error=f"the loop refused to start: {exc}")
            self._signal_end(trial_id)
            raise
        tick = answer.get("tick")
        if fresh:
            self.registry.create_trial(trial_id, trial.model_dump(mode="json"), **protocol)
        self.registry.mark_running(trial_id, str(out), tick)
        return trial_id, tick

    async def wait_trial(self, trial_id: str) -> None:
        await self._ended.setdefault(trial_id, asyncio.Event()).wait()

    def report_end(self, trial_id: str, say: Callable[[str], None]) -> None:
        """Once the trial has ended (with its metrics), ``say`` its :meth:`outcome_text`."""
        async def report() -> None:
            await self.wait_trial(trial_id)
            say(self.outcome_text(trial_id))
        self._spawn(report())

    def outcome_text(self, trial_id: str) -> str:
        """How a trial ended, in words for a terminal: its status, what it did, and the fault
        (or why it was stopped)."""
        row = self.registry.get(trial_id) or {}
        metrics = row.get("metrics") or {}
        facts = [f"{metrics['ticks']} ticks"] if "ticks" in metrics else []
        if apexes := metrics.get("apex_heights_m"):
            facts.append(f"{len(apexes)} hops")
        steady = metrics.get("steady_apex_m")
        if isinstance(steady, float) and math.isfinite(steady):
            facts.append(f"steady apex {steady * 1e3:.0f} mm")
        if metrics.get("collapsed"):
            facts.append("the hopper collapsed")
        text = f"trial {trial_id} {row.get('status', 'unknown')}"
        text += f": {', '.join(facts)}" if facts else ""
        if row.get("error"):
            fault = row.get("status") == RecordStatus.FAILED
            text += f"; {'fault' if fault else 'why'}: {row['error']}"
        return text

    async def stop_trial(self, trial_id: str) -> Stopped:
        """Stop a running trial, or drop a queued one; a trial of a protocol run that is going
        stops the whole run (:meth:`stop_protocol_run`)."""
        row = self.registry.get(trial_id)
        if row is None:
            raise KeyError(trial_id)
        if row["protocol_run_id"] in self._runs:
            return await self.stop_protocol_run(row["protocol_run_id"])
        if row["status"] == RecordStatus.QUEUED:
            self.registry.finish(trial_id, RecordStatus.ABORTED, error=STOPPED_BEFORE_START)
            self._signal_end(trial_id)
            return Stopped(None, None, None, [trial_id], f"dropped queued trial {trial_id}")
        if row["status"] != RecordStatus.RUNNING or trial_id != self._active:
            raise TrialConflict(f"trial {trial_id} is {row['status']}, not running")
        tick = await self._stop_on_loop(trial_id)
        return Stopped(tick, trial_id, None, [], f"stopped trial {trial_id} at tick {tick}")

    async def stop_protocol_run(self, run_id: str) -> Stopped:
        """Stop a protocol run in one call: its running trial on the loop at once, its queued
        trials dropped, a rest cut short; the run then ends ``aborted``."""
        cancel = self._runs.get(run_id)
        if cancel is None:
            row = self.registry.get_protocol_run(run_id)
            if row is None:
                raise KeyError(run_id)
            raise TrialConflict(f"protocol run {run_id} is {row['status']}, not running")
        cancel.set()
        async with self._starting:  # a trial being started is then queued or running
            return await self._stop_run(run_id)

    async def _stop_run(self, run_id: str) -> Stopped:
        tracker = self._trackers.get(run_id)
        where = ""
        if tracker is not None and (progress := tracker.snapshot()) is not None:
            where = f" at step {progress['step']} of {progress['n_steps']}"
        if tracker is not None:
            tracker.end("aborted", "stopped by the operator")
        dropped, running = [], None
        for trial_id in self._run_trials.get(run_id, ()):
            status = (self.registry.get(trial_id) or {}).get("status")
            if status == RecordStatus.QUEUED:
                self.registry.finish(trial_id, RecordStatus.ABORTED, error=STOPPED_BEFORE_START)
                self._signal_end(trial_id)
                dropped.append(trial_id)
            elif status == RecordStatus.RUNNING and trial_id == self._active:
                running = trial_id
        tick = None if running is None else await self._stop_on_loop(running)
        what = [f"trial {running} at tick {tick}"] if running is not None else []
        what.append(f"{len(dropped)} queued trial{'' if len(dropped) == 1 else 's'} dropped")
        return Stopped(tick, running, run_id, dropped,
                       f"stopped protocol run {run_id}{where}: {', '.join(what)}")

    async def _stop_on_loop(self, trial_id: str) -> int | None:
        answer = await self._require_client().request("stop_trial")
        self._stopping = trial_id
        await self.refresh()
        tick = answer.get("tick")
        return tick if isinstance(tick, int) else None

    async def command(self, op: str, **fields: Any) -> dict[str, Any]:
        answer = await self._require_client().request(op, **fields)
        await self.refresh()
        return answer

    # -- protocol runs -----------------------------------------------------------------------------

    def start_protocol(self, schedule: Schedule) -> tuple[str, list[str]]:
        """Queue every trial of ``schedule`` and run it in a worker thread; returns ids."""
        self._require_client()
        self._require_loop_up("a protocol run")
        if self._active is not None or self._runs:
            raise TrialConflict("a trial or protocol run is going; stop it first")
        loaded = schedule.loaded
        name = loaded.protocol.metadata.name
        trial_ids: dict[int, str] = {}
        cancel = threading.Event()
        executor = LoopExecutor(self, trial_ids, cancel)
        runs_dir = self.settings.data_dir / "protocol_runs"
        in_use = ((self.status or {}).get("stimulation") or {}).get("code")
        watcher = CalibrationWatcher(schedule, runs_dir, executor, self.registry, "service",
                                     StimCode(in_use or DEFAULT_STIM_CODE), log.info)
        tracker = RunTracker(schedule, trial_ids)

        def on_progress(progress: Progress) -> None:
            tracker.update(progress)
            watcher.update(progress)

        runner = ProtocolRunner(schedule, executor, runs_dir, on_progress=on_progress)
        run_id = runner.new_run()  # the run's one id: its directory, registry row and files
        self.registry.create_protocol_run(run_id, name, loaded.sha256)
        for step in schedule.steps:
            if isinstance(step, PlannedTrial | PlannedIsometric):
                trial_ids[step.index] = new_id()
                self.registry.create_trial(
                    trial_ids[step.index], step_params(step),
                    protocol_run_id=run_id, protocol_step=step.index, protocol_name=name,
                    protocol_hash=loaded.sha256)
        self._runs[run_id] = cancel
        self._trackers[run_id] = tracker
        for ended in [r for r in self._trackers if r not in self._runs][:-_ENDED_RUNS_KEPT]:
            del self._trackers[ended]
        self._run_trials[run_id] = list(trial_ids.values())
        self._run_tasks[run_id] = self._spawn(self._run_protocol(run_id, runner, watcher,
                                                                 trial_ids))
        return run_id, list(trial_ids.values())

    async def _run_protocol(self, run_id: str, runner: ProtocolRunner,
                            watcher: CalibrationWatcher, trial_ids: dict[int, str]) -> None:
        self.registry.set_protocol_run(run_id, RecordStatus.RUNNING)
        error: str | None
        tracker = self._trackers[run_id]
        try:
            result = await asyncio.to_thread(runner.run, None, run_id)
            status, error = record_of_run(result.status), result.reason or None
            if result.status == RunState.FINISHED and not watcher.saved:
                # a calibration run leaves its calibration, as on the CLI
                await asyncio.to_thread(watcher.save, result.run_dir, result.run_id)
        except RunCancelled:
            status, error = RecordStatus.ABORTED, "stopped by the operator"
            tracker.end("aborted", error)
        except Exception as exc:
            status, error = RecordStatus.FAILED, f"{type(exc).__name__}: {exc}"
            tracker.end("failed", error)
        finally:
            self._runs.pop(run_id, None)
        for trial_id in trial_ids.values():
            self.registry.finish(trial_id, RecordStatus.ABORTED,
                                 error=f"protocol run {status}: {error}")
            if trial_id != self._active:
                self._signal_end(trial_id)
        self.registry.set_protocol_run(run_id, status, error)
        self._run_trials.pop(run_id, None)
        self._run_tasks.pop(run_id, None)

    def run_progress(self, run_id: str) -> dict[str, Any] | None:
        """A run's progress (run_progress.RunTracker.snapshot), if this service runs or ran it."""
        tracker = self._trackers.get(run_id)
        return None if tracker is None else tracker.snapshot()

    @property
    def running_protocol_run(self) -> str | None:
        """The protocol run going now (one at a time), if any."""
        return next(iter(self._runs), None)

    def call(self, coro: Any) -> Any:
        """Run ``coro`` on the service's event loop from a worker thread and wait for it."""
        assert self._loop is not None
        return asyncio.run_coroutine_threadsafe(coro, self._loop).result()


class LoopExecutor:
    """:class:`hilctl.protocols.runner.TrialExecutor` that runs each planned trial on the live loop.

    Isometric steps (twitch, tetanus, sweeps) run on the loop too: ``start_trial`` with the
    pulse ticks holds the VCM and stimulates on them; their metrics feed the fatigue rule.
    """

    simulated = False  # rests are never shortened through the service

    def __init__(self, supervisor: Supervisor, trial_ids: dict[int, str],
                 cancel: threading.Event) -> None:
        self.supervisor = supervisor
        self.trial_ids = trial_ids
        self.cancel = cancel

    def run_trial(self, step: PlannedTrial, out_path: Path, provenance: Provenance
                  ) -> TrialOutcome:
        if self.cancel.is_set():
            raise RunCancelled
        trial_id = self.trial_ids[step.index]
        sup = self.supervisor
        sup.call(sup.start_trial(step.trial, trial_id=trial_id, out=out_path,
                                 provenance=provenance))
        sup.call(sup.wait_trial(trial_id))
        row = sup.registry.get(trial_id) or {}
        if row.get("status") == RecordStatus.ABORTED and self.cancel.is_set():
            raise RunCancelled
        metrics = row.get("metrics") or {}
        status = outcome_of_record(row.get("status"), bool(metrics.get("collapsed")))
        if status == StepOutcome.FAULT:
            metrics = {**metrics, "fault": row.get("error")}
        return TrialOutcome(status=status, metrics=metrics, mcap_path=out_path)

    def run_isometric(self, step: PlannedIsometric, out_path: Path, provenance: Provenance
                      ) -> TrialOutcome:
        if self.cancel.is_set():
            raise RunCancelled
        record_s, pulses, _ = isometric_recording(step.rate_pps, step.train_s, step.duration_s,
                                                  Trial().params.dt_s)
        trial_id = self.trial_ids[step.index]
        sup = self.supervisor
        sup.call(sup.start_trial(Trial(duration_s=record_s), trial_id=trial_id, out=out_path,
                                 pulse_ticks=sorted(pulses),
                                 pulse_amplitude_mv=pulse_amplitude_mv(step.amplitude_v),
                                 provenance=provenance))
        sup.call(sup.wait_trial(trial_id))
        row = sup.registry.get(trial_id) or {}
        if row.get("status") == RecordStatus.ABORTED and self.cancel.is_set():
            raise RunCancelled
        metrics = row.get("metrics") or {}
        return TrialOutcome(status=outcome_of_record(row.get("status"), False),
                            metrics=metrics, mcap_path=out_path)

    def use_stimulation(self, stimulation: StimulationMap) -> None:
        """The loop codes the run's later trials with the calibration the run made."""
        sup = self.supervisor
        sup.call(sup.command("set_stimulation", stimulation=stimulation.model_dump(mode="json")))

    def rest(self, duration_s: float, wait_s: float) -> None:
        if self.cancel.wait(wait_s):  # rig-sim's preparation rests in real time
            raise RunCancelled


def _recorded(loop_status: Any) -> RecordStatus:
    """The registry's status for the loop's report of how a trial ended (an unknown one: it
    failed)."""
    try:
        return TrialStatus(loop_status).recorded
    except ValueError:
        return RecordStatus.FAILED


def _fault_text(fault: Any) -> str:
    """A fault as a trial's ``error`` says it: its reason and tick, then its words (the driver
    flags by name, the preparation's fatigue, the detail: :func:`fault_text`)."""
    if isinstance(fault, dict):
        text = str(fault.get("reason", "fault"))
        if "tick" in fault:
            text += f" at tick {fault['tick']}"
        return f"{text}: {fault_text(fault)}"
    return str(fault)


def step_params(step: PlannedTrial | PlannedIsometric) -> dict[str, Any]:
    """A protocol step's registry parameters: the trial, or the isometric contraction."""
    if isinstance(step, PlannedTrial):
        return step.trial.model_dump(mode="json")
    return {"isometric": step.model_dump(mode="json", exclude={"field_sources"})}


def trial_results(trial_log: Any, trial_json: dict[str, Any]) -> dict[str, Any]:
    """The §9 metrics of a recorded trial plus its peak force (for the protocol abort rules);
    for an isometric contraction, its twitch/tetanus metrics."""
    columns = trial_log.columns
    if len(columns.get("tick", ())) == 0:
        return {"ticks": 0}
    if "isometric" in trial_json:
        step = trial_json["isometric"]
        *_, last_pulse_s = isometric_recording(step.get("rate_pps"), step.get("train_s"),
                                               step["duration_s"], Trial().params.dt_s)
        return json_safe(isometric_results(columns["time_s"], columns["force_n"], last_pulse_s,
                                           step.get("rate_pps")))
    trial = Trial.model_validate(trial_json)
    collapsed = bool(np.any(columns["phase"] == Phase.COLLAPSED))
    if "model_time_s" not in columns:
        columns = {**columns, "model_time_s": columns["time_s"]}
    metrics = trial_metrics(columns, trial.params, collapsed)
    metrics["peak_force_n"] = float(np.max(columns["force_n"]))
    return json_safe(metrics)
