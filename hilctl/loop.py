"""The 2 kHz loop: read → update → write → record, on absolute deadlines, with a safety lifecycle.

Lifecycle (docs/design/architecture.md, Safety): UNCONFIGURED → INACTIVE (sensors read, outputs
safe) → ACTIVE
(VCM and stimulation live) → FAULT (stimulation off, VCM held) → ``recover()`` → INACTIVE, all in
one process. A trial runs while ACTIVE; a fault ends it, with every tick up to and including the
fault tick recorded.

The tick itself does no I/O but the drivers' non-blocking reads and writes and one
``struct.pack_into`` into the shared-memory ring. The virtual time advances exactly one dt per
tick; lateness is measured and logged, never folded into the model. After a stall the deadline is
re-phased to the next period boundary (never a burst to catch up) and the missed periods count as
an overrun for the overrun policy.
"""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from enum import StrEnum
from typing import TYPE_CHECKING, Any, Protocol

from pydantic import ValidationError

from hilctl import __version__, phase_lock
from hilctl.rt import (
    DeadlineWaiter,
    Guarantees,
    VirtualClock,
    acquire_guarantees,
    collector_paused,
    cpu_kept_awake,
    release_guarantees,
)
from hilctl.safety import RECORDER_FAULT_DETAIL, FaultReason, SafetyLimits, SafetyMonitor
from hilctl.timing import LiveHistogram, TickTimes
from hilctl.trial_log import parameter_hash
from virtual_env.controller import Phase
from virtual_env.hil import CouplingParams, HilController, HilOutput, HilState, SeriesElastic
from virtual_env.params import ModelParams, Trial, describe_validation_error, with_overrides

if TYPE_CHECKING:
    from drivers.rig import RigSample

#: Parameters an operator may change during a trial (the rest define the trial).
LIVE_MODEL_FIELDS = ("gain", "offset", "delay_ms", "t_ext_s")
LIVE_LIMIT_FIELDS = tuple(SafetyLimits.model_fields)

_APPROACH_M_PER_S = 0.02  # how fast the VCM is brought to the trial's first length
_SETTLE_S = 0.1


class LoopState(StrEnum):
    UNCONFIGURED = "unconfigured"
    INACTIVE = "inactive"
    ACTIVE = "active"
    FAULT = "fault"


class Rig(Protocol):
    """What the loop needs of the hardware (drivers.rig.RigIO provides it)."""

    def configure(self) -> None: ...
    def activate(self) -> None: ...
    def deactivate(self) -> None: ...
    def close(self) -> None: ...
    def read(self) -> RigSample: ...
    def write(self, setpoint_um: float, enable: bool, pulse: bool,
              amplitude_mv: int | None = None) -> None: ...

    @property
    def link_error(self) -> str | None:
        """The I/O error that took a link down (reads then flag ``LINK_DOWN``), or None."""


class Recorder(Protocol):
    """Where tick records go (hilctl.ring.TickRing provides it)."""

    def push_tick(self, values: tuple) -> bool: ...
    def push_last_tick(self, values: tuple) -> bool: ...
    def push_params(self, change: dict) -> bool: ...
    def push_event(self, event: dict) -> bool: ...
    def push_end(self, summary: dict) -> bool: ...


class _ApproachEnded(Exception):
    """The approach was cut short (an e-stop, a bad sample, a stop request): no trial tick ran.
    ``reason`` is the fault, or NONE for the operator's stop."""

    def __init__(self, reason: FaultReason, sample: RigSample) -> None:
        super().__init__(reason)
        self.reason, self.sample = reason, sample


class ParamError(ValueError):
    """A live change that was refused; nothing was changed."""


@dataclass
class TrialSummary:
    ticks: int = 0
    overruns: int = 0
    ring_drops: int = 0
    faults: list[dict] = field(default_factory=list)
    status: str = "running"
    timing: dict = field(default_factory=dict)

    def as_json(self, out: str | None) -> dict:
        return {"ticks": self.ticks, "overruns": self.overruns, **self.timing,
                "ring_drops": self.ring_drops, "faults": self.faults, "status": self.status,
                "out": out}


class LoopRuntime:
    """One rig, one controller at a time; trials run back to back in the same process."""

    def __init__(self, rig: Rig, coupling: CouplingParams, limits: SafetyLimits,
                 dt_s: float = ModelParams().dt_s, realtime: bool = True,
                 clock: DeadlineWaiter | VirtualClock | None = None,
                 lock_phase: bool | None = None, keep_cpu_awake: bool = False) -> None:
        self.rig = rig
        self.coupling = coupling
        self.limits = limits
        self.dt_s = dt_s
        self.period_ns = round(dt_s * 1e9)
        self.realtime = realtime
        self.keep_cpu_awake = keep_cpu_awake  # during trials (hilctl.rt.CpuAwake)
        self.state = LoopState.UNCONFIGURED
        self.guarantees = Guarantees()
        self.waiter = clock or DeadlineWaiter()  # now() and wait_until(deadline)
        #: Lock the tick's phase onto the rig's before each trial (phase_lock.py): by default
        #: on a real clock; a virtual clock has no phase to lock.
        self.lock_phase = not isinstance(self.waiter, VirtualClock) if lock_phase is None \
            else lock_phase
        self.locked_phase: phase_lock.PhaseLock | None = None  # the last search's outcome
        self._grid_ns = 0  # a deadline of the last approach: the trial's ticks stay on its grid
        self.lateness = LiveHistogram()
        self.tet = LiveHistogram()
        self.faults: list[dict] = []
        self.tick = 0
        self.setpoint_um = 0.0
        self.phase: Phase | None = None
        self._pending: list[tuple[dict, Any]] = []  # live changes waiting for a tick boundary
        self._stop_requested = False
        self._estop_requested = False
        self.idle_hook = None  # called between ticks with the time left (ns): command polling
        self._hil: HilController | None = None

    # -- lifecycle -------------------------------------------------------------------------------

    def configure(self) -> None:
        """Open the rig and ask for the real-time guarantees (recorded in every trial)."""
        self.rig.configure()
        self.guarantees = acquire_guarantees(realtime=self.realtime,
                                             keep_cpu_awake=self.keep_cpu_awake)
        for warning in self.guarantees.warnings:
            print(f"hilctl loop: warning: {warning}; running with reduced guarantees",
                  file=sys.stderr)
        self.state = LoopState.INACTIVE

    def recover(self) -> None:
        """FAULT → INACTIVE: the fault is acknowledged; outputs stay safe until the next trial."""
        if self.state != LoopState.FAULT:
            raise ParamError(f"recover: the loop is {self.state}, not in fault")
        self.state = LoopState.INACTIVE
        self.faults = []
        self._estop_requested = False

    def close(self) -> None:
        release_guarantees(self.guarantees)
        self.rig.close()
        self.state = LoopState.UNCONFIGURED

    # -- commands (applied at the next tick boundary) ----------------------------------------------

    def request_change(self, changes: dict, reply: Any = None) -> None:
        """Validate now, apply at the next tick boundary; raises ParamError, changing nothing."""
        unknown = set(changes) - set(LIVE_MODEL_FIELDS) - set(LIVE_LIMIT_FIELDS)
        if unknown:
            raise ParamError(f"{', '.join(sorted(unknown))}: not changeable during a trial; "
                             f"live fields: {', '.join(LIVE_MODEL_FIELDS + LIVE_LIMIT_FIELDS)}")
        model = {k: v for k, v in changes.items() if k in LIVE_MODEL_FIELDS}
        limits = {k: v for k, v in changes.items() if k in LIVE_LIMIT_FIELDS}
        try:
            params = with_overrides(self.params, **model) if model else None
            new_limits = (SafetyLimits.model_validate({**self.limits.model_dump(), **limits})
                          if limits else None)
        except ValidationError as exc:
            raise ParamError(describe_validation_error(exc, (SafetyLimits,))) from None
        self._pending.append(({"params": params, "limits": new_limits, "changes": changes},
                              reply))

    def request_stop(self) -> None:
        self._stop_requested = True

    def request_estop(self) -> None:
        self._estop_requested = True

    def handle_command(self, request: dict, answer) -> None:
        """The command channel's requests that any loop understands (see hilctl.control)."""
        op = request.get("op")
        if op == "status":
            answer({"ok": True, **self.status()})
        elif op == "set_params":
            changes = request.get("changes")
            if not isinstance(changes, dict) or not changes:
                answer({"ok": False, "error": "set_params: 'changes' must be a non-empty object"})
                return
            try:
                self.request_change(changes, lambda tick: answer({"ok": True, "tick": tick}))
            except ParamError as exc:
                answer({"ok": False, "error": str(exc)})
                return
            if self.state != LoopState.ACTIVE:  # no tick boundary to wait for
                self._apply_pending(None, self.tick, None)
        elif op == "estop":
            self.request_estop()
            if self.state != LoopState.ACTIVE:
                self.state = LoopState.FAULT
                self.faults.append({"tick": self.tick, "reason": "estop", "driver_faults": 0})
            answer({"ok": True, "tick": self.tick + 1})
        elif op == "recover":
            try:
                self.recover()
            except ParamError as exc:
                answer({"ok": False, "error": str(exc)})
                return
            answer({"ok": True, "tick": self.tick})
        elif op == "stop_trial":
            self.request_stop()
            answer({"ok": True, "tick": self.tick + 1})
        else:
            answer({"ok": False, "error": f"unknown op {op!r}"})

    def status(self) -> dict:
        return {
            "state": self.state.value,
            "tick": self.tick,
            "phase": self.phase.name if self.phase is not None else None,
            "faults": list(self.faults),
            "timing": {
                "lateness_us": {"p50": self.lateness.percentile(0.5),
                                "p99": self.lateness.percentile(0.99),
                                "p999": self.lateness.percentile(0.999),
                                "max": self.lateness.max_us},
                "tet_us": {"p50": self.tet.percentile(0.5), "p99": self.tet.percentile(0.99),
                           "max": self.tet.max_us},
            },
            "params": self.params.model_dump(mode="json"),
            "limits": self.limits.model_dump(mode="json"),
            "guarantees": self.guarantees.as_dict(),
            # which calibration turns u into pulses, and how: the page names it beside the curves
            "stimulation": {"code": self.coupling.stimulation.code.value,
                            "calibration_id": self.coupling.stimulation.calibration_id},
        }

    @property
    def params(self) -> ModelParams:
        return self._hil.params if self._hil is not None else ModelParams()

    # -- the trial -------------------------------------------------------------------------------

    def run_trial(self, trial: Trial, recorder: Recorder | None, on_tick_boundary=None
                  ) -> TrialSummary:
        """Run ``trial`` to its end, a collapse, a stop request or a fault."""
        if self.state != LoopState.INACTIVE:
            raise ParamError(f"start_trial: the loop is {self.state}; it must be inactive")
        self._hil = HilController(trial.params, self.coupling)
        self._monitor = SafetyMonitor(self.limits, self.dt_s)
        self._stop_requested = False
        hs = self._hil.initial_state(trial)
        first_cmd_um = (self._first_length(hs) - self._hil.zero_m) * 1e6
        summary = TrialSummary()
        times = TickTimes(trial.ticks)

        def body() -> None:
            self._event(recorder, 0, "start", json.dumps({"guarantees": self.guarantees.as_dict()}))
            if self.locked_phase is not None:
                self._event(recorder, 0, "phase_lock", json.dumps(self.locked_phase.as_dict()))
            self._ticks(hs, trial.ticks, recorder, summary, times, on_tick_boundary)

        return self._run_active(first_cmd_um, body, summary, times, recorder)

    def _run_active(self, setpoint_um: float, body: Callable[[], None], summary: TrialSummary,
                    times: TickTimes, recorder: Recorder | None) -> TrialSummary:
        """Activate the rig, approach ``setpoint_um``, run ``body``; however it ends, make the
        rig safe and finish the trial (its END goes to the recorder).

        A signal (KeyboardInterrupt: Ctrl-C, or SIGTERM through the CLI) is logged as an
        ``interrupted`` event and finishes the trial file like any other end, then is raised
        again so the process still stops.
        """
        interrupted = False
        try:
            self.rig.activate()
            self.state = LoopState.ACTIVE
            with cpu_kept_awake(self.guarantees):
                self._approach(setpoint_um)
                with collector_paused(self.guarantees):
                    body()
        except _ApproachEnded as end:
            self._end_before_first_tick(end, recorder, summary)
        except KeyboardInterrupt:
            interrupted = True
        finally:
            self._make_safe()
        if interrupted:
            summary.status = "interrupted"
            self._event(recorder, summary.ticks, "interrupted",
                        "a signal stopped the trial (SIGINT or SIGTERM)")
        summary = self._finish(summary, times, recorder)
        if interrupted:
            raise KeyboardInterrupt
        return summary

    def _finish(self, summary: TrialSummary, times: TickTimes, recorder: Recorder | None
                ) -> TrialSummary:
        times.n = summary.ticks
        summary.timing = times.summary()
        if summary.status == "running":
            summary.status = "done"
        self.rig.deactivate()  # outputs safe; a fault stays latched until recover()
        if self.state == LoopState.ACTIVE:
            self.state = LoopState.INACTIVE
        self._stop_requested = False
        if recorder is not None:  # a slot holds little: the full summary goes to metadata later
            recorder.push_end({"tick": summary.ticks, "status": summary.status,
                               "overruns": summary.overruns, "faults": len(summary.faults)})
        return summary

    def run_isometric(self, trial: Trial, pulse_ticks: frozenset[int], recorder: Recorder | None,
                      amplitude_mv: int | None = None) -> TrialSummary:
        """An isometric contraction: the VCM held at the landing length, pulses on given ticks
        (at ``amplitude_mv``, or by default the stimulation map's, the calibration's amplitude).

        The calibration steps of a protocol (twitch, tetanus, force–frequency) run here, through
        the same deadlines, safety checks and recorder as a hopping trial.
        """
        if self.state != LoopState.INACTIVE:
            raise ParamError(f"start_trial: the loop is {self.state}; it must be inactive")
        if amplitude_mv is None:
            amplitude_mv = round(self.coupling.stimulation.amplitude_v * 1e3)
        self._hil = HilController(trial.params, self.coupling)
        monitor = self._monitor = SafetyMonitor(self.limits, self.dt_s)
        hs = self._hil.initial_state(trial)
        c = hs.controller
        setpoint = (self._first_length(hs) - self._hil.zero_m) * 1e6
        summary, times = TrialSummary(), TickTimes(trial.ticks)

        def body() -> None:
            now_ns = self.waiter
            t0 = deadline = self._first_deadline()
            for k in range(trial.ticks):
                wake = self.waiter.wait_until(deadline)
                sample = self.rig.read()
                reason = FaultReason.ESTOP if self._estop_requested else (
                    monitor.check_sample(sample.force_n, sample.faults))
                pulse = not reason and k in pulse_ticks
                self.rig.write(setpoint, True, pulse, amplitude_mv)
                late_us = (wake - deadline) * 1e-3
                tet_us = (now_ns() - wake) * 1e-3
                times.lateness_us[k], times.tet_us[k] = late_us, tet_us
                if recorder is not None and not recorder.push_tick(record := (
                        k, k * self.dt_s, int(c.phase), c.y_m, 0.0, sample.force_n,
                        c.l_mtc_frozen_m, 0.0, 0.0, 0.0, 0.0, (wake - t0) * 1e-9, late_us,
                        tet_us, sample.raw_counts, sample.position_um,
                        self._hil.zero_m + setpoint * 1e-6, int(pulse),
                        int(sample.faults) | int(reason), sample.lag_ticks,
                        (amplitude_mv or 0) * 1e-3 if pulse else 0.0)):
                    reason |= self._keep_last_tick(recorder, record)
                summary.ticks = self.tick = k + 1
                if reason:
                    self._enter_fault(reason, k, sample, recorder, summary)
                    break
                if self._stop_requested:
                    summary.status = "aborted"
                    break
                deadline = self._next_deadline(deadline, k, sample, recorder, summary)
                if deadline is None:
                    break

        return self._run_active(setpoint, body, summary, times, recorder)

    def trial_metadata(self, trial: Trial, rig_config: dict | None, mode: str) -> dict:
        from hilctl.offline import trial_metadata
        meta = trial_metadata(trial, mode)
        meta["hilctl.loop"] = {"coupling": self.coupling.model_dump(mode="json"),
                               "limits": self.limits.model_dump(mode="json"),
                               "params_hash": parameter_hash(
                                   trial.params.model_dump(mode="json")),
                               "software_version": __version__,
                               # trials always run with the collector paused
                               "guarantees": replace(self.guarantees, gc_frozen=True).as_dict()}
        if rig_config is not None:
            meta["hilctl.rig"] = rig_config
        return meta

    def _first_length(self, hs: HilState) -> float:
        """The length the first tick will command: the leg at landing, the tendon slack."""
        c = hs.controller
        l_mtc = c.l_mtc_frozen_m
        if self.coupling.series_elastic == SeriesElastic.VIRTUAL:
            return l_mtc - self._hil.muscle.se_length(0.0)
        return l_mtc

    def _approach(self, target_um: float) -> None:
        """Bring the VCM to the first command at a gentle rate, lock the tick's phase onto the
        rig's (real clock only), then let the muscle settle. The trial continues on the grid.

        Every held tick is watched like a trial's (an e-stop, a bad sample or a stop request
        ends the approach, :class:`_ApproachEnded`) and commands are served in its slack: the
        approach lasts up to ≈ 0.4 s, too long to leave the operator unanswered.
        """
        step = _APPROACH_M_PER_S * self.dt_s * 1e6
        deadline = self.waiter() + self.period_ns
        while abs(delta := target_um - self.setpoint_um) > step:
            self.setpoint_um += math.copysign(step, delta)
            _, deadline = self._hold_tick(deadline)
        self.setpoint_um = target_um
        self.locked_phase = None
        if self.lock_phase:
            deadline = self._lock_phase(deadline)
        for _ in range(round(_SETTLE_S / self.dt_s) - 1):
            _, deadline = self._hold_tick(deadline)
        self._grid_ns = deadline - self.period_ns

    def _hold_tick(self, deadline: int) -> tuple[RigSample, int]:
        """One tick at ``deadline`` that reads and sends the current setpoint, no pulse; the
        sample and the next deadline (re-phased past a stall, never a burst)."""
        self.waiter.wait_until(deadline)
        sample = self.rig.read()
        reason = FaultReason.ESTOP if self._estop_requested else self._monitor.check_sample(
            sample.force_n, sample.faults)
        if reason:  # nothing more is sent: _run_active's safe state holds the last setpoint
            raise _ApproachEnded(reason, sample)
        self.rig.write(self.setpoint_um, True, False)
        if self._stop_requested:
            raise _ApproachEnded(FaultReason.NONE, sample)
        return sample, self._advance(deadline)[0]

    def _lock_phase(self, deadline: int) -> int:
        """Try each candidate phase for a few held ticks; shift the grid to the best one."""
        shift_ns = phase_lock.step_ns(self.period_ns)
        counts = []
        for _ in range(phase_lock.CANDIDATES):
            prompt = 0
            for i in range(phase_lock.TICKS_PER_CANDIDATE):
                sample, deadline = self._hold_tick(deadline)
                prompt += i >= phase_lock.SETTLE_TICKS and phase_lock.is_prompt(sample)
            counts.append(prompt)
            deadline += shift_ns
        # CANDIDATES shifts make one period: the grid is back where the search started
        shift = round(phase_lock.best_position(counts) * shift_ns)
        counted = phase_lock.TICKS_PER_CANDIDATE - phase_lock.SETTLE_TICKS
        self.locked_phase = phase_lock.PhaseLock(shift * 1e-3,
                                                 tuple(round(100 * c / counted) for c in counts))
        return deadline + shift

    def _end_before_first_tick(self, end: _ApproachEnded, recorder: Recorder | None,
                               summary: TrialSummary) -> None:
        """The trial ends with no tick run: a fault (logged at tick 0) or the operator's stop."""
        if end.reason:
            self._enter_fault(end.reason, 0, end.sample, recorder, summary,
                              "during the approach, before the first tick")
        else:
            summary.status = "aborted"
            self._event(recorder, 0, "stop",
                        "stopped by the operator during the approach, before the first tick")

    def _first_deadline(self) -> int:
        """The trial's first deadline: on the approach's grid (its locked phase), at least half
        a period from now."""
        period, grid = self.period_ns, self._grid_ns
        periods = -(-(self.waiter() + period // 2 - grid) // period)
        return grid + max(1, periods) * period

    def _ticks(self, hs: HilState, n_ticks: int, recorder: Recorder | None,
               summary: TrialSummary, times: TickTimes, on_tick_boundary) -> None:
        rig, hil, monitor, waiter = self.rig, self._hil, self._monitor, self.waiter
        period = self.period_ns
        dt = self.dt_s
        zero_m = hil.zero_m
        se_length = None if hil.virtual else hil.muscle.se_length
        push = recorder.push_tick if recorder is not None else None
        late_hist, tet_hist = self.lateness, self.tet
        lateness_arr, tet_arr = times.lateness_us, times.tet_us
        now_ns = waiter
        t0 = deadline = self._first_deadline()
        last_setpoint = self.setpoint_um
        track = (phase_lock.PhaseTracker(phase_lock.step_ns(period)).update
                 if self.locked_phase is not None else None)
        is_prompt = phase_lock.is_prompt
        for k in range(n_ticks):
            if self._pending:
                hil = self._apply_pending(hs, k, recorder)
                monitor = self._monitor
            wake = waiter.wait_until(deadline)
            sample = rig.read()
            force = sample.force_n
            model_time = hs.controller.model_time_s
            reason = FaultReason.ESTOP if self._estop_requested else monitor.check_sample(
                force, sample.faults)
            if reason:
                out = None
            else:
                hs, out = hil.update(hs, force, sample.position_um)
                reason = monitor.check_command(out.setpoint_um, last_setpoint, out.tick.y_m)
            if reason:
                rig.write(last_setpoint, True, False)  # hold; no pulse
                pulse, stim, setpoint = False, 0.0, last_setpoint
            else:
                pulse, stim, setpoint = out.pulse, out.tick.stim, out.setpoint_um
                rig.write(setpoint, True, pulse, out.amplitude_mv if pulse else None)
            done = now_ns()
            late_us = (wake - deadline) * 1e-3
            tet_us = (done - wake) * 1e-3
            lateness_arr[k] = late_us
            tet_arr[k] = tet_us
            late_hist.add(late_us)
            tet_hist.add(tet_us)
            self.tick = k
            if push is not None and not push(record := self._record(
                    k, dt, out, sample, model_time, wake - t0, late_us, tet_us, setpoint, pulse,
                    stim, int(sample.faults) | int(reason), zero_m, se_length, hs)):
                reason |= self._keep_last_tick(recorder, record)
            summary.ticks = k + 1
            if reason:
                self._enter_fault(reason, k, sample, recorder, summary)
                return
            last_setpoint = self.setpoint_um = setpoint
            self.phase = out.tick.phase
            if out.tick.phase == Phase.COLLAPSED:
                summary.status = "collapsed"
                self._event(recorder, k, "collapse", "the hopper fell below collapse_height_m")
                return
            if self._stop_requested:
                summary.status = "aborted"
                self._event(recorder, k, "stop", "stopped by the operator")
                return
            if on_tick_boundary is not None:
                on_tick_boundary(k)
            deadline = self._next_deadline(deadline, k, sample, recorder, summary)
            if deadline is None:
                return
            if track is not None:
                shift, share = track(is_prompt(sample))
                if shift:
                    deadline += shift
                    self._event(recorder, k, "phase_step",
                                f"{shift * 1e-3:+.0f} µs: {share:.0%} of the last "
                                f"{phase_lock.TRACK_WINDOW_TICKS} samples were prompt")

    def _next_deadline(self, deadline: int, k: int, sample, recorder: Recorder | None,
                       summary: TrialSummary) -> int | None:
        """The next tick's deadline (:meth:`_advance`); a miss is an overrun, logged and judged
        by the overrun policy. None: it faulted."""
        deadline, missed = self._advance(deadline)
        if not missed:
            return deadline
        summary.overruns += 1
        self._event(recorder, k, "overrun", f"{missed} period(s) missed")
        over = self._monitor.on_overrun(k)
        if over:
            self._enter_fault(over, k, sample, recorder, summary)
            return None
        return deadline

    def _advance(self, deadline: int) -> tuple[int, int]:
        """(The deadline after ``deadline``, the periods missed): past any missed periods the
        grid re-phases, never a burst to catch up; in the slack, commands are served."""
        deadline += self.period_ns
        now = self.waiter()
        if now < deadline:
            if self.idle_hook is not None:
                self.idle_hook(deadline - now)
            return deadline, 0
        missed = (now - deadline) // self.period_ns + 1
        return deadline + missed * self.period_ns, missed

    @staticmethod
    def _record(k, dt, out: HilOutput | None, sample, model_time, since_start_ns, late_us,
                tet_us, setpoint_um, pulse, stim, fault_bits, zero_m, se_length, hs) -> tuple:
        """One ``/hil/tick`` record, in the ring's field order."""
        measured_m = zero_m + sample.position_um * 1e-6
        c = hs.controller
        if out is None:
            phase, y, ydot, l_mtc = (c.phase, c.y_m, c.ydot_m_per_s, c.l_mtc_frozen_m)
        else:
            t = out.tick
            phase, y, ydot, l_mtc = t.phase, t.y_m, t.ydot_m_per_s, t.l_mtc_m
        # the fibre length: measured directly (virtual SE) or the MTC minus the tendon's stretch
        l_ce = measured_m if se_length is None else measured_m - se_length(sample.force_n)
        amplitude_v = out.amplitude_mv * 1e-3 if out is not None and pulse else 0.0
        return (k, k * dt, int(phase), y, ydot, sample.force_n, l_mtc, l_ce, 0.0, stim,
                model_time, since_start_ns * 1e-9, late_us, tet_us, sample.raw_counts,
                sample.position_um, zero_m + setpoint_um * 1e-6, int(pulse), fault_bits,
                sample.lag_ticks, amplitude_v)

    def _apply_pending(self, hs: HilState | None, tick: int, recorder: Recorder | None
                       ) -> HilController | None:
        """Apply every queued change at this tick boundary, in arrival order, atomically each."""
        for change, reply in self._pending:
            params, limits = change["params"], change["limits"]
            if params is not None and self._hil is not None:
                if hs is not None and params.delay_ticks != self._hil.controller.delay_ticks:
                    hs.controller.resize_delay(params.delay_ticks)
                self._hil = self._hil.with_params(params)
            elif params is not None:
                self._hil = HilController(params, self.coupling)
            if limits is not None:
                self.limits = limits
                self._monitor = SafetyMonitor(limits, self.dt_s)
            if recorder is not None:
                recorder.push_params({"tick": tick, "changes": change["changes"],
                                      "source": "live"})
            if reply is not None:
                reply(tick)
        self._pending.clear()
        return self._hil

    @staticmethod
    def _keep_last_tick(recorder: Recorder, record: tuple) -> FaultReason:
        """The ring refused ``record``: the recorder fell behind. Going on would leave a gap, so
        the tick goes into the ring's end reserve and the trial ends on a ``recorder`` fault."""
        recorder.push_last_tick(record)
        return FaultReason.RECORDER

    def _enter_fault(self, reason: FaultReason, tick: int, sample, recorder: Recorder | None,
                     summary: TrialSummary, detail: str | None = None) -> None:
        if detail is None and reason & FaultReason.RECORDER:
            detail = RECORDER_FAULT_DETAIL
        names = [r.name.lower() for r in FaultReason if r and r & reason]
        fault = {"tick": tick, "reason": names[0] if names else "unknown",
                 "driver_faults": int(sample.faults)}
        if self.rig.link_error is not None:
            detail = self.rig.link_error if detail is None else f"{detail}: {self.rig.link_error}"
        if detail is not None:
            fault["detail"] = detail
        self.faults.append(fault)
        summary.faults.append(fault)
        summary.status = "failed"
        self.state = LoopState.FAULT
        self._event(recorder, tick, "fault", json.dumps(fault))

    def _make_safe(self) -> None:
        """Stimulation off and the VCM held where it is."""
        try:
            self.rig.write(self.setpoint_um, True, False)
        except Exception as exc:  # a dead link must not hide the fault that caused it
            self.faults.append({"tick": self.tick, "reason": "safe_state_write_failed",
                                "detail": str(exc)})

    @staticmethod
    def _event(recorder: Recorder | None, tick: int, kind: str, detail: str) -> None:
        if recorder is not None:
            recorder.push_event({"tick": tick, "kind": kind, "detail": detail})
