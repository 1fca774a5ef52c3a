"""The loop's conductor: one rig, one trial at a time, trials back to back in one process.

Lifecycle (docs/design/architecture.md, Safety): UNCONFIGURED → INACTIVE (sensors read, outputs
safe) → ACTIVE (VCM and stimulation live) → FAULT (stimulation off, VCM held) → ``recover()`` →
INACTIVE. A trial runs while ACTIVE (:class:`~hilctl.runtime.trial.TrialRun`); live changes wait
for its next tick boundary; a fault ends it and latches until recovered.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import replace
from typing import TYPE_CHECKING, Any

from pydantic import ValidationError

from hilctl import __version__
from hilctl.recording.trial_log import parameter_hash
from hilctl.runtime import phase_lock
from hilctl.runtime.approach import ApproachEnded, approach
from hilctl.runtime.controllers import HoppingControl, IsometricHold, TickController
from hilctl.runtime.deadlines import TickGrid
from hilctl.runtime.interfaces import RecordSink, Rig
from hilctl.runtime.rt import (
    DeadlineWaiter,
    Guarantees,
    VirtualClock,
    acquire_guarantees,
    collector_paused,
    cpu_kept_awake,
    cpu_shielded,
    release_guarantees,
)
from hilctl.runtime.safety import (
    RECORDER_FAULT_DETAIL,
    FaultReason,
    SafetyLimits,
    SafetyMonitor,
    fault_name,
    with_fault_words,
)
from hilctl.runtime.status import LoopState, TrialStatus, TrialSummary
from hilctl.runtime.timing import LiveHistogram
from hilctl.runtime.trial import TrialRun
from hilctl.virtual_env.controller import Phase
from hilctl.virtual_env.hil import CouplingParams, HilController
from hilctl.virtual_env.params import ModelParams, Trial, describe_validation_error, with_overrides
from hilctl.virtual_env.stimulation import StimulationMap

if TYPE_CHECKING:
    from hilctl.drivers.rig import RigSample

log = logging.getLogger(__name__)

#: Parameters an operator may change during a trial (the rest define the trial).
LIVE_MODEL_FIELDS = ("gain", "offset", "delay_ms", "t_ext_s")
LIVE_LIMIT_FIELDS = tuple(SafetyLimits.model_fields)


class ParamError(ValueError):
    """A request that was refused; nothing was changed."""


class LoopRuntime:
    """One rig, one controller at a time; trials run back to back in the same process."""

    def __init__(self, rig: Rig, coupling: CouplingParams, limits: SafetyLimits,
                 dt_s: float = ModelParams().dt_s, realtime: bool = True,
                 clock: DeadlineWaiter | VirtualClock | None = None,
                 lock_phase: bool | None = None, keep_cpu_awake: bool = False,
                 shield_cpu: bool = True) -> None:
        self.rig = rig
        self.coupling = coupling
        self.limits = limits
        self.dt_s = dt_s
        self.realtime = realtime
        self.keep_cpu_awake = keep_cpu_awake  # during trials (hilctl.runtime.rt.CpuAwake)
        self.shield_cpu = shield_cpu  # during trials (hilctl.runtime.cpu_shield.CpuShield)
        self.state = LoopState.UNCONFIGURED
        self.guarantees = Guarantees()
        self.waiter = clock or DeadlineWaiter()  # now() and wait_until(deadline)
        self.grid = TickGrid(self.waiter, round(dt_s * 1e9))
        #: on a real clock; a virtual clock has no phase to lock.
        self.lock_phase = not isinstance(self.waiter, VirtualClock) if lock_phase is None \
            else lock_phase
        self.locked_phase: phase_lock.PhaseLock | None = None  # the last approach's search
        self.lateness = LiveHistogram()
        self.tet = LiveHistogram()
        self.faults: list[dict] = []
        self.tick = 0
        self.setpoint_um = 0.0
        self.phase: int | None = None  # the last tick's Phase, as the record holds it
        self.pending: list[tuple[dict, Any]] = []  # live changes waiting for a tick boundary
        self.stop_requested = False
        self.estop_requested = False
        self._hil: HilController | None = None

    @property
    def idle_hook(self) -> Callable[[int], None] | None:
        """Called between ticks with the time left (ns): the command channel's polling."""
        return self.grid.idle_hook

    @idle_hook.setter
    def idle_hook(self, hook: Callable[[int], None] | None) -> None:
        self.grid.idle_hook = hook

    # -- lifecycle -------------------------------------------------------------------------------

    def configure(self) -> None:
        """Open the rig and ask for the real-time guarantees (recorded in every trial)."""
        self.rig.configure()
        self.guarantees = acquire_guarantees(realtime=self.realtime,
                                             keep_cpu_awake=self.keep_cpu_awake,
                                             shield_cpu=self.shield_cpu)
        for warning in self.guarantees.warnings:
            log.warning("%s; running with reduced guarantees", warning)
        self.state = LoopState.INACTIVE

    def recover(self) -> None:
        """FAULT → INACTIVE: the fault is acknowledged; outputs stay safe until the next trial."""
        if self.state != LoopState.FAULT:
            raise ParamError(f"recover: the loop is {self.state}, not in fault")
        self.state = LoopState.INACTIVE
        self.faults = []
        self.estop_requested = False

    def close(self) -> None:
        release_guarantees(self.guarantees)
        self.rig.close()
        self.state = LoopState.UNCONFIGURED

    # -- requests (applied at the next tick boundary) --------------------------------------------

    def request_change(self, changes: dict, reply: Callable[[int], None] | None = None) -> None:
        """Validate now, apply at the next tick boundary (at once with no trial running);
        raises ParamError, changing nothing."""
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
        self.pending.append(({"params": params, "limits": new_limits, "changes": changes},
                             reply))
        if self.state != LoopState.ACTIVE:  # no tick boundary to wait for
            self.apply_pending(None, self.tick)

    def use_stimulation(self, stimulation: StimulationMap) -> None:
        """Code the next trials' stimulation with ``stimulation`` (a calibration a protocol run
        made); never during a trial, whose pulses must stay those it started with."""
        if self.state == LoopState.ACTIVE:
            raise ParamError("set_stimulation: a trial is running; change it between trials")
        self.coupling = self.coupling.model_copy(update={"stimulation": stimulation})

    def request_stop(self) -> None:
        self.stop_requested = True

    def request_estop(self) -> None:
        """Stop stimulating now: the running trial faults at its next tick; with none running,
        the loop goes to FAULT at once."""
        self.estop_requested = True
        if self.state != LoopState.ACTIVE:
            self.state = LoopState.FAULT
            self.faults.append(with_fault_words({"tick": self.tick, "reason": "estop",
                                                 "driver_faults": 0}))

    def apply_pending(self, run: TrialRun | None, tick: int) -> None:
        """Apply every queued change at this tick boundary, in arrival order, atomically each."""
        recorder = run.recorder if run is not None else None
        for change, reply in self.pending:
            params, limits = change["params"], change["limits"]
            if params is not None:
                self._hil = (HilController(params, self.coupling) if self._hil is None
                             else self._hil.with_params(params))
                if run is not None:
                    run.control.retune(self._hil)
            if limits is not None:
                self.limits = limits
                if run is not None:
                    run.monitor = SafetyMonitor(limits, self.dt_s)
            if recorder is not None:
                recorder.push_params({"tick": tick, "changes": change["changes"],
                                      "source": "live"})
            if reply is not None:
                reply(tick)
        self.pending.clear()

    # -- status ----------------------------------------------------------------------------------

    def status(self) -> dict:
        return {
            "state": self.state.value,
            "tick": self.tick,
            "phase": Phase(self.phase).name if self.phase is not None else None,
            "faults": list(self.faults),
            "timing": {"lateness_us": self.lateness.summary(), "tet_us": self.tet.summary()},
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

    # -- trials ----------------------------------------------------------------------------------

    def run_trial(self, trial: Trial, recorder: RecordSink | None,
                  on_tick_boundary: Callable[[int], None] | None = None) -> TrialSummary:
        """Run a hopping trial to its end, a collapse, a stop request or a fault."""
        self._require_inactive()
        self._hil = HilController(trial.params, self.coupling)
        return self._run_active(TrialRun(self, HoppingControl(self._hil, trial), trial.ticks,
                                         recorder, on_tick_boundary))

    def run_isometric(self, trial: Trial, pulse_ticks: frozenset[int], recorder: RecordSink | None,
                      amplitude_mv: int | None = None) -> TrialSummary:
        """An isometric contraction: the VCM held at the landing length, pulses on given ticks
        (at ``amplitude_mv``, or by default the stimulation map's, the calibration's amplitude)."""
        self._require_inactive()
        if amplitude_mv is None:
            amplitude_mv = round(self.coupling.stimulation.amplitude_v * 1e3)
        self._hil = HilController(trial.params, self.coupling)
        control: TickController = IsometricHold(self._hil, trial, pulse_ticks, amplitude_mv)
        return self._run_active(TrialRun(self, control, trial.ticks, recorder))

    def _require_inactive(self) -> None:
        if self.state != LoopState.INACTIVE:
            raise ParamError(f"start_trial: the loop is {self.state}; it must be inactive")

    def _run_active(self, run: TrialRun) -> TrialSummary:
        """Activate the rig, approach the first setpoint, run the ticks; however it ends, make
        the rig safe and finish the trial (its END goes to the recorder).

        A signal (KeyboardInterrupt: Ctrl-C, or SIGTERM through the CLI) is logged as an
        ``interrupted`` event and finishes the trial file like any other end, then is raised
        again so the process still stops.
        """
        # stop_requested is not reset here: a stop asked for since the start was accepted stops
        # this trial in its approach
        interrupted = False
        try:
            self.rig.activate()
            self.state = LoopState.ACTIVE
            with cpu_shielded(self.guarantees) as shield, cpu_kept_awake(self.guarantees):
                if shield is not None and shield.tasks_refused:
                    log.warning("CPU %d: %d tasks may not be moved off it (not permitted); "
                                "they may delay the loop", shield.cpu, shield.tasks_refused)
                approach(self, run.monitor, run.control.first_setpoint_um())
                with collector_paused(self.guarantees):
                    start = {"guarantees": self.guarantees.as_dict()}
                    if shield is not None:
                        start["cpu_shield"] = shield.as_dict()
                    run.event(0, "start", start)
                    if self.locked_phase is not None:
                        run.event(0, "phase_lock", self.locked_phase.as_dict())
                    run.run_ticks()
        except ApproachEnded as end:
            self._end_before_first_tick(run, end)
        except KeyboardInterrupt:
            interrupted = True
        finally:
            self._make_safe()
        if interrupted:
            run.summary.status = TrialStatus.INTERRUPTED
            run.event(run.summary.ticks, "interrupted",
                      "a signal stopped the trial (SIGINT or SIGTERM)")
        self.rig.deactivate()  # outputs safe; a fault stays latched until recover()
        if self.state == LoopState.ACTIVE:
            self.state = LoopState.INACTIVE
        self.stop_requested = False
        summary = run.finish()
        if interrupted:
            raise KeyboardInterrupt
        return summary

    def _end_before_first_tick(self, run: TrialRun, end: ApproachEnded) -> None:
        """The trial ends with no tick run: a fault (logged at tick 0) or the operator's stop."""
        if end.reason:
            run.enter_fault(end.reason, 0, end.sample,
                            "during the approach, before the first tick")
        else:
            run.summary.status = TrialStatus.ABORTED
            run.event(0, "stop",
                      "stopped by the operator during the approach, before the first tick")

    def fault(self, reason: FaultReason, tick: int, sample: RigSample,
              detail: str | None = None, fatigue: dict | None = None) -> dict:
        """Latch FAULT; the fault as the summary, the status and the event name it, in words
        (:func:`~hilctl.runtime.safety.with_fault_words`)."""
        if detail is None and reason & FaultReason.RECORDER:
            detail = RECORDER_FAULT_DETAIL
        fault: dict[str, Any] = {"tick": tick, "reason": fault_name(reason),
                                 "driver_faults": int(sample.faults)}
        if fatigue is not None:
            fault["fatigue"] = fatigue
        for why in (self.rig.link_error, self.rig.device_error):
            if why is not None:
                detail = why if detail is None else f"{detail}: {why}"
        if detail is not None:
            fault["detail"] = detail
        fault = with_fault_words(fault)
        self.faults.append(fault)
        self.state = LoopState.FAULT
        return fault

    def _make_safe(self) -> None:
        """Stimulation off and the VCM held where it is."""
        try:
            self.rig.write(self.setpoint_um, True, False)
        except Exception as exc:  # a dead link must not hide the fault that caused it
            self.faults.append({"tick": self.tick, "reason": "safe_state_write_failed",
                                "detail": str(exc)})

    def trial_metadata(self, trial: Trial, rig_config: dict | None, mode: str) -> dict:
        from hilctl.offline.trials import trial_metadata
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
