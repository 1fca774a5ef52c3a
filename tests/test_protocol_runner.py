"""The protocol runner: journal, resume without re-running, abort rules, rests, progress.

Most tests drive it with a deterministic scripted executor (the hardware edge); the last ones run
the shipped initial-height set and the calibration on the offline simulation.
"""

from __future__ import annotations

import json
import math
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from hilctl.commands.protocol import LIBRARY
from hilctl.protocols.errors import ProtocolInputError
from hilctl.protocols.isometric import contraction_metrics
from hilctl.protocols.plan import PlannedIsometric, PlannedTrial, plan_protocol
from hilctl.protocols.runner import (
    JOURNAL,
    Journal,
    Progress,
    ProtocolRunner,
    RunState,
    TrialOutcome,
)
from hilctl.protocols.schema import load_protocol, parse_protocol
from hilctl.recording.trial_log import read_trial_log
from hilctl.registry import Registry
from hilctl.runs.offline_executor import OfflineExecutor, first_hops
from hilctl.virtual_env.params import ModelParams, Trial
from hilctl.virtual_env.simulation import simulate


class ScriptedExecutor:
    """A rig whose outcomes are scripted per step index: peaks, faults, and one crash."""

    def __init__(self, peaks: dict[int, float] | None = None, crash_at: int | None = None,
                 fault_at: int | None = None, simulated: bool = True) -> None:
        self.peaks = peaks or {}
        self.crash_at = crash_at
        self.fault_at = fault_at
        self.simulated = simulated
        self.calls: list[tuple[int, str]] = []
        self.rests: list[float] = []
        self.provenance = []

    def _outcome(self, step, out_path: Path, provenance) -> TrialOutcome:
        self.calls.append((step.index, out_path.name))
        self.provenance.append(provenance)
        if step.index == self.crash_at:
            self.crash_at = None  # crash once, like a killed process
            raise RuntimeError("rig process died")
        out_path.write_bytes(b"mcap")
        status = "fault" if step.index == self.fault_at else "completed"
        peak = self.peaks.get(step.index, 1.0)
        return TrialOutcome(status=status, metrics={"peak_force_n": peak}, mcap_path=out_path)

    run_trial = _outcome
    run_isometric = _outcome

    def rest(self, duration_s: float, wait_s: float) -> None:
        self.rests.append(wait_s)


PROTOCOL = """
metadata: {name: fake_set, version: '1', description: test}
defaults: {duration_s: 2}
abort:
  force_limit_n: 2.0
  fatigue: {min_fraction: 0.7}
steps:
  - {kind: twitch, reference: true}
  - kind: set
    values: {gain: [1, 2, 3, 4]}
    between:
      - {kind: rest, duration_s: 300}
      - {kind: twitch, reference: true}
"""
# indices: 0 twitch | 1 trial | 2 rest | 3 twitch | 4 trial | 5 rest | 6 twitch | 7 trial | 8 rest
#          9 twitch | 10 trial
TRIALS = [1, 4, 7, 10]


@pytest.fixture
def schedule():
    return plan_protocol(parse_protocol(PROTOCOL))


def completed(run_dir: Path) -> Counter:
    records = [json.loads(line) for line in (run_dir / JOURNAL).read_text().splitlines()]
    return Counter(r["index"] for r in records if r["event"] == "step_completed")


def test_a_run_executes_every_step_in_order_and_journals_it(schedule, tmp_path):
    rig = ScriptedExecutor()
    result = ProtocolRunner(schedule, rig, tmp_path).run()
    assert result.status == "finished" and result.skipped == []
    assert [i for i, _ in rig.calls] == [0, 1, 3, 4, 6, 7, 9, 10]
    assert rig.rests == [300.0, 300.0, 300.0]
    assert completed(result.run_dir) == Counter(range(11))
    assert not (result.run_dir / "protocol.yaml").exists()  # parsed from text: no file to copy
    p = rig.provenance[1]
    assert (p.run_id, p.protocol_name, p.protocol_sha256, p.step_index) == (
        result.run_id, "fake_set", schedule.loaded.sha256, 1)


def test_a_crashed_run_resumes_and_no_completed_trial_runs_twice(schedule, tmp_path):
    rig = ScriptedExecutor(crash_at=7)
    runner = ProtocolRunner(schedule, rig, tmp_path)
    with pytest.raises(RuntimeError, match="rig process died"):
        runner.run()
    run_id = runner.progress.run_id
    first = list(rig.calls)
    resumed = runner.run(resume=run_id)
    assert resumed.status == "finished"
    assert resumed.skipped == [0, 1, 2, 3, 4, 5, 6]
    assert resumed.ran == [7, 8, 9, 10]
    second = rig.calls[len(first):]
    # the crashed trial is attempted again under a new attempt number; nothing else repeats
    assert [c for c in second if c[0] == 7] == [(7, "007-trial-a2.mcap")]
    assert Counter(i for i, _ in rig.calls) == Counter({0: 1, 1: 1, 3: 1, 4: 1, 6: 1, 7: 2,
                                                       9: 1, 10: 1})
    assert completed(resumed.run_dir) == Counter(range(11))


def test_fatigue_aborts_at_the_reference_twitch_and_resume_keeps_the_first_reference(
        schedule, tmp_path):
    # first reference 1.0 N; the one at step 6 has fallen to 0.6 N (< 0.7 × 1.0)
    rig = ScriptedExecutor(peaks={0: 1.0, 3: 0.9, 6: 0.6, 9: 0.65})
    runner = ProtocolRunner(schedule, rig, tmp_path)
    result = runner.run()
    assert result.status == "aborted" and result.ran == [0, 1, 2, 3, 4, 5, 6]
    assert "fatigue" in result.reason and "step 6" in result.reason
    assert runner.progress.state == "aborted"
    # resuming continues after the aborting step; the next reference is still judged against
    # the first run's 1.0 N and aborts again
    again = runner.run(resume=result.run_id)
    assert again.status == "aborted" and again.ran == [7, 8, 9]
    final = runner.run(resume=result.run_id)
    assert final.status == "finished" and final.ran == [10]
    assert completed(final.run_dir) == Counter(range(11))
    assert max(Counter(i for i, _ in rig.calls).values()) == 1


def test_a_force_above_the_limit_or_a_rig_fault_aborts(schedule, tmp_path):
    result = ProtocolRunner(schedule, ScriptedExecutor(peaks={4: 2.5}), tmp_path).run()
    assert result.status == "aborted" and result.ran[-1] == 4
    assert "peak force 2.5 N above abort.force_limit_n 2 N" in result.reason
    result = ProtocolRunner(schedule, ScriptedExecutor(fault_at=1), tmp_path).run()
    assert result.status == "aborted" and "the rig faulted" in result.reason


def test_rests_are_shortened_on_a_bench_only_when_allowed_and_that_is_journaled(schedule,
                                                                                tmp_path):
    rig = ScriptedExecutor()
    result = ProtocolRunner(schedule, rig, tmp_path, time_scale=100.0).run()
    assert rig.rests == [3.0, 3.0, 3.0]
    run = Journal(result.run_dir / JOURNAL).records()[0]
    assert run["time_scale"] == 100.0 and run["short_rests"] is False
    with pytest.raises(ProtocolInputError, match="--allow-short-rests"):
        ProtocolRunner(schedule, ScriptedExecutor(simulated=False), tmp_path, time_scale=10.0)
    bench = ScriptedExecutor(simulated=False)
    result = ProtocolRunner(schedule, bench, tmp_path, time_scale=10.0,
                            allow_short_rests=True).run()
    assert bench.rests == [30.0, 30.0, 30.0]
    records = Journal(result.run_dir / JOURNAL).records()
    assert records[0]["short_rests"] is True and records[0]["time_scale"] == 10.0
    assert [r["wait_s"] for r in records if r.get("kind") == "rest"
            and r["event"] == "step_started"] == [30.0, 30.0, 30.0]
    longer = ScriptedExecutor(simulated=False)  # longer rests than the protocol's need no flag
    ProtocolRunner(schedule, longer, tmp_path, time_scale=0.5).run()
    assert longer.rests == [600.0, 600.0, 600.0]
    for bad in (0.0, 1e-320, 1e10, float("nan")):
        with pytest.raises(ProtocolInputError, match=r"must be from 0\.001 to 1e\+09"):
            ProtocolRunner(schedule, rig, tmp_path, time_scale=bad)


def test_progress_reports_every_step_and_ends_at_the_planned_total(schedule, tmp_path):
    seen: list[Progress] = []
    ProtocolRunner(schedule, ScriptedExecutor(), tmp_path, on_progress=seen.append).run()
    assert [p.state for p in seen[:2]] == ["running", "done"]
    assert seen[-1].state == "finished"
    assert seen[-1].planned_done_s == pytest.approx(schedule.total_duration_s)
    assert seen[-1].steps_done == seen[-1].n_steps == 11


def test_progress_and_the_end_are_the_runners_states_and_the_journal_keeps_their_values(
        schedule, tmp_path):
    seen: list[Progress] = []
    runner = ProtocolRunner(schedule, ScriptedExecutor(fault_at=1), tmp_path,
                            on_progress=seen.append)
    result = runner.run()
    assert all(type(p.state) is RunState for p in seen)
    assert [p.state for p in seen] == [RunState.RUNNING, RunState.DONE] * 2 + [RunState.ABORTED]
    assert type(result.status) is RunState and result.status == RunState.ABORTED
    last = json.loads((result.run_dir / JOURNAL).read_text().splitlines()[-1])
    assert last["event"] == "aborted" and last["index"] == 1  # the same string on disk
    resumed = ProtocolRunner(schedule, ScriptedExecutor(), tmp_path, on_progress=seen.append
                             ).run(resume=result.run_id)
    assert resumed.status is RunState.FINISHED and seen[-1].state is RunState.FINISHED
    assert RunState.SKIPPED in [p.state for p in seen]
    last = json.loads((resumed.run_dir / JOURNAL).read_text().splitlines()[-1])
    assert last["event"] == "finished"


def test_a_torn_last_journal_line_is_ignored_on_resume(schedule, tmp_path):
    rig = ScriptedExecutor(crash_at=4)
    runner = ProtocolRunner(schedule, rig, tmp_path)
    with pytest.raises(RuntimeError):
        runner.run()
    journal = tmp_path / runner.progress.run_id / JOURNAL
    with journal.open("a") as f:
        f.write('{"event": "step_completed", "index": 4, "ha')  # killed mid-write
    result = runner.run(resume=runner.progress.run_id)
    assert result.status == "finished" and result.ran[0] == 4


def test_resume_refuses_an_unknown_run_or_another_protocol(schedule, tmp_path):
    with pytest.raises(ProtocolInputError, match="no run journal"):
        ProtocolRunner(schedule, ScriptedExecutor(), tmp_path).run(resume="nope")
    result = ProtocolRunner(schedule, ScriptedExecutor(), tmp_path).run()
    other = plan_protocol(parse_protocol(PROTOCOL.replace("fake_set", "other_set")))
    with pytest.raises(ProtocolInputError, match="is of protocol 'fake_set'"):
        ProtocolRunner(other, ScriptedExecutor(), tmp_path).run(resume=result.run_id)


def test_an_edited_step_runs_again_on_resume_and_the_others_stay_done(schedule, tmp_path):
    rig = ScriptedExecutor()
    first = ProtocolRunner(schedule, rig, tmp_path).run()
    edited = plan_protocol(parse_protocol(PROTOCOL.replace("[1, 2, 3, 4]", "[1, 2, 3, 5]")))
    again = ProtocolRunner(edited, rig, tmp_path).run(resume=first.run_id)
    assert again.ran == [10]


# -- on the offline simulation ---------------------------------------------------------------------


def test_the_initial_height_set_converges_to_one_steady_apex(tmp_path):
    loaded = load_protocol(LIBRARY / "initial_height_set.yaml")
    schedule = plan_protocol(loaded)
    waited: list[float] = []
    rig = OfflineExecutor(seed=1, sleep=waited.append)
    result = ProtocolRunner(schedule, rig, tmp_path, time_scale=1000.0).run()
    assert result.status == "finished"
    assert waited == [0.3] * 4  # four 300 s rests, time-scaled
    records = [json.loads(line) for line in (result.run_dir / JOURNAL).read_text().splitlines()]
    trials = [r for r in records if r["event"] == "step_completed" and r["kind"] == "trial"]
    heights = [s.trial.initial_height_m for s in schedule.steps if isinstance(s, PlannedTrial)]
    assert len(trials) == len(heights) == 5
    apexes = [r["metrics"]["steady_apex_m"] for r in trials]
    firsts = [r["metrics"]["apex_heights_m"][0] for r in trials]
    assert all(r["status"] == "completed" for r in trials)
    assert max(firsts) - min(firsts) > 0.2  # they start far apart ...
    assert max(apexes) - min(apexes) < 0.01 * np.mean(apexes)  # ... and end at one apex
    # every trial file carries the run's provenance and the protocol file's hash
    log = read_trial_log(trials[0]["mcap_path"])
    provenance = log.metadata["hilctl.trial"]["protocol"]
    assert provenance["run_id"] == result.run_id
    assert provenance["protocol_sha256"] == loaded.sha256
    assert log.columns["y_m"][0] == pytest.approx(heights[0])


def test_offline_calibration_tetanic_force_rises_with_pulse_rate(tmp_path):
    schedule = plan_protocol(load_protocol(LIBRARY / "stimulation_calibration.yaml"))
    rig = OfflineExecutor(sleep=lambda s: None)
    result = ProtocolRunner(schedule, rig, tmp_path, time_scale=1e6).run()
    records = [json.loads(line) for line in (result.run_dir / JOURNAL).read_text().splitlines()]
    by_index = {r["index"]: r for r in records if r["event"] == "step_completed"}
    fusion = [s for s in schedule.steps
              if isinstance(s, PlannedIsometric) and s.label == "tetanic fusion"]
    plateaus = [by_index[s.index]["metrics"]["plateau_force_n"] for s in fusion]
    ripples = [by_index[s.index]["metrics"]["ripple"] for s in fusion]
    assert plateaus == sorted(plateaus) and plateaus[-1] > 1.8 * plateaus[0]
    assert ripples[0] > 0.25 and max(ripples[3:]) < 0.05  # unfused at 30 pps, fused from 100
    twitch = by_index[0]["metrics"]
    assert 0 < twitch["time_to_peak_s"] < twitch["half_relaxation_s"] + twitch["time_to_peak_s"]
    assert all(math.isfinite(twitch[k]) for k in ("rise_time_s", "relaxation_time_s"))


def test_contraction_metrics_of_a_known_trace():
    t = np.arange(0.0, 1.0, 0.001)
    # baseline 0.1 N; linear rise 0.1 → 0.2 s to +1 N; flat to 0.5 s; linear fall to 0.7 s
    f = 0.1 + np.interp(t, [0.0, 0.1, 0.2, 0.5, 0.7, 1.0], [0, 0, 1, 1, 0, 0])
    m = contraction_metrics(t, f, onset_s=0.1, last_pulse_s=0.5)
    assert m["baseline_force_n"] == pytest.approx(0.1)
    assert m["peak_force_n"] == pytest.approx(1.0)
    assert m["rise_time_s"] == pytest.approx(0.08, abs=1e-9)  # 10 % → 90 % of a 0.1 s ramp
    assert m["relaxation_time_s"] == pytest.approx(0.16, abs=1e-9)  # 90 % → 10 % of 0.2 s
    assert m["half_relaxation_s"] == pytest.approx(0.1, abs=1e-9)  # from the last pulse
    flat = contraction_metrics(t, np.zeros_like(t), onset_s=0.1)  # no response at all
    assert flat["peak_force_n"] == 0.0 and math.isnan(flat["time_to_peak_s"])


def test_n_hops_cuts_a_trial_after_that_many_hops():
    trial = Trial(params=ModelParams(gain=1.0, offset=0.1), initial_height_m=1.2, duration_s=8.0)
    series = simulate(trial)
    cut = first_hops(series, 3)
    assert [e for _, e in cut.events].count("touchdown") == 3
    assert len(cut) < len(series)
    assert first_hops(series, 10_000) is series


def test_a_shipped_file_runs_from_the_cli_with_registry_rows_and_resumes_as_a_no_op(
        tmp_path, capsys):
    from hilctl.cli import main

    args = ["protocol", "run", "stimulation_calibration", "--time-scale", "1e6",
            "--data-dir", str(tmp_path)]
    assert main(args) == 0
    out = capsys.readouterr().out
    run_id = out.split("\nrun ")[1].split(":")[0]
    assert f"calibration {run_id}: twitch peak" in out
    assert "35 steps run, 0 skipped" in out
    assert main([*args, "--resume", run_id]) == 0
    assert "0 steps run, 35 skipped" in capsys.readouterr().out
    run_dir = tmp_path / "protocol_runs" / run_id
    assert (run_dir / "protocol.yaml").read_bytes() == (
        LIBRARY / "stimulation_calibration.yaml").read_bytes()
    registry = Registry(tmp_path / "registry.sqlite")
    run = registry.get_protocol_run(run_id)
    rows = registry.list(protocol_run_id=run_id, limit=100).trials
    assert run["status"] == "done" and run["protocol_hash"] == load_protocol(
        LIBRARY / "stimulation_calibration.yaml").sha256
    assert len(rows) == 18  # one per contraction, none for rests, none again on resume
    assert all(r["status"] == "done" and r["metrics"]["peak_force_n"] > 0 for r in rows)
    assert sorted(r["protocol_step"] for r in rows) == [0, *range(2, 35, 2)]
    assert all(Path(r["mcap_path"]).parent == run_dir for r in rows)
