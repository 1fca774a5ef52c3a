"""A study: a protocol run whose every trial is predicted first, on a preparation known to tire.

A study is an ordinary protocol (``protocols/library/thesis_study.yaml``: the stimulation
calibration, then the thesis's initial-height, gain and offset sets) run by the protocol runner
on any rig. What makes it a study is what this module puts around the rig's executor:

* **the prediction of each trial**, computed before the trial runs, on the preparation the
  latest calibration fitted and held to the rig's limits (:func:`hilctl.offline.trials.run_offline`:
  the loop's own safety check on the commands it would send). It is shown before the trial and
  journaled beside its result (``metrics.prediction``). Once the study's own calibration is made,
  the later trials are predicted from it.
* **the limit rule**: a trial the VCM's travel or slew limit ends on the rig anyway (the
  prediction missed it) was stopped safely by the loop, the tissue unharmed: it is kept as
  ``limited``, its data up to the stop, and the study goes on; any other fault aborts it.
* **the skip rule**: a trial whose prediction ends on a rig limit (VCM travel or slew, load-cell
  range) would end on that fault on the rig, after stimulating the tissue for nothing. It is not
  run (outcome ``not_run``, with the reason) unless the study is forced.
* **the fatigue budget**, before the study starts: the study's stimulation, step by step, replayed
  on one fitted preparation whose fatigue carries from step to step and recovers in the rests
  (:class:`~hilctl.virtual_env.preparation.Preparation`'s fatigue model), gives each reference
  twitch as a fraction of the first, so the step where the fatigue rule would abort the study,
  and how many trials the preparation has in it, are known before tissue is used. The fatigue
  rates are the preparation model's, which a calibration of twitches and tetani does not measure:
  the budget is an estimate to plan by, and the reference twitches measured during the study
  remain the rule.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hilctl.offline.trials import run_offline
from hilctl.protocols.isometric import PRE_STIMULUS_S, pulse_times
from hilctl.protocols.plan import PlannedIsometric, PlannedRest, PlannedTrial, Schedule
from hilctl.protocols.runner import Provenance, StepOutcome, TrialExecutor, TrialOutcome
from hilctl.runtime.safety import SafetyLimits
from hilctl.runtime.status import TrialStatus
from hilctl.virtual_env.hil import CouplingParams
from hilctl.virtual_env.params import ModelParams
from hilctl.virtual_env.preparation import Preparation, PreparationParams
from hilctl.virtual_env.stimulation import (
    NO_TRAIN,
    Calibration,
    StimCode,
    StimulationCode,
    StimulationMap,
)

#: The faults of a trial the hopper asked more of the VCM than it has: the loop stopped it safely.
RIG_LIMIT_FAULTS = frozenset({"vcm_range", "vcm_slew"})
#: The preparation's sub-step in the fatigue replay, as the simulated rigs advance it.
SUBSTEP_S = 0.25e-3
#: Trials replayed past the study's end, repeating its last rest, reference and trial, to count
#: the budget of a preparation the study does not exhaust; a larger budget is "more than" this.
EXTRA_TRIALS_CAP = 30


@dataclass(frozen=True)
class Prediction:
    """How a trial is predicted to go: in ``hilctl run``'s words, with the stimulation it sends."""

    calibration_id: str
    status: TrialStatus
    faults: tuple[dict, ...]
    steady_apex_m: float | None
    hop_frequency_hz: float | None
    stim: np.ndarray  # u per tick, what the stimulation code turns into pulses

    @property
    def limit(self) -> str | None:
        """Why the rig would stop this trial on a safety limit, or None."""
        if self.status != TrialStatus.FAILED or not self.faults:
            return None
        fault = self.faults[0]
        return f"predicted to end on {fault['reason']} at tick {fault['tick']}"

    def summary(self) -> dict[str, Any]:
        return {"calibration_id": self.calibration_id, "status": self.status.value,
                "faults": list(self.faults), "steady_apex_m": self.steady_apex_m,
                "hop_frequency_hz": self.hop_frequency_hz}

    def text(self) -> str:
        if self.limit is not None:
            return self.limit
        apex = "no apex" if self.steady_apex_m is None else f"apex {self.steady_apex_m:.3f} m"
        hz = "" if self.hop_frequency_hz is None else f", {self.hop_frequency_hz:.2f} Hz"
        return f"{self.status.value}, {apex}{hz}"


@dataclass(frozen=True)
class Predictor:
    """A fitted preparation behind a stimulation map, on a rig with a coupling and limits."""

    calibration_id: str
    preparation: PreparationParams
    stimulation: StimulationMap
    coupling: CouplingParams
    limits: SafetyLimits

    @classmethod
    def from_calibration(cls, calibration: Calibration, code: StimCode,
                         coupling: CouplingParams, limits: SafetyLimits) -> Predictor:
        if calibration.model_fit is None:
            raise ValueError(f"calibration {calibration.run_id} has no model fit")
        return cls(calibration.run_id,
                   PreparationParams.model_validate(calibration.model_fit.params),
                   calibration.stimulation_map(code), coupling, limits)

    def predict(self, step: PlannedTrial) -> Prediction:
        result = run_offline(step.trial, prediction=(self.preparation, self.stimulation),
                             coupling=self.coupling, limits=self.limits)
        m = result.metrics
        return Prediction(self.calibration_id, result.status, result.faults,
                          m.get("steady_apex_m"), m.get("hop_frequency_hz"),
                          np.asarray(result.series["stim"], dtype=float))


# -- the fatigue budget ----------------------------------------------------------------------------


@dataclass(frozen=True)
class FatigueBudget:
    """What the study is predicted to leave of the preparation."""

    min_fraction: float | None  # the protocol's fatigue rule, None if it has none
    study_trials: int
    #: (step index, reference twitch as a fraction of the first) for every reference twitch
    references: tuple[tuple[int, float], ...]
    abort_step: int | None  # the first reference twitch predicted below min_fraction
    #: trials the preparation gives before a reference falls below min_fraction; None without a
    #: fatigue rule; ``study_trials + EXTRA_TRIALS_CAP`` when capped
    trials_left: int | None
    capped: bool

    def text(self) -> str:
        if self.min_fraction is None:
            return f"{self.study_trials} trials; the protocol has no fatigue rule"
        last = self.references[-1][1] if self.references else 1.0
        if self.abort_step is not None:
            return (f"fatigue budget: {self.trials_left} of the study's {self.study_trials} "
                    f"trials before a reference twitch falls below {self.min_fraction:g} × the "
                    f"first (predicted at step {self.abort_step}): the study would abort")
        more = "more than " if self.capped else ""
        return (f"fatigue budget: {more}{self.trials_left} trials against the study's "
                f"{self.study_trials}; the last reference twitch is predicted at {last:.2f} × "
                f"the first (the rule aborts below {self.min_fraction:g})")

    def summary(self) -> dict[str, Any]:
        return {"min_fraction": self.min_fraction, "study_trials": self.study_trials,
                "references": [{"index": i, "fraction": f} for i, f in self.references],
                "abort_step": self.abort_step, "trials_left": self.trials_left,
                "capped": self.capped}


class _TiringPreparation:
    """One preparation stimulated as the study would stimulate it, its fatigue carried over:
    isometric at the optimum length (fatigue follows the activation, not the length)."""

    def __init__(self, params: PreparationParams, stimulation: StimulationMap) -> None:
        base = ModelParams()
        self.prep = Preparation(params, SUBSTEP_S, base.l_opt_m, base=base)
        self.l_ce_m = base.l_opt_m
        self.stimulation = stimulation
        self.width_s = stimulation.pulse_width_us * 1e-6

    def contraction(self, step: PlannedIsometric) -> float:
        """Stimulate as the step does; its peak force."""
        amplitude_v = step.amplitude_v if step.amplitude_v is not None \
            else self.stimulation.amplitude_v
        width_s = step.pulse_width_ms * 1e-3 if step.pulse_width_ms is not None \
            else self.width_s
        pulses = [PRE_STIMULUS_S + t for t in pulse_times(step.rate_pps, step.train_s)]
        n = round((PRE_STIMULUS_S + step.duration_s) / SUBSTEP_S)
        peak, prep, next_pulse = 0.0, self.prep, 0
        for k in range(n):
            while next_pulse < len(pulses) and pulses[next_pulse] <= k * SUBSTEP_S:
                prep.pulse(amplitude_v, width_s)
                next_pulse += 1
            peak = max(peak, prep.advance_fibre(self.l_ce_m, 0.0))
        return peak

    def trial(self, step: PlannedTrial, stim: np.ndarray) -> None:
        """Send the pulses the stimulation code makes of the predicted trial's u."""
        dt = step.trial.params.dt_s
        code = StimulationCode(self.stimulation, dt)
        substeps = max(1, round(dt / SUBSTEP_S))
        prep, phase = self.prep, NO_TRAIN
        for u in stim.tolist():
            phase, fire, amplitude_mv = code.pulse(phase, u)
            if fire:
                prep.pulse(amplitude_mv * 1e-3, self.width_s)
            for _ in range(substeps):
                prep.advance_fibre(self.l_ce_m, 0.0)

    def rest(self, duration_s: float) -> None:
        self.prep.rest(duration_s)


def fatigue_budget(schedule: Schedule, predictor: Predictor,
                   predictions: dict[int, Prediction], force: bool = False) -> FatigueBudget:
    """Replay the study's stimulation on one preparation (see the module docstring); a trial
    the skip rule leaves out (``predictions`` ending on a limit, unless ``force``) stimulates
    nothing."""
    fatigue = schedule.loaded.protocol.abort.fatigue
    min_fraction = fatigue.min_fraction if fatigue is not None else None
    tiring = _TiringPreparation(predictor.preparation, predictor.stimulation)
    trials = [s for s in schedule.steps if isinstance(s, PlannedTrial)]
    references: list[tuple[int, float]] = []
    first: float | None = None
    done = 0
    abort_step: int | None = None

    def walk(steps: Iterator[Any]) -> bool:
        """Stimulate through ``steps``; True when a reference twitch falls below the rule."""
        nonlocal first, done, abort_step
        for step in steps:
            if isinstance(step, PlannedRest):
                tiring.rest(step.duration_s)
            elif isinstance(step, PlannedIsometric):
                peak = tiring.contraction(step)
                if step.reference:
                    first = first or peak
                    fraction = peak / first if first > 0.0 else 0.0
                    references.append((step.index, fraction))
                    if min_fraction is not None and fraction < min_fraction:
                        abort_step = step.index
                        return True
            else:
                prediction = predictions[step.index]
                if force or prediction.limit is None:
                    tiring.trial(step, prediction.stim)
                done += 1
        return False

    if walk(iter(schedule.steps)) or min_fraction is None or not trials:
        return FatigueBudget(min_fraction, len(trials), tuple(references), abort_step,
                             done if min_fraction is not None else None, False)
    own = tuple(references)  # the extrapolation's reference twitches are not the study's
    cycle = _last_cycle(schedule)
    for _ in range(EXTRA_TRIALS_CAP):
        if walk(iter(cycle)):
            return FatigueBudget(min_fraction, len(trials), own, None, done, False)
    return FatigueBudget(min_fraction, len(trials), own, None, done, True)


def _last_cycle(schedule: Schedule) -> list[Any]:
    """The steps from the one after the second-to-last trial through the last trial: the
    study's own rhythm of rest, reference twitch and trial, repeated to count past its end."""
    trial_at = [i for i, s in enumerate(schedule.steps) if isinstance(s, PlannedTrial)]
    start = trial_at[-2] + 1 if len(trial_at) > 1 else 0
    return list(schedule.steps[start:trial_at[-1] + 1])


# -- the plan and the executor ---------------------------------------------------------------------


@dataclass(frozen=True)
class StudyPlan:
    predictions: dict[int, Prediction]  # by step index
    budget: FatigueBudget

    @property
    def not_run(self) -> list[int]:
        return [i for i, p in self.predictions.items() if p.limit is not None]


def plan_study(schedule: Schedule, predictor: Predictor, force: bool = False,
               on_trial: Callable[[int, int], None] | None = None) -> StudyPlan:
    """Every trial of ``schedule`` predicted, and the fatigue budget; ``on_trial(i, n)`` after
    each prediction (they take a second or two each)."""
    trials = [s for s in schedule.steps if isinstance(s, PlannedTrial)]
    predictions = {}
    for i, step in enumerate(trials):
        predictions[step.index] = predictor.predict(step)
        if on_trial is not None:
            on_trial(i + 1, len(trials))
    return StudyPlan(predictions, fatigue_budget(schedule, predictor, predictions, force))


class PredictingExecutor:
    """The rig's executor with the study's prediction and skip rule in front of each trial."""

    def __init__(self, inner: TrialExecutor, predictor: Predictor, *, force: bool = False,
                 report: Callable[[str], None] = print) -> None:
        self.inner, self.predictor, self.force, self.report = inner, predictor, force, report
        self.simulated = inner.simulated

    def use_calibration(self, calibration: Calibration) -> None:
        """Predict the later trials from this calibration (the study's own, once made)."""
        self.predictor = Predictor.from_calibration(
            calibration, self.predictor.stimulation.code, self.predictor.coupling,
            self.predictor.limits)
        self.report(f"the study's predictions use calibration {calibration.run_id}")

    def run_trial(self, step: PlannedTrial, out_path: Path, provenance: Provenance
                  ) -> TrialOutcome:
        prediction = self.predictor.predict(step)
        where = f"step {step.index} ({step.label or step.source})"
        self.report(f"{where}: predicted {prediction.text()}")
        if prediction.limit is not None and not self.force:
            reason = f"{prediction.limit}; not run (--force runs it)"
            self.report(f"{where}: {reason}")
            return TrialOutcome(status=StepOutcome.NOT_RUN,
                                metrics={"prediction": prediction.summary(), "not_run": reason})
        outcome = self.inner.run_trial(step, out_path, provenance)
        reasons = set(outcome.metrics.get("fault_reasons") or ())
        if outcome.status == StepOutcome.FAULT and reasons and reasons <= RIG_LIMIT_FAULTS:
            self.report(f"{where}: ended by the rig's limits ({outcome.metrics.get('fault')}); "
                        f"the rig is safe and the study goes on")
            outcome = outcome.model_copy(update={"status": StepOutcome.LIMITED})
            recover = getattr(self.inner, "recover", None)
            if recover is not None:  # the loop latched the stop: acknowledged, as an operator
                recover()
        return replace_metrics(outcome, prediction=prediction.summary())

    def run_isometric(self, step: PlannedIsometric, out_path: Path, provenance: Provenance
                      ) -> TrialOutcome:
        return self.inner.run_isometric(step, out_path, provenance)

    def rest(self, duration_s: float, wait_s: float) -> None:
        self.inner.rest(duration_s, wait_s)


def replace_metrics(outcome: TrialOutcome, **extra: Any) -> TrialOutcome:
    return outcome.model_copy(update={"metrics": {**outcome.metrics, **extra}})

