"""Work-loop and isometric analysis: workloopR's published numbers for its example files, and
physical checks on synthetic loops whose work is known in closed form."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from hilctl.analysis import workloop as wl
from hilctl.analysis.aurora import read_ddf
from hilctl.cli import main
from hilctl.errors import UserError

DATA = Path(__file__).resolve().parent / "data" / "workloopR"


@pytest.fixture(scope="module")
def trial():
    return read_ddf(DATA / "workloop.ddf")


def analyse(trial, cycle_def, keep, gear_ratio):
    sel = wl.select_cycles(trial.position_mm, trial.sample_rate_hz,
                           trial.sine_wave()["frequency_hz"], cycle_def, keep)
    return sel, wl.analyze_cycles(trial.time_s, trial.position_mm, trial.force_mn,
                                  trial.sample_rate_hz, sel, gear_ratio)


# (cycle_def, kept, GR) -> (work J, net power W) per cycle, as workloopR prints them:
# test-analyze-workloop.R; vignette "Analyzing work loop experiments"; README/analyze_workloop docs.
WORKLOOPR = {
    ("lo", (2, 3, 4), 1.0): ((0.002263076, 0.002708145, 0.003007098),
                             (0.06903262, 0.08220278, 0.09085517)),
    ("lo", (4, 5, 6), 2.0): ((0.003007098, 0.003282334, 0.003601049),
                             (0.09085517, 0.09870268, 0.09812219)),
    ("p2p", (3, 4, 5), 2.0): ((0.002785397, 0.003147250, 0.003305744),
                              (0.07639783, 0.08661014, 0.09122522)),
}


@pytest.mark.parametrize("case", list(WORKLOOPR))
def test_work_and_net_power_match_workloopr(trial, case):
    _, cycles = analyse(trial, *case)
    work, power = WORKLOOPR[case]
    assert [c.cycle for c in cycles] == list(case[1])
    assert [c.work_j for c in cycles] == pytest.approx(work, rel=1e-6)
    assert [c.net_power_w for c in cycles] == pytest.approx(power, rel=1e-6)


def test_per_sample_series_match_workloopr_means(trial):
    """Means of analyze_workloop's first cycle (lo, cycles 2-4, GR 1) in workloopR's tests."""
    _, cycles = analyse(trial, "lo", (2, 3, 4), 1.0)
    c = cycles[0]
    assert c.time_s.mean() == pytest.approx(6.570000e-02, rel=1e-6)
    assert c.position_mm.mean() == pytest.approx(4.985869e-01, rel=1e-6)
    assert c.force_mn.mean() == pytest.approx(1.348556e03, rel=1e-6)
    assert np.nanmean(c.velocity_m_per_s) == pytest.approx(1.322893e-03, rel=1e-5)
    assert np.nanmean(c.filtered_velocity_m_per_s) == pytest.approx(1.123992e-02, rel=1e-5)
    assert np.nanmean(c.power_w) == pytest.approx(6.903262e-02, rel=1e-6)
    assert np.isnan(c.velocity_m_per_s[0]) and np.isnan(c.power_w[0])


@pytest.mark.parametrize(("cycle_def", "total"), [("lo", 6), ("p2p", 6), ("t2t", 7)])
def test_full_cycles_last_one_sine_period(trial, cycle_def, total):
    sel = wl.select_cycles(trial.position_mm, 10000.0, 28.0, cycle_def, (1,))
    assert sel.total_cycles == total
    inner = np.bincount(sel.labels)[2:total]  # cycle 1 and the last are edge-affected
    assert np.all(np.abs(inner - 10000.0 / 28.0) < 1.0)


def test_gear_ratio_scales_position_and_force_but_not_work(trial):
    x, f = wl.fix_gear_ratio(trial.position_mm, trial.force_mn, 2.0)
    assert f.max() == pytest.approx(5592.578, abs=1e-3)  # fix_GR's documented example
    assert x.max() == pytest.approx(1.832262, abs=1e-6)
    _, one = analyse(trial, "p2p", (3, 4, 5), 1.0)
    _, three = analyse(trial, "p2p", (3, 4, 5), 3.0)
    assert [c.work_j for c in three] == pytest.approx([c.work_j for c in one], rel=1e-12)
    assert three[0].force_mn == pytest.approx(3.0 * one[0].force_mn)
    with pytest.raises(UserError, match="gear ratio is 0"):
        wl.fix_gear_ratio(x, f, 0.0)


FS_HZ, F_HZ, A_MM, B_MN = 10000.0, 25.0, 1.5, 200.0


def synthetic_loop(force_phase: str):
    """7 cycles of x = A sin ωt; force in quadrature (F = F0 - B cos ωt) does net work π·A·B."""
    t = np.arange(1, int(7 * FS_HZ / F_HZ) + 1) / FS_HZ
    x = A_MM * np.sin(2 * np.pi * F_HZ * t)
    wave = -np.cos(2 * np.pi * F_HZ * t) if force_phase == "quadrature" else np.sin(
        2 * np.pi * F_HZ * t)
    return t, x, 500.0 + B_MN * wave


@pytest.mark.parametrize("cycle_def", ["p2p", "t2t"])
def test_synthetic_quadrature_loop_has_work_pi_a_b(cycle_def):
    t, x, f = synthetic_loop("quadrature")
    sel = wl.select_cycles(x, FS_HZ, F_HZ, cycle_def, (2, 3, 4))
    cycles = wl.analyze_cycles(t, x, f, FS_HZ, sel)
    work_j = np.pi * A_MM * B_MN * 1e-6
    for c in cycles:
        assert c.time_s.size == 400
        assert c.work_j == pytest.approx(work_j, rel=1e-3)
        assert c.net_power_w == pytest.approx(work_j * F_HZ, rel=1e-2)  # power = work / period


def test_synthetic_elastic_loop_does_no_work():
    t, x, f = synthetic_loop("in-phase")
    sel = wl.select_cycles(x, FS_HZ, F_HZ, "p2p", (2, 3, 4))
    for c in wl.analyze_cycles(t, x, f, FS_HZ, sel):
        assert abs(c.work_j) < 1e-3 * np.pi * A_MM * B_MN * 1e-6


@pytest.mark.parametrize(("cycle_def", "start_mm", "rising"), [
    ("lo", 0.0, True), ("p2p", A_MM, False), ("t2t", -A_MM, True)])
def test_cycles_start_where_their_definition_says(cycle_def, start_mm, rising):
    _, x, _ = synthetic_loop("quadrature")
    sel = wl.select_cycles(x, FS_HZ, F_HZ, cycle_def, (2, 3))
    step_mm = 2 * np.pi * F_HZ / FS_HZ * A_MM  # largest change per sample
    for cycle in (2, 3):
        first = int(np.flatnonzero(sel.mask(cycle))[0])
        assert x[first] == pytest.approx(start_mm, abs=2 * step_mm)
        assert (x[first + 5] > x[first]) == rising


def test_bad_selection_is_a_user_error(trial):
    with pytest.raises(UserError, match=r"keep-cycles \[7\] out of range; .* cycles 1-6"):
        wl.select_cycles(trial.position_mm, 10000.0, 28.0, "p2p", (6, 7))
    with pytest.raises(UserError, match="cycle definition is 'x2x'"):
        wl.select_cycles(trial.position_mm, 10000.0, 28.0, "x2x", (1,))
    with pytest.raises(UserError, match="no position cycles found"):
        wl.select_cycles(np.zeros(4000), 10000.0, 28.0, "lo", (1,))


@pytest.mark.parametrize(("text", "cycles"), [("3-5", (3, 4, 5)), ("2,4", (2, 4)), ("4", (4,)),
                                              ("1-2,2-3", (1, 2, 3))])
def test_parse_cycle_range(text, cycles):
    assert wl.parse_cycle_range(text) == cycles


@pytest.mark.parametrize("text", ["a-b", "5-3", "0-2", ""])
def test_parse_cycle_range_rejects(text):
    with pytest.raises(UserError, match="keep-cycles"):
        wl.parse_cycle_range(text)


def test_isometric_timing_matches_workloopr():
    """workloopR tests/testthat/test-isometric-timing.R, both example files."""
    tet = read_ddf(DATA / "tetanus.ddf")
    t = wl.isometric_timing(tet.time_s, tet.force_mn, tet.stim, relaxing_pct=())
    assert (t.time_stim_s, t.force_stim_mn) == pytest.approx((0.1002, 141.0045))
    assert (t.time_peak_s, t.force_peak_mn) == pytest.approx((0.1364, 2626.289))
    assert [(p.time_s, p.force_mn) for p in t.rising] == [
        pytest.approx((0.1097, 395.9985)), pytest.approx((0.1282, 2383.387))]
    assert t.relaxing == ()
    tw = read_ddf(DATA / "twitch.ddf")
    t = wl.isometric_timing(tw.time_s, tw.force_mn, tw.stim, (43.0,), (34.0,))
    assert (t.time_stim_s, t.force_stim_mn) == pytest.approx((0.1002, 224.067))
    assert (t.time_peak_s, t.force_peak_mn) == pytest.approx((0.1141, 412.4495))
    assert (t.rising[0].time_s, t.rising[0].force_mn) == pytest.approx((0.1066, 307.1295))
    assert (t.relaxing[0].time_s, t.relaxing[0].force_mn) == pytest.approx((0.1375, 288.4205))
    assert t.time_to_peak_s == pytest.approx(0.0139)


def test_isometric_timing_of_a_known_twitch():
    """Alpha-function twitch F = Fp·(s/τ)·e^(1 - s/τ) after a stimulus at 50 ms: peak at τ."""
    fs, tau_s, stim_s = 10000.0, 0.02, 0.05
    t = np.arange(1, 4001) / fs
    s = np.clip(t - stim_s, 0.0, None)
    force = 100.0 * (s / tau_s) * np.exp(1 - s / tau_s)
    stim = (np.abs(t - stim_s) < 0.5 / fs).astype(float)
    timing = wl.isometric_timing(t, force, stim, (50.0,), (50.0,))
    assert timing.time_to_peak_s == pytest.approx(tau_s, abs=1 / fs)
    # F/Fp = 0.5 at s/τ ≈ 0.2319 (rising) and ≈ 2.6783 (relaxing)
    assert timing.rising[0].time_s - stim_s == pytest.approx(0.2319 * tau_s, abs=1 / fs)
    assert timing.relaxing[0].time_s - stim_s == pytest.approx(2.6783 * tau_s, abs=1 / fs)
    with pytest.raises(UserError, match=r"rising set points \[100.0\] out of range"):
        wl.isometric_timing(t, force, stim, (100.0,))
    with pytest.raises(UserError, match="no stimulus pulse"):
        wl.isometric_timing(t, force, np.zeros_like(t))


def test_cli_json_gives_workloopr_p2p_numbers(capsys):
    code = main(["workloop", str(DATA / "workloop.ddf"), "--cycle-def", "p2p",
                 "--keep-cycles", "3-5", "--gear-ratio", "2", "--json"])
    assert code == 0
    result = json.loads(capsys.readouterr().out)
    work, power = WORKLOOPR[("p2p", (3, 4, 5), 2.0)]
    assert [c["cycle"] for c in result["cycles"]] == [3, 4, 5]
    assert [c["work_j"] for c in result["cycles"]] == pytest.approx(work, rel=1e-6)
    assert [c["net_power_w"] for c in result["cycles"]] == pytest.approx(power, rel=1e-6)
    assert result["total_cycles"] == 6


def test_cli_table_and_errors(capsys):
    assert main(["workloop", str(DATA / "workloop.ddf")]) == 0  # lo, cycles 4-6, as the vignette
    out = capsys.readouterr().out
    assert "3 of 6 cycles (lo)" in out and "3.0071" in out and "98.7027" in out
    for argv, message in [
        (["workloop", str(DATA / "twitch.ddf")], "not a work loop"),
        (["workloop", str(DATA / "workloop.ddf"), "--keep-cycles", "5-9"], "out of range"),
        (["workloop", str(DATA / "workloop.ddf"), "--gear-ratio", "-2"], "gear ratio is -2"),
        (["workloop", str(DATA / "absent.ddf")], "no such file"),
    ]:
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1 and "Traceback" not in err
