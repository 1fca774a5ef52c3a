"""Faults said in words (issue 26 item 8): the driver's flags named, a stimulator that refuses
every pulse ends the trial as a stimulator fault, and a limit tripped after the preparation
fatigued says so with the trend; in the summary, the status, the file, ``run`` and ``analyze``."""

from __future__ import annotations

import contextlib
import io
import json

import numpy as np
import pytest
from loop_helpers import ListRecorder, make_runtime

from hilctl.analysis.scoring import analyze_file, hop_table, trial_faults
from hilctl.cli import main
from hilctl.drivers.config import TimingConfig
from hilctl.drivers.interfaces import FAULT_WORDS, Fault, fault_names
from hilctl.drivers.sim.faults import FaultSpec
from hilctl.drivers.sim.inprocess import InProcessRig
from hilctl.offline.trials import run_offline
from hilctl.recording.recorder import recording
from hilctl.recording.trial_log import read_trial_log
from hilctl.runtime.hop_trend import FATIGUE_FORCE_RATIO, TREND_HOPS, HopTracker, hop_trend
from hilctl.runtime.rigs import LockstepRing
from hilctl.runtime.safety import LIMIT_REASON_NAMES, FaultReason, fault_text, with_fault_words
from hilctl.virtual_env.metrics import trial_metrics
from hilctl.virtual_env.params import ModelParams, Trial
from hilctl.virtual_env.preparation import PreparationParams

REFUSAL_TICKS = TimingConfig().stim_refusal_ticks


def test_every_driver_flag_has_a_name_and_words_and_loop_bits_are_not_driver_flags():
    assert fault_names(int(Fault.TIMEOUT | Fault.STALE)) == ["TIMEOUT", "STALE"]
    assert fault_names(int(FaultReason.VCM_RANGE | FaultReason.STIMULATOR)) == []
    assert set(FAULT_WORDS) == {f for f in Fault if f}
    assert not int(FaultReason.STIMULATOR) & sum(map(int, Fault))  # no bit shared


def test_a_fault_object_says_its_flags_in_words_also_from_an_old_file():
    old = {"tick": 507, "reason": "sensor", "driver_faults": 1}  # as files before had it
    fault = with_fault_words(old)
    assert fault["driver_fault_names"] == ["TIMEOUT"]
    assert "TIMEOUT" in fault["text"] and "no fresh load-cell sample" in fault["text"]
    [from_file] = trial_faults([{"tick": 507, "kind": "fault", "detail": old}], None)
    assert from_file == fault


def _rig_samples(spec: str, ticks: int, pulse_every: int = 8):
    rig = InProcessRig(seed=11, faults=FaultSpec.parse(spec))
    io = rig.open()
    try:
        io.configure()
        io.activate()
        samples = []
        for k in range(ticks):
            io.write(100.0, True, k % pulse_every == 0)
            rig.tick()
            samples.append(io.read())
        return samples
    finally:
        io.close()
        rig.close()


def test_the_rig_flags_refusing_once_every_pulse_was_refused_for_the_budget():
    samples = _rig_samples("nack=1", 3 * REFUSAL_TICKS)
    first_nack = next(s.tick for s in samples if s.faults & Fault.NACK)
    refusing = [s.tick for s in samples if s.faults & Fault.REFUSING]
    assert refusing, "a stimulator refusing every pulse was never flagged"
    assert REFUSAL_TICKS <= refusing[0] - first_nack <= REFUSAL_TICKS + 16  # the next nack


def test_a_stimulator_that_refuses_some_pulses_is_not_refusing():
    samples = _rig_samples("nack=0.5", 3000)
    assert any(s.faults & Fault.NACK for s in samples)
    assert not any(s.faults & Fault.REFUSING for s in samples)


def test_a_trial_whose_every_pulse_is_refused_ends_as_a_stimulator_fault():
    runtime, _ = make_runtime(faults="nack=1")
    rec = ListRecorder()
    try:
        summary = runtime.run_trial(Trial(params=ModelParams(), duration_s=2.0), rec)
        status = runtime.status()
    finally:
        runtime.close()
    assert summary.status == "failed"
    [fault] = summary.faults
    assert fault["reason"] == "stimulator"  # not the vcm_range the refusals lead to
    assert "REFUSING" in fault["driver_fault_names"] and "refused every pulse" in fault["text"]
    assert status["faults"][-1]["text"] == fault["text"]
    [event] = [e for e in rec.events if e["kind"] == "fault"]
    assert event["detail"]["reason"] == "stimulator"


@pytest.fixture(scope="module")
def refused_trial(tmp_path_factory):
    """``hilctl run --rig lockstep --faults nack=1 --json``: its exit code, JSON and file."""
    out = tmp_path_factory.mktemp("refused") / "trial.mcap"
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        code = main(["run", "--rig", "lockstep", "--duration-s", "2", "--faults", "nack=1",
                     "--out", str(out), "--json"])
    return code, json.loads(printed.getvalue()), out


def test_run_json_file_and_analyze_name_the_stimulator_fault(refused_trial, capsys):
    code, result, path = refused_trial
    assert code == 1 and result["status"] == "failed"
    [fault] = result["faults"]
    assert fault["reason"] == "stimulator" and "REFUSING" in fault["driver_fault_names"]
    [event] = [e for e in read_trial_log(path).events if e["kind"] == "fault"]
    assert event["detail"] == fault  # the file's fault event carries the same words
    assert main(["analyze", str(path)]) == 0
    text = capsys.readouterr().out
    assert f"fault        at tick {fault['tick']}: {fault['text']}" in text
    _, analysis = analyze_file(path)
    assert analysis.summary()["faults"] == [fault]


def test_plain_run_output_says_the_fault_in_words(tmp_path, capsys):
    code = main(["run", "--rig", "lockstep", "--duration-s", "2", "--sample-timeout-ticks",
                 "10", "--faults", "disconnect_after_s=0.5", "--out", str(tmp_path / "t.mcap")])
    out = capsys.readouterr().out
    assert code == 1 and out.startswith("failed:")
    assert " faults" not in out.splitlines()[0]  # not "1 faults"
    assert "fault at tick" in out and "sensor: a driver fault; TIMEOUT (no fresh load-cell" in out


@pytest.fixture(scope="module")
def offline_columns():
    trial = Trial(params=ModelParams(), duration_s=20.0)
    return trial.params, run_offline(trial).series.columns


def test_the_loops_hop_trend_is_the_one_analyze_computes_from_the_file(offline_columns):
    params, columns = offline_columns
    tracker = HopTracker(params)
    for phase, y, ydot, force in zip(columns["phase"].tolist(), columns["y_m"].tolist(),
                                     columns["ydot_m_per_s"].tolist(),
                                     columns["force_n"].tolist(), strict=True):
        tracker.update(phase, y, ydot, force)
    metrics = trial_metrics(columns, params, False)
    hops = hop_table(columns, params, [0.0, *metrics["apex_heights_m"]])
    assert tracker.apexes_m == metrics["apex_heights_m"]
    assert tracker.peak_forces_n == [h["peak_force_n"] for h in hops if h["complete"]]
    trend = tracker.trend()
    assert trend == hop_trend(metrics["apex_heights_m"],
                              [h["peak_force_n"] for h in hops if h["complete"]])
    assert trend is not None and not trend["fatigued"]  # the software muscle does not tire


def test_a_limit_after_the_force_fell_says_the_preparation_fatigued():
    peaks = [1.8] * TREND_HOPS + [1.0] * 20 + [0.5] * TREND_HOPS
    apexes = [0.40] * TREND_HOPS + [0.1] * 20 + [0.015] * TREND_HOPS
    trend = hop_trend(apexes, peaks)
    assert trend["fatigued"] and trend["peak_force_n"] == [1.8, 0.5]
    text = fault_text({"tick": 9, "reason": "vcm_range", "driver_faults": 0, "fatigue": trend})
    assert text.startswith("the preparation fatigued: peak force 1.80 → 0.50 N, apex 400.0 → "
                           "15.0 mm, the first 5 of 30 hops against the last 5")
    assert "vcm_range" in text
    held = [1.8] * (2 * TREND_HOPS - 1) + [1.8 * FATIGUE_FORCE_RATIO]
    assert not hop_trend(apexes[:len(held)], held)["fatigued"]
    assert hop_trend(apexes, peaks[:2 * TREND_HOPS - 1]) is None  # too few hops to say


def test_analyze_names_fatigue_in_a_file_whose_fault_did_not():
    trend = hop_trend([0.4] * 10, [1.8] * 5 + [0.4] * 5)
    [fault] = trial_faults([{"tick": 9, "kind": "fault",
                             "detail": {"tick": 9, "reason": "vcm_range", "driver_faults": 0}}],
                           trend)
    assert fault["fatigue"] == trend and "fatigued" in fault["text"]
    [sensor] = trial_faults([{"tick": 9, "kind": "fault",
                              "detail": {"tick": 9, "reason": "sensor", "driver_faults": 1}}],
                            trend)
    assert "fatigue" not in sensor  # a sensor fault is not the preparation's


def test_fault_bits_column_keeps_the_stimulator_reason_apart(refused_trial):
    columns = read_trial_log(refused_trial[2]).columns
    last = int(columns["fault_bits"][-1])
    assert last & int(FaultReason.STIMULATOR) and last & int(Fault.REFUSING)
    assert not np.any(columns["fault_bits"][:-1] & int(FaultReason.STIMULATOR))


#: The default preparation tiring ten times as fast: it sinks past the VCM's travel within
#: 20 s, as the default one does after about 140 s.
TIRING = PreparationParams(fatigue_fast_per_s=0.04, fatigue_slow_per_s=0.2)
#: The default preparation without fatigue: one that holds.
UNTIRING = PreparationParams(fatigue_fast_per_s=0.0, fatigue_slow_per_s=0.0)


def _recorded_trial(preparation: PreparationParams, duration_s: float, out):
    """One lock-step trial recorded to ``out`` through the real recorder and its ring."""
    runtime, _ = make_runtime(preparation=preparation)
    trial = Trial(params=ModelParams(), duration_s=duration_s)
    try:
        with recording(out, runtime.trial_metadata(trial, None, "lockstep"),
                       trial.params.dt_s) as ring:
            return runtime.run_trial(trial, LockstepRing(ring))
    finally:
        runtime.close()


def test_a_trial_whose_preparation_fatigues_ends_naming_it_and_one_that_holds_ends_done(
        tmp_path, capsys):
    tired = _recorded_trial(TIRING, 20.0, tmp_path / "tired.mcap")
    assert tired.status == "failed"
    [fault] = tired.faults
    assert fault["reason"] in LIMIT_REASON_NAMES and fault["fatigue"]["fatigued"]
    first_n, last_n = fault["fatigue"]["peak_force_n"]
    assert last_n < FATIGUE_FORCE_RATIO * first_n
    assert fault["text"].startswith(f"the preparation fatigued: peak force {first_n:.2f} → "
                                    f"{last_n:.2f} N, apex ")
    [event] = [e for e in read_trial_log(tmp_path / "tired.mcap").events if e["kind"] == "fault"]
    assert event["detail"] == fault  # the file's event carries the trend and the words
    assert main(["analyze", str(tmp_path / "tired.mcap")]) == 0
    assert f"fault        at tick {fault['tick']}: {fault['text']}" in capsys.readouterr().out
    held = _recorded_trial(UNTIRING, 20.0, tmp_path / "held.mcap")
    assert held.status == "done" and held.faults == []
    assert held.hop_trend is not None and not held.hop_trend["fatigued"]
