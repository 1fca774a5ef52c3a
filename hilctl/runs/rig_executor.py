"""Protocols on a real-time rig: every step through the 2 kHz loop, one rig for the whole run.

:class:`RealtimeExecutor` is the :class:`hilctl.protocols.runner.TrialExecutor` of ``hilctl
protocol run --rig sim|lockstep|CONFIG.toml``. It opens the rig at the first step (``sim`` starts
``hilctl rig-sim``; ``lockstep`` runs the emulator in-process, one rig tick per loop tick, on a
virtual clock) and keeps it, with one loop runtime, until :meth:`close`. Each trial or contraction
gets its own ring and recorder process, and so its own MCAP file with the run's provenance.
"""

from __future__ import annotations

import contextlib
import time
from functools import partial
from pathlib import Path

from hilctl.drivers.rig import open_rig
from hilctl.errors import UserError
from hilctl.protocols.isometric import isometric_recording, isometric_results, pulse_amplitude_mv
from hilctl.protocols.plan import PlannedIsometric, PlannedTrial
from hilctl.protocols.runner import Provenance, TrialOutcome
from hilctl.recording.trial_log import read_trial_log
from hilctl.runs.calibration import uncalibrated_bench
from hilctl.runs.timeline import RunTimeline
from hilctl.runtime.manager import LoopRuntime
from hilctl.runtime.recorded import run_recorded
from hilctl.runtime.rigs import (
    DEFAULT_SIM_PROTOCOL,
    LOCKSTEP,
    SIMULATED_RIGS,
    SimProtocol,
    SimRigProcess,
    lockstep_rig,
    rig_configuration,
    sim_rig_configuration,
    sim_rig_process,
)
from hilctl.runtime.rt import VirtualClock
from hilctl.runtime.safety import SafetyLimits
from hilctl.runtime.status import LoopState, TrialStatus, TrialSummary
from hilctl.virtual_env.hil import CouplingParams
from hilctl.virtual_env.metrics import trial_metrics
from hilctl.virtual_env.params import Trial
from hilctl.virtual_env.stimulation import StimulationMap


class RealtimeExecutor:
    def __init__(self, rig: str, coupling: CouplingParams, limits: SafetyLimits, seed: int = 0,
                 realtime: bool = True, sample_timeout_ticks: int | None = None,
                 protocol: SimProtocol = DEFAULT_SIM_PROTOCOL) -> None:
        self.simulated = rig in SIMULATED_RIGS
        self._rig, self._coupling, self._limits = rig, coupling, limits
        self._seed, self._realtime = seed, realtime
        self._sample_timeout_ticks = sample_timeout_ticks
        self._protocol = protocol
        self._stack = contextlib.ExitStack()
        self._runtime: LoopRuntime | None = None
        self._rig_meta: dict = {}
        self._timeline = RunTimeline()
        self._sim: SimRigProcess | None = None

    def _loop(self) -> LoopRuntime:
        if self._runtime is None:
            if self._rig == LOCKSTEP:
                runtime = self._lockstep_runtime()
            else:
                if self._rig == "sim":
                    self._sim = self._stack.enter_context(
                        sim_rig_process(self._coupling, self._seed, protocol=self._protocol))
                    config, self._rig_meta = sim_rig_configuration(
                        self._sim, self._coupling, self._sample_timeout_ticks)
                else:
                    config, self._rig_meta = self._stack.enter_context(
                        rig_configuration(self._rig, self._coupling, self._seed,
                                          sample_timeout_ticks=self._sample_timeout_ticks,
                                          sim_protocol=self._protocol))
                runtime = LoopRuntime(open_rig(config), self._coupling, self._limits,
                                      realtime=self._realtime)
            runtime.configure()
            self._stack.callback(runtime.close)
            self._runtime = runtime
        return self._runtime

    def _lockstep_runtime(self) -> LoopRuntime:
        rig, self._rig_meta = lockstep_rig(self._coupling, self._seed, protocol=self._protocol)
        return LoopRuntime(rig, self._coupling, self._limits, realtime=False,
                           clock=VirtualClock())

    def _recorded(self, trial: Trial, out: Path, provenance: Provenance, run) -> TrialSummary:
        runtime = self._loop()
        lockstep = self._rig == LOCKSTEP
        metadata = runtime.trial_metadata(
            trial, self._rig_meta, "protocol-lockstep" if lockstep else "protocol-realtime")
        metadata["hilctl.trial"]["trial_id"] = provenance.trial_id
        metadata["hilctl.protocol"] = provenance.model_dump(mode="json")
        return run_recorded(out, metadata, trial.params.dt_s, partial(run, runtime),
                            lockstep=lockstep, start_time_ns=self._timeline.start(trial.duration_s))

    def run_trial(self, step: PlannedTrial, out_path: Path, provenance: Provenance
                  ) -> TrialOutcome:
        problem = uncalibrated_bench(self._rig, self._coupling.stimulation)
        if problem is not None:
            raise UserError(problem)
        summary = self._recorded(step.trial, out_path, provenance,
                                 lambda rt, ring: rt.run_trial(step.trial, ring))
        log = read_trial_log(out_path)
        collapsed = summary.status == TrialStatus.COLLAPSED
        metrics = trial_metrics(log.columns, step.trial.params, collapsed)
        metrics["peak_force_n"] = float(log.columns["force_n"].max()) if summary.ticks else 0.0
        metrics["timing"] = summary.timing
        return TrialOutcome(status=summary.status.outcome, metrics=_with_fault(metrics, summary),
                            mcap_path=out_path)

    def run_isometric(self, step: PlannedIsometric, out_path: Path, provenance: Provenance
                      ) -> TrialOutcome:
        record_s, pulses, last_pulse_s = isometric_recording(
            step.rate_pps, step.train_s, step.duration_s, Trial().params.dt_s)
        record = Trial(duration_s=record_s)
        amplitude_mv = pulse_amplitude_mv(step.amplitude_v)
        summary = self._recorded(record, out_path, provenance,
                                 lambda rt, ring: rt.run_isometric(record, pulses, ring,
                                                                   amplitude_mv))
        cols = read_trial_log(out_path).columns
        metrics = isometric_results(cols["time_s"], cols["force_n"], last_pulse_s, step.rate_pps)
        return TrialOutcome(status=summary.status.outcome, metrics=_with_fault(metrics, summary),
                            mcap_path=out_path)

    def recover(self) -> None:
        """Acknowledge the loop's fault (a study's trial its rig's limits ended, the rig safe),
        so that the next step may start."""
        if self._runtime is not None and self._runtime.state == LoopState.FAULT:
            self._runtime.recover()

    def use_stimulation(self, stimulation: StimulationMap) -> None:
        """The run's later trials code their stimulation with ``stimulation`` (a calibration
        the run made)."""
        self._coupling = self._coupling.model_copy(update={"stimulation": stimulation})
        if self._runtime is not None:
            self._runtime.coupling = self._coupling

    def rest(self, duration_s: float, wait_s: float) -> None:
        """The rig stays configured, outputs safe. The lock-step rig's preparation rests the
        whole ``duration_s`` at once, in model time, with no wait (it has no wall clock).
        rig-sim's rests ``wait_s`` on its own clock and is told the rest of ``duration_s``
        over its rest channel; a bench's tissue rests what is waited, ``wait_s``. The run's
        files leave the whole ``duration_s`` between them on its timeline."""
        self._timeline.rest(duration_s)
        if self._rig == LOCKSTEP:
            if self._runtime is not None:  # before the first step the preparation is fresh
                self._runtime.rig.rest(duration_s)  # type: ignore[attr-defined]
            return
        if self._sim is not None and duration_s > wait_s:
            self._sim.rest(duration_s - wait_s)
        time.sleep(wait_s)

    def close(self) -> None:
        self._stack.close()
        self._runtime = self._sim = None


def _with_fault(metrics: dict, summary: TrialSummary) -> dict:
    """``metrics`` with the trial's faults in words under ``fault``, which the run's abort
    reason quotes (as the service's executor gives its registry error), and their reasons
    under ``fault_reasons`` (a study goes on after a trial its rig's limits ended)."""
    if not summary.faults:
        return metrics
    said = "; ".join(f"{f.get('text') or f['reason']} at tick {f['tick']}" for f in summary.faults)
    return {**metrics, "fault": said, "fault_reasons": [f["reason"] for f in summary.faults]}
