"""A study (hilctl/runs/study.py): each trial predicted before it runs, the trials predicted to
end on a rig limit left out, the fatigue budget, and the run resumable — on the offline rig and
small protocols, so every rule is seen in seconds."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from hilctl.cli import main
from hilctl.commands.protocol import resolve
from hilctl.protocols.plan import expand
from hilctl.protocols.runner import JOURNAL, Journal, ProtocolRunner, StepOutcome, TrialOutcome
from hilctl.protocols.schema import parse_protocol
from hilctl.runs.offline_executor import OfflineExecutor
from hilctl.runs.study import EXTRA_TRIALS_CAP, PredictingExecutor, Predictor, fatigue_budget
from hilctl.runtime.safety import SafetyLimits
from hilctl.runtime.status import TrialStatus
from hilctl.virtual_env.calibration_data import default_calibration
from hilctl.virtual_env.hil import CouplingParams
from hilctl.virtual_env.stimulation import DEFAULT_STIM_CODE

# G_n 2 at offset 0.05 leaves the VCM's travel on the simulated rigs (test_prediction_limits);
# G_n 4 at offset 0.1 hops within it
TWO_TRIALS = """
metadata: {name: two_cells, version: "1.0", description: "one cell the rig can run, one it cannot"}
defaults: {delay_ms: 20.0, initial_height_m: 1.2, duration_s: 2.0}
steps:
  - {kind: trial, label: hops, gain: 4.0, offset: 0.1}
  - {kind: rest, duration_s: 0.0}
  - {kind: trial, label: out of travel, gain: 2.0, offset: 0.05, duration_s: 4.0}
"""


def _write(tmp_path: Path, text: str, name: str = "study.yaml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def _predictor() -> Predictor:
    return Predictor.from_calibration(default_calibration(), DEFAULT_STIM_CODE, CouplingParams(),
                                      SafetyLimits())


def _steps(path: Path) -> list[dict]:
    """The journal's step_completed records of the one run under ``path``."""
    (run_dir,) = (path / "protocol_runs").iterdir()
    return [r for r in Journal(run_dir / JOURNAL).records() if r["event"] == "step_completed"]


def test_plan_flags_the_trial_the_rig_would_stop(tmp_path, capsys):
    assert main(["study", "plan", str(_write(tmp_path, TWO_TRIALS)), "--json"]) == 0
    plan = json.loads(capsys.readouterr().out)
    hops, out = plan["trials"]
    assert hops["status"] == TrialStatus.DONE and hops["not_run"] is None
    assert hops["steady_apex_m"] > 0.0
    assert out["status"] == TrialStatus.FAILED
    assert out["not_run"].startswith("predicted to end on vcm_range at tick ")
    assert plan["fatigue_budget"]["trials_left"] is None  # the protocol has no fatigue rule


def test_a_run_leaves_out_the_trial_predicted_to_fail_and_journals_why(tmp_path, capsys):
    study = _write(tmp_path, TWO_TRIALS)
    assert main(["study", "run", str(study), "--data-dir", str(tmp_path)]) == 0
    printed = capsys.readouterr().out
    assert "SKIP" in printed and "not run (--force runs it)" in printed
    hops, _rest, out = _steps(tmp_path)
    assert hops["status"] == StepOutcome.COMPLETED
    assert hops["metrics"]["prediction"]["status"] == TrialStatus.DONE
    assert Path(hops["mcap_path"]).is_file()
    assert out["status"] == StepOutcome.NOT_RUN and out["mcap_path"] is None
    assert out["metrics"]["not_run"].startswith("predicted to end on vcm_range")
    assert not list((tmp_path / "protocol_runs").glob("*/002-trial-*.mcap"))


def test_force_runs_it_anyway(tmp_path):
    study = _write(tmp_path, TWO_TRIALS)
    assert main(["study", "run", str(study), "--data-dir", str(tmp_path), "--force"]) == 0
    _, _, out = _steps(tmp_path)
    assert out["status"] == StepOutcome.COMPLETED  # the offline rig has no travel to leave
    assert out["metrics"]["prediction"]["status"] == TrialStatus.FAILED


class _CutAt:
    """The offline rig, interrupted (as by a crash) on the first attempt at one step."""

    simulated = True

    def __init__(self, index: int) -> None:
        self.inner, self.index, self.ran = OfflineExecutor(sleep=lambda _s: None), index, []

    def run_trial(self, step, out_path, provenance):
        if step.index == self.index and provenance.attempt == 1:
            raise KeyboardInterrupt
        self.ran.append(step.index)
        return self.inner.run_trial(step, out_path, provenance)

    def run_isometric(self, step, out_path, provenance):
        return self.inner.run_isometric(step, out_path, provenance)

    def rest(self, duration_s, wait_s):
        self.inner.rest(duration_s, 0.0)


def test_resume_runs_only_what_the_first_invocation_did_not_finish(tmp_path):
    three = TWO_TRIALS + "  - {kind: trial, label: again, gain: 4.0, offset: 0.12}\n"
    schedule = expand(parse_protocol(three))
    rig = _CutAt(index=3)
    runner = ProtocolRunner(schedule, PredictingExecutor(rig, _predictor(), report=str),
                            tmp_path)
    with pytest.raises(KeyboardInterrupt):
        runner.run()
    run_id = runner.progress.run_id
    result = ProtocolRunner(schedule, PredictingExecutor(rig, _predictor(), report=str),
                            tmp_path).run(resume=run_id)
    assert result.skipped == [0, 1, 2] and result.ran == [3]
    assert rig.ran == [0, 3]  # step 2 was left out by its prediction, once, not run on resume


def test_the_studys_own_calibration_predicts_its_later_trials(tmp_path):
    calibrate_then_hop = """
metadata: {name: calibrate_then_hop, version: "1.0", description: a study in miniature}
defaults: {delay_ms: 20.0, initial_height_m: 1.2, duration_s: 1.0, pulse_width_ms: 0.2,
           amplitude_v: 10.0}
steps:
  - {kind: twitch, label: nerve contact}
  - {kind: force_frequency, rates_pps: [30, 70, 120], train_s: 0.2, rest_s: 0.0}
  - {kind: amplitude, amplitudes_v: [1.5, 3, 5, 10], rate_pps: 80, train_s: 0.2, rest_s: 0.0}
  - {kind: trial, gain: 4.0, offset: 0.1}
"""
    study = _write(tmp_path, calibrate_then_hop)
    assert main(["study", "run", str(study), "--data-dir", str(tmp_path)]) == 0
    trial = _steps(tmp_path)[-1]
    (run_dir,) = (tmp_path / "protocol_runs").iterdir()
    assert trial["metrics"]["prediction"]["calibration_id"] == run_dir.name
    assert default_calibration().run_id != run_dir.name


# -- the fatigue budget on constructed schedules ---------------------------------------------------

REFERENCE = "{kind: twitch, reference: true, label: fatigue reference}"


def _budget(steps: str, min_fraction: float | None):
    abort = f"abort: {{fatigue: {{min_fraction: {min_fraction}}}}}\n" if min_fraction else ""
    text = (f'metadata: {{name: budget, version: "1.0", description: fatigue}}\n'
            f"defaults: {{delay_ms: 20.0, initial_height_m: 1.2, duration_s: 3.0, "
            f"pulse_width_ms: 0.2, amplitude_v: 10.0}}\n{abort}steps:\n{steps}")
    schedule = expand(parse_protocol(text))
    predictor = _predictor()
    predictions = {s.index: predictor.predict(s) for s in schedule.steps if s.kind == "trial"}
    return fatigue_budget(schedule, predictor, predictions)


def test_a_tetanus_tires_the_preparation_and_a_long_rest_restores_it():
    tire = "  - {kind: tetanus, rate_pps: 100, train_s: 1.0}\n"
    tired = _budget(f"  - {REFERENCE}\n{tire}  - {REFERENCE}\n", None)
    rested = _budget(f"  - {REFERENCE}\n{tire}  - {{kind: rest, duration_s: 7200.0}}\n"
                     f"  - {REFERENCE}\n", None)
    assert tired.references[0] == (0, 1.0)
    assert tired.references[1][1] < 0.99
    assert rested.references[-1][1] > tired.references[1][1]
    assert rested.references[-1][1] > 0.995  # recovered (the first twitch recruits a little less)


def test_the_budget_counts_trials_to_the_abort_fraction():
    # a first contraction recruits the nerve's fibres fully, and the first reference follows its
    # rest; then hard trials 10 s apart, each followed by a reference twitch
    warm = "  - {kind: tetanus, rate_pps: 30, train_s: 0.2}\n  - {kind: rest, duration_s: 3600}\n"
    cycle = (f"{warm}  - {REFERENCE}\n  - kind: repeat\n    count: 4\n    steps:\n"
             f"      - {{kind: trial, gain: 8.0, offset: 0.1, duration_s: 10.0}}\n"
             f"      - {{kind: rest, duration_s: 10.0}}\n      - {REFERENCE}\n")
    strict = _budget(cycle, 0.9)
    fractions = [f for _, f in strict.references]
    assert fractions[0] == 1.0 and fractions == sorted(fractions, reverse=True)
    assert fractions[-1] < 0.9 <= fractions[-2]
    assert strict.abort_step == strict.references[-1][0]
    assert strict.trials_left == len(fractions) - 1 and strict.study_trials == 4
    assert "the study would abort" in strict.text()
    lax = _budget(cycle, 0.01)
    assert lax.abort_step is None and lax.capped
    assert lax.trials_left == 4 + EXTRA_TRIALS_CAP
    assert "more than" in lax.text()


def test_the_thesis_study_is_a_protocol_of_the_library():
    schedule = expand(resolve("thesis_study"))
    trials = [s for s in schedule.steps if s.kind == "trial"]
    assert len(trials) == 15
    assert {s.label for s in trials} == {"initial height", "feedback gain", "stimulation offset"}
    assert schedule.loaded.protocol.abort.fatigue.min_fraction == 0.7


# -- the report ------------------------------------------------------------------------------------

SMALL_STUDY = """
metadata: {name: small_study, version: "1.0", description: the thesis's three sets in miniature}
defaults: {delay_ms: 20.0, duration_s: 3.0}
steps:
  - kind: set
    label: initial height
    gain: 4.0
    offset: 0.1
    values: {initial_height_m: [1.1, 1.15, 1.2]}
  - kind: set
    label: feedback gain
    offset: 0.1
    initial_height_m: 1.2
    values: {gain: [3.0, 4.0, 5.0]}
  - kind: set
    label: stimulation offset
    gain: 4.0
    initial_height_m: 1.2
    values: {offset: [0.08, 0.1, 0.12]}
"""


def test_the_report_redraws_the_sets_and_judges_each_hypothesis(tmp_path):
    study = _write(tmp_path, SMALL_STUDY)
    assert main(["study", "run", str(study), "--rig", "lockstep",
                 "--data-dir", str(tmp_path)]) == 0
    (run_dir,) = (tmp_path / "protocol_runs").iterdir()
    assert main(["study", "report", run_dir.name, "--data-dir", str(tmp_path)]) == 0
    page = (run_dir / "study-report.html").read_text()
    for hypothesis in ("1. the leg is spring-like", "2. one energy state",
                       "3. height and frequency modulated by gain and offset"):
        assert hypothesis in page
    # three set figures, the convergence plot, two work loops
    assert page.count("data:image/png;base64,") == 6
    assert "Figs. 4-3, 4-8" in page and "Figs. 4-4, 4-10" in page and "Figs. 4-5, 4-11" in page
    assert page.count("<tr>") >= 9 + 1  # a row per trial


def test_trend_statistics_on_constructed_series():
    from hilctl.analysis.study_report import trend

    x = [1.0, 2.0, 3.0, 4.0, 5.0]
    clear = trend(x, [2.0 * v + e for v, e in zip(x, [0.01, -0.02, 0.0, 0.02, -0.01], strict=True)])
    assert clear["slope"] == pytest.approx(2.0, abs=0.02) and clear["p"] < 1e-4
    assert clear["per_point"] == 1.0
    noisy = trend(x, [1.0, 1.3, 0.8, 1.2, 1.1])
    assert noisy["p"] > 0.05 and noisy["per_point"] > 1.0
    assert math.isnan(trend([1.0, 2.0], [1.0, 2.0])["p"])  # too few points


class _StoppedBy:
    """A rig whose every trial the loop ends on ``reason`` (as the VCM's travel would)."""

    simulated = True

    def __init__(self, reason: str) -> None:
        self.reason, self.ran, self.recovered = reason, [], 0

    def recover(self):
        self.recovered += 1

    def run_trial(self, step, out_path, provenance):
        self.ran.append(step.index)
        return TrialOutcome(status=StepOutcome.FAULT, metrics={
            "peak_force_n": 1.0, "fault": f"{self.reason}: stopped at tick 9",
            "fault_reasons": [self.reason]})

    def run_isometric(self, step, out_path, provenance):
        raise AssertionError("no contraction here")

    def rest(self, duration_s, wait_s):
        pass


@pytest.mark.parametrize(("reason", "goes_on"), [("vcm_range", True), ("vcm_slew", True),
                                                 ("sensor", False), ("estop", False)])
def test_a_trial_the_rigs_limits_end_is_kept_and_the_study_goes_on(tmp_path, reason, goes_on):
    two = """
metadata: {name: two_hops, version: "1.0", description: two cells the prediction passes}
defaults: {delay_ms: 20.0, initial_height_m: 1.2, duration_s: 2.0, gain: 4.0}
steps:
  - {kind: trial, offset: 0.1}
  - {kind: trial, offset: 0.12}
"""
    rig = _StoppedBy(reason)
    result = ProtocolRunner(expand(parse_protocol(two)),
                            PredictingExecutor(rig, _predictor(), report=str), tmp_path).run()
    assert (result.status == "finished") is goes_on
    assert rig.ran == ([0, 1] if goes_on else [0])
    assert rig.recovered == (2 if goes_on else 0)  # the latched stop acknowledged, each time
    (run_dir,) = tmp_path.iterdir()
    first = next(r for r in Journal(run_dir / JOURNAL).records()
                 if r["event"] == "step_completed")
    assert first["status"] == (StepOutcome.LIMITED if goes_on else StepOutcome.FAULT)
