"""The simulated frog preparation against the thesis's physiology, and the calibrated
stimulation codes that drive it (issue: the HIL hops at the thesis's pulse rates)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from hilctl.cli import build_parser, main
from hilctl.commands.run import coupling_from_args
from hilctl.errors import UserError
from hilctl.protocols.isometric import PRE_STIMULUS_S, isometric_results
from hilctl.runs.calibration import calibration_from_run, load_calibration_file, parse_calibration
from hilctl.virtual_env.calibration_data import default_calibration
from hilctl.virtual_env.preparation import Preparation, PreparationParams, draw_preparation
from hilctl.virtual_env.preparation_fit import (
    FIT_STEP_S,
    TIME_SCALE_S,
    contraction_features,
    fit_residuals,
    simulate_contraction,
)
from hilctl.virtual_env.stimulation import NO_TRAIN, StimCode, StimulationCode

SEEDS = [0, 1, 2, 3, 7]
WIDTH_S = 0.2e-3


def _tetanus(params: PreparationParams, rate_pps: float, amplitude_v: float = 10.0) -> dict:
    force, times = simulate_contraction(params, rate_pps, amplitude_v, WIDTH_S, train_s=0.4)
    return contraction_features(force, times, rate_pps)


@pytest.mark.parametrize("seed", SEEDS)
def test_twitch_peaks_25_to_45_ms_after_its_pulse(seed: int) -> None:
    force, times = simulate_contraction(draw_preparation(seed), None, 10.0, WIDTH_S)
    assert 0.025 <= contraction_features(force, times, None)["time_to_peak_s"] <= 0.045


@pytest.mark.parametrize("seed", SEEDS)
def test_trains_fuse_at_100_pps_and_not_at_30(seed: int) -> None:
    p = draw_preparation(seed)
    assert _tetanus(p, 30)["ripple"] >= 0.25
    for rate in (100, 110, 120):
        assert _tetanus(p, rate)["ripple"] <= 0.05
    fused = _tetanus(p, 200)["plateau_force_n"]
    assert _tetanus(p, 100)["plateau_force_n"] >= 0.9 * fused


@pytest.mark.parametrize("seed", SEEDS)
def test_recruitment_threshold_and_plateau(seed: int) -> None:
    p = draw_preparation(seed)
    volts = np.arange(0.5, 10.01, 0.25)
    force = np.array([simulate_contraction(p, 80, v, WIDTH_S)[0].max() for v in volts])
    top = force.max()
    threshold_v = volts[np.argmax(force >= 0.05 * top)]
    assert 1.5 <= threshold_v <= 4.0
    in_range = force[(volts >= 5.0) & (volts <= 10.0)]
    assert in_range.max() >= 0.95 * top
    assert force[0] < 0.01 * top  # a weak pulse recruits almost nothing


def test_capacity_falls_with_use_and_recovers_with_rest() -> None:
    prep = Preparation(PreparationParams(), 0.25e-3, 0.0244)
    for k in range(round(10.0 / 0.25e-3)):  # 10 s of a fused 100 pps train
        if k % 40 == 0:
            prep.pulse(10.0, WIDTH_S)
        prep.advance(0.0314)
    tired = prep.capacity
    assert tired < 0.9
    prep.rest(300.0)
    assert tired < prep.capacity < 1.0  # the slow component is still there after 5 min
    prep.rest(36000.0)
    assert prep.capacity == pytest.approx(1.0, abs=1e-3)


def test_a_seed_draws_the_same_preparation() -> None:
    assert draw_preparation(5) == draw_preparation(5)
    assert draw_preparation(5) != draw_preparation(6)
    assert draw_preparation(0) == PreparationParams()


# -- the codes ---------------------------------------------------------------------------------


def _train(code: StimulationCode, u: float, ticks: int) -> list[tuple[bool, int]]:
    phase, out = NO_TRAIN, []
    for _ in range(ticks):
        phase, pulse, amplitude_mv = code.pulse(phase, u)
        out.append((pulse, amplitude_mv))
    return out


def test_recruitment_code_runs_the_fused_rate_and_sets_the_amplitude_by_u() -> None:
    cal = default_calibration()
    code = StimulationCode(cal.stimulation_map(StimCode.RECRUITMENT), 0.5e-3)
    low, high = _train(code, 0.1, 2000), _train(code, 0.9, 2000)
    rate = cal.force_frequency[-1].rate_pps
    assert sum(p for p, _ in low) == sum(p for p, _ in high) == pytest.approx(rate, abs=1)
    assert low[0][0] and high[0][0]  # a train's first pulse fires on its first tick
    low_mv = {a for p, a in low if p}
    high_mv = {a for p, a in high if p}
    assert len(low_mv) == len(high_mv) == 1 and low_mv.pop() < high_mv.pop()


def test_rate_code_inverts_the_force_frequency_curve() -> None:
    cal = default_calibration()
    code = StimulationCode(cal.stimulation_map(StimCode.RATE), 0.5e-3)
    # u = 1 asks for the largest measured force: the top rate
    assert code.rate_pps(1.0) == pytest.approx(cal.force_frequency[-1].rate_pps)
    # u at the 50 pps plateau's share of the maximum gives 50 pps
    top = max(p.plateau_force_n for p in cal.force_frequency)
    at_50 = next(p for p in cal.force_frequency if p.rate_pps == 50)
    assert code.rate_pps(at_50.plateau_force_n / top) == pytest.approx(50.0)
    assert {a for p, a in _train(code, 0.4, 1000) if p} == {round(cal.amplitude_v * 1e3)}


@pytest.mark.parametrize("code", list(StimCode))
def test_pulses_are_a_function_of_u_and_the_map(code: StimCode) -> None:
    stim = default_calibration().stimulation_map(code)
    us = np.random.default_rng(3).uniform(0.0, 1.0, 3000)
    runs = []
    for _ in range(2):
        c, phase, out = StimulationCode(stim, 0.5e-3), NO_TRAIN, []
        for u in us:
            phase, pulse, amplitude = c.pulse(phase, float(u))
            out.append((pulse, amplitude))
        runs.append(out)
    assert runs[0] == runs[1]


# -- calibration as data -------------------------------------------------------------------------


def test_calibration_round_trip_protocol_record_show(tmp_path, capsys) -> None:
    """protocol → calibration.json and registry row → show --json → a trial's metadata."""
    assert main(["protocol", "run", "stimulation_calibration", "--rig", "offline",
                 "--time-scale", "1e9", "--seed", "3", "--data-dir", str(tmp_path)]) == 0
    run_dir = next((tmp_path / "protocol_runs").iterdir())
    from_file = load_calibration_file(run_dir / "calibration.json")
    capsys.readouterr()
    assert main(["calibration", "show", "--json", "--data-dir", str(tmp_path)]) == 0
    shown = json.loads(capsys.readouterr().out)
    assert shown["run_id"] == from_file.run_id == run_dir.name
    assert set(shown["twitch"]) == {"time_to_peak_s", "half_relaxation_s", "peak_force_n",
                                    "rise_time_s"}
    assert {p["rate_pps"] for p in shown["force_frequency"]} == {30, 50, 70, 100, 110, 120}
    assert set(shown["force_frequency"][0]) == {"rate_pps", "plateau_force_n", "ripple"}
    assert 0.0 < shown["twitch"]["rise_time_s"] < shown["twitch"]["time_to_peak_s"]
    assert set(shown["recruitment"][0]) == {"amplitude_v", "force_n"}
    assert set(shown["model_fit"]) == {"params", "rms_error_n"}
    # the fit recovers the drawn preparation's size and timing
    truth = draw_preparation(3)
    fit = shown["model_fit"]["params"]
    assert fit["f_max_n"] == pytest.approx(truth.f_max_n, rel=0.1)
    assert fit["recruit_half_v"] == pytest.approx(truth.recruit_half_v, rel=0.1)
    assert shown["model_fit"]["rms_error_n"] < 0.02
    # the model runs on it (the prediction), and a trial's coupling logs its map
    assert main(["simulate", "--calibration", from_file.run_id, "--data-dir", str(tmp_path),
                 "--json", "--duration-s", "2"]) == 0
    args = build_parser().parse_args(["run", "--calibration", from_file.run_id,
                                      "--stim-code", "rate"])
    args.data_dir = tmp_path
    stimulation = coupling_from_args(args).stimulation
    assert (stimulation.calibration_id, stimulation.code) == (from_file.run_id, StimCode.RATE)


@pytest.mark.parametrize("rate_pps", [None, 30.0, 100.0])
def test_the_fit_measures_a_contraction_as_the_protocol_does(rate_pps) -> None:
    """The fit's figures of a simulated contraction are the protocol's of the same trace."""
    force, times = simulate_contraction(draw_preparation(2), rate_pps, 10.0, 200e-6)
    pre = round(PRE_STIMULUS_S / FIT_STEP_S)
    trace = np.concatenate([np.zeros(pre), force])
    measured = isometric_results(np.arange(len(trace)) * FIT_STEP_S, trace,
                                 PRE_STIMULUS_S + times[-1], rate_pps)
    fitted = contraction_features(force, times, rate_pps)
    assert ("rise_time_s" in fitted) == (rate_pps is None)
    assert fitted == pytest.approx({k: measured[k] for k in fitted}, abs=1e-12)


def test_the_twitch_rise_time_is_fitted_and_an_old_calibration_goes_without() -> None:
    """A rise time 5 ms off moves the fit's rise residual by one time scale and nothing else;
    a calibration stored before the rise time was kept loads, and the fit leaves it out."""
    cal = default_calibration()
    params = PreparationParams.model_validate(cal.model_fit.params)
    width_s = cal.pulse_width_us * 1e-6
    assert cal.twitch.rise_time_s is not None
    base, _ = fit_residuals(params, cal, width_s)
    off = cal.model_copy(update={"twitch": cal.twitch.model_copy(
        update={"rise_time_s": cal.twitch.rise_time_s + TIME_SCALE_S})})
    shifted, _ = fit_residuals(params, off, width_s)
    assert np.flatnonzero(shifted != base).tolist() == [3]
    assert shifted[3] - base[3] == pytest.approx(-1.0)
    stored = cal.model_dump(mode="json")
    del stored["twitch"]["rise_time_s"]
    old = parse_calibration(stored, "old")
    assert old.twitch.rise_time_s is None
    without, _ = fit_residuals(params, old, width_s)
    assert np.delete(base, 3).tolist() == without.tolist()


def test_a_malformed_calibration_is_refused_naming_the_field(tmp_path) -> None:
    good = default_calibration().model_dump(mode="json")
    bad = {**good, "twitch": {**good["twitch"], "time_to_peak_s": -1.0}}
    with pytest.raises(UserError, match=r"twitch\.time_to_peak_s = -1\.0"):
        parse_calibration(bad, "x")
    foreign = tmp_path / "foreign.json"
    foreign.write_text(json.dumps({"hello": "world"}))
    with pytest.raises(UserError, match="not a valid calibration"):
        load_calibration_file(foreign)
    binary = tmp_path / "binary.json"
    binary.write_bytes(b"\x00\xff\xfe")
    with pytest.raises(UserError, match="not a calibration file"):
        load_calibration_file(binary)


def test_a_bench_trial_without_calibration_is_refused(tmp_path, capsys) -> None:
    bench = tmp_path / "bench.toml"
    bench.write_text('[can]\ninterface = "virtual"\nchannel = "x"\n')
    assert main(["run", "--rig", str(bench), "--duration-s", "1"]) == 2
    assert "stimulation_calibration" in capsys.readouterr().err


def test_the_shipped_default_calibration_is_the_default_preparations() -> None:
    """What the simulated rigs use unless told otherwise is measured, not invented: the
    calibration protocol run offline on the default preparation makes it again."""
    from hilctl.commands.protocol import resolve
    from hilctl.protocols.plan import expand
    from hilctl.protocols.runner import JOURNAL, Journal, ProtocolRunner
    from hilctl.runs.offline_executor import OfflineExecutor

    schedule = expand(resolve("stimulation_calibration"))
    import tempfile
    with tempfile.TemporaryDirectory() as runs:
        result = ProtocolRunner(schedule, OfflineExecutor(seed=0, sleep=lambda _s: None),
                                runs).run()
        again = calibration_from_run(schedule, Journal(result.run_dir / JOURNAL).records(),
                                     "x", "offline", fit=False)
    shipped = default_calibration()
    assert again is not None
    assert again.force_frequency == shipped.force_frequency
    assert again.recruitment == shipped.recruitment
    assert again.twitch == shipped.twitch
