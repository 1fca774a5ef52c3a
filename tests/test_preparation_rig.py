"""The simulated preparation on the lock-step rig: single trials from the CLI, calibrations in
use, and fatigue over a session (issue: the HIL hops at the thesis's pulse rates)."""

from __future__ import annotations

import json

import pytest

from hilctl.analysis.replay import replay
from hilctl.cli import main
from hilctl.protocols.runner import JOURNAL
from hilctl.recording.trial_log import read_trial_log


def test_run_on_the_lockstep_rig_hops_replays_and_logs_its_code(tmp_path, capsys):
    out = tmp_path / "t.mcap"
    assert main(["run", "--rig", "lockstep", "--duration-s", "6", "--seed", "2",
                 "--stim-code", "rate", "--out", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["status"] == "done" and summary["faults"] == []
    log = read_trial_log(out)
    stimulation = log.metadata["hilctl.loop"]["coupling"]["stimulation"]
    assert (stimulation["code"], stimulation["calibration_id"]) == ("rate",
                                                                   "default-preparation")
    assert log.metadata["hilctl.rig"]["kind"] == "lockstep"
    assert log.metadata["hilctl.rig"]["seed"] == 2
    assert log.columns["pulse"].sum() > 0
    assert set(log.columns["pulse_amplitude_v"][log.columns["pulse"] == 1]) == {10.0}
    report = replay(out)
    assert report.mismatched_ticks == 0 and report.ticks == 12000


def test_the_recruitment_code_logs_each_pulses_amplitude_and_replays_it(tmp_path):
    out = tmp_path / "t.mcap"
    assert main(["run", "--rig", "lockstep", "--duration-s", "3", "--out", str(out)]) == 0
    cols = read_trial_log(out).columns
    amplitudes = cols["pulse_amplitude_v"][cols["pulse"] == 1]
    assert len(set(amplitudes.tolist())) > 5 and amplitudes.min() > 0.0  # set by u, pulse by pulse
    assert (cols["pulse_amplitude_v"][cols["pulse"] == 0] == 0.0).all()
    assert replay(out).mismatched_ticks == 0


def test_a_rig_files_stimulation_section_names_code_and_calibration(tmp_path, capsys):
    calibration = tmp_path / "calibration.json"
    from hilctl.virtual_env.calibration_data import default_calibration

    calibration.write_text(default_calibration().model_copy(update={"run_id": "frog-7"})
                           .model_dump_json())
    bench = tmp_path / "bench.toml"
    bench.write_text(f'[can]\ninterface = "virtual"\nchannel = "x"\n[stimulation]\ncode = "rate"\n'
                     f'calibration = "{calibration}"\n')
    from hilctl.cli import build_parser
    from hilctl.commands.run import coupling_from_args

    args = build_parser().parse_args(["run", "--rig", str(bench)])
    stimulation = coupling_from_args(args).stimulation
    assert (stimulation.code, stimulation.calibration_id) == ("rate", "frog-7")
    args = build_parser().parse_args(["run", "--rig", str(bench), "--stim-code", "recruitment"])
    assert coupling_from_args(args).stimulation.code == "recruitment"  # the flag wins
    bench.write_text('[can]\ninterface = "virtual"\nchannel = "x"\n[stimulation]\ncode = "fm"\n')
    assert main(["run", "--rig", str(bench), "--duration-s", "1"]) == 2
    assert "stimulation.code = 'fm'" in capsys.readouterr().err


def test_a_protocols_trials_use_the_calibration_it_made(tmp_path):
    protocol = tmp_path / "calibrate_then_hop.yaml"
    protocol.write_text("""
metadata: {name: calibrate_then_hop, version: "1.0", description: "a calibration, then a trial"}
defaults: {duration_s: 2.0, pulse_width_ms: 0.2, amplitude_v: 10.0}
steps:
  - {kind: twitch}
  - {kind: force_frequency, rates_pps: [30, 70, 120], train_s: 0.2, rest_s: 1.0}
  - {kind: amplitude, amplitudes_v: [2, 3, 4, 6, 10], rate_pps: 80, train_s: 0.2, rest_s: 1.0}
  - {kind: trial}
""")
    assert main(["protocol", "run", str(protocol), "--rig", "lockstep", "--seed", "4",
                 "--time-scale", "100", "--data-dir", str(tmp_path)]) == 0
    run_dir = next((tmp_path / "protocol_runs").iterdir())
    records = [json.loads(line) for line in (run_dir / JOURNAL).read_text().splitlines()]
    trial = next(r for r in records if r["event"] == "step_completed" and r["kind"] == "trial")
    stimulation = read_trial_log(trial["mcap_path"]).metadata["hilctl.loop"]["coupling"][
        "stimulation"]
    assert stimulation["calibration_id"] == run_dir.name
    assert (run_dir / "calibration.json").is_file()


def test_fatigue_allows_a_few_trials_a_session(tmp_path):
    """The thesis's preparations allowed only a few trials, about 5 minutes apart: the fatigue
    monitor aborts on its 70 % rule after 3-10 of its trials (measured: after 7)."""
    assert main(["protocol", "run", "fatigue_monitor", "--rig", "lockstep", "--time-scale",
                 "1000", "--data-dir", str(tmp_path)]) == 1
    run_dir = next((tmp_path / "protocol_runs").iterdir())
    records = [json.loads(line) for line in (run_dir / JOURNAL).read_text().splitlines()]
    aborted = next(r for r in records if r["event"] == "aborted")
    assert "fatigue: reference twitch peak" in aborted["reason"]
    trials = [r for r in records if r["event"] == "step_completed" and r["kind"] == "trial"]
    assert 3 <= len(trials) <= 10
    assert all(r["status"] == "completed" for r in trials)


@pytest.mark.parametrize("seed", [1, 3])
def test_another_preparation_hops_too(seed, tmp_path, capsys):
    out = tmp_path / "t.mcap"
    assert main(["run", "--rig", "lockstep", "--duration-s", "6", "--seed", str(seed),
                 "--out", str(out), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["status"] == "done"
    assert read_trial_log(out).columns["y_m"].max() > 1.2  # hops above its drop height
