"""Protocols on a real-time rig: every step through the 2 kHz loop, one rig for the whole run.

:class:`RealtimeExecutor` is the :class:`protocols.runner.TrialExecutor` of ``hilctl protocol run
--rig sim|CONFIG.toml``. It opens the rig (starting ``hilctl rig-sim`` for ``sim``) at the first
step and keeps it, with one loop runtime, until :meth:`close`; each trial or contraction gets its
own ring and recorder process and so its own MCAP file, with the run's provenance in its metadata.
"""

from __future__ import annotations

import contextlib
import subprocess
import time
from pathlib import Path

from drivers.rig import open_rig
from hilctl.loop import LoopRuntime, TrialSummary
from hilctl.recorder import start_recorder_process
from hilctl.rigs import rig_configuration
from hilctl.ring import TickRing
from hilctl.safety import SafetyLimits
from hilctl.trial_log import read_trial_log
from protocols.isometric import contraction_metrics
from protocols.offline import PRE_STIMULUS_S, pulse_times
from protocols.plan import PlannedIsometric, PlannedTrial
from protocols.runner import Provenance, TrialOutcome
from virtual_env.hil import CouplingParams
from virtual_env.metrics import trial_metrics
from virtual_env.params import Trial


class RealtimeExecutor:
    def __init__(self, rig: str, coupling: CouplingParams, limits: SafetyLimits, seed: int = 0,
                 realtime: bool = True, sample_timeout_ticks: int | None = None) -> None:
        self.simulated = rig == "sim"
        self._rig, self._coupling, self._limits = rig, coupling, limits
        self._seed, self._realtime = seed, realtime
        self._sample_timeout_ticks = sample_timeout_ticks
        self._stack = contextlib.ExitStack()
        self._runtime: LoopRuntime | None = None
        self._rig_meta: dict = {}

    def _loop(self) -> LoopRuntime:
        if self._runtime is None:
            config, self._rig_meta = self._stack.enter_context(
                rig_configuration(self._rig, self._coupling, self._seed,
                                  sample_timeout_ticks=self._sample_timeout_ticks))
            runtime = LoopRuntime(open_rig(config), self._coupling, self._limits,
                                  realtime=self._realtime)
            runtime.configure()
            self._stack.callback(runtime.close)
            self._runtime = runtime
        return self._runtime

    def _recorded(self, trial: Trial, out: Path, provenance: Provenance, run) -> TrialSummary:
        runtime = self._loop()
        metadata = runtime.trial_metadata(trial, self._rig_meta, "protocol-realtime")
        metadata["hilctl.protocol"] = provenance.model_dump(mode="json")
        with TickRing.create() as ring:
            recorder = start_recorder_process(ring.name, out, metadata, trial.params.dt_s,
                                              time.time_ns())
            try:
                return run(runtime, ring)
            finally:
                try:
                    recorder.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    recorder.terminate()
                    recorder.wait(timeout=30)

    def run_trial(self, step: PlannedTrial, out_path: Path, provenance: Provenance
                  ) -> TrialOutcome:
        summary = self._recorded(step.trial, out_path, provenance,
                                 lambda rt, ring: rt.run_trial(step.trial, ring))
        log = read_trial_log(out_path)
        metrics = trial_metrics(log.columns, step.trial.params, summary.status == "collapsed")
        metrics["peak_force_n"] = float(log.columns["force_n"].max()) if summary.ticks else 0.0
        metrics["timing"] = summary.timing
        return TrialOutcome(status=_outcome(summary), metrics=metrics, mcap_path=out_path)

    def run_isometric(self, step: PlannedIsometric, out_path: Path, provenance: Provenance
                      ) -> TrialOutcome:
        dt = Trial().params.dt_s
        record = Trial(duration_s=PRE_STIMULUS_S + step.duration_s)
        times = pulse_times(step.rate_pps, step.train_s)
        pulses = frozenset(round((PRE_STIMULUS_S + t) / dt) for t in times)
        summary = self._recorded(record, out_path, provenance,
                                 lambda rt, ring: rt.run_isometric(record, pulses, ring))
        cols = read_trial_log(out_path).columns
        metrics = contraction_metrics(cols["time_s"], cols["force_n"], PRE_STIMULUS_S,
                                      PRE_STIMULUS_S + times[-1])
        return TrialOutcome(status=_outcome(summary), metrics=metrics, mcap_path=out_path)

    def rest(self, duration_s: float) -> None:
        time.sleep(duration_s)  # the rig stays configured, outputs safe

    def close(self) -> None:
        self._stack.close()
        self._runtime = None


def _outcome(summary: TrialSummary) -> str:
    return {"done": "completed", "collapsed": "collapsed"}.get(summary.status, "fault")
