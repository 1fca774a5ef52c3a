"""``hilctl analyze`` and ``hilctl report``: a log scores as the run that wrote it."""

import json
import math
import re

import numpy as np
import pytest

from hilctl.analysis.plots import apex_contour_figure
from hilctl.analysis.scoring import analyze_file, hop_table, return_map, timing_summary
from hilctl.cli import main
from hilctl.json_values import json_safe
from hilctl.offline.trials import run_offline, write_offline_log
from hilctl.recording.trial_log import (
    EVENTS_TOPIC,
    TICK_TOPIC,
    TrialLogWriter,
    read_trial_log,
)
from hilctl.virtual_env.controller import Phase
from hilctl.virtual_env.params import ModelParams, Trial

SIMULATE_KEYS = {"steady_apex_m", "apex_spread_m", "apex_heights_m", "cycle", "hop_frequency_hz",
                 "leg_stiffness_n_per_m", "max_compression", "collapsed", "ticks", "wall_s",
                 "work_loop"}
FIGURES = {"com.png", "length.png", "stim_force.png", "work_loop.png", "return_map.png",
           "convergence.png"}


def _trial_file(tmp_path, name="trial.mcap", duration_s=4.0, initial_height_m=1.2, **params):
    trial = Trial(params=ModelParams(**params), initial_height_m=initial_height_m,
                  duration_s=duration_s)
    result = run_offline(trial)
    path = tmp_path / name
    write_offline_log(path, trial, result.series, "simulate")
    return path, result


@pytest.mark.parametrize("params", [
    {"gain": 2.0, "offset": 0.1},
    {"gain": 1.0, "offset": 0.05, "t_ext_s": 0.05},  # model time must skip the extended flight
    {"gain": 0.0, "offset": 0.0},  # collapses
])
def test_metrics_from_the_mcap_equal_the_simulation_that_wrote_it(tmp_path, params):
    path, result = _trial_file(tmp_path, **params)
    _, analysis = analyze_file(path)
    assert json_safe(analysis.metrics) == json_safe(result.metrics)  # exactly
    assert analysis.metrics["collapsed"] == result.series.collapsed


def test_the_log_reads_back_every_tick_exactly(tmp_path):
    path, result = _trial_file(tmp_path, duration_s=2.0)
    log = read_trial_log(path)
    for name in ("tick", "phase", "y_m", "ydot_m_per_s", "force_n", "l_ce_m", "stim"):
        np.testing.assert_array_equal(log.columns[name], result.series.columns[name])
    assert [(e["tick"], e["kind"]) for e in log.events] == result.series.events


def test_a_truncated_log_reads_up_to_its_last_complete_chunk(tmp_path):
    path, result = _trial_file(tmp_path, duration_s=2.0)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    ticks = read_trial_log(cut).columns["tick"]
    assert 0 < ticks.size < len(result.series)
    assert ticks.tolist() == list(range(ticks.size))


def test_return_map_of_a_known_stable_case_is_stable(tmp_path):
    path, result = _trial_file(tmp_path, duration_s=15.0, gain=1.0, offset=0.05)
    _, analysis = analyze_file(path)
    rm = analysis.return_map
    assert -1.0 < rm["slope"] < 1.0 and rm["stable"] is True
    assert rm["pairs"] == len(result.metrics["apex_heights_m"]) - 2
    assert rm["fixed_point_m"] == pytest.approx(result.metrics["steady_apex_m"], abs=1e-3)


def test_return_map_recovers_a_known_line():
    apexes = [0.3]
    for _ in range(12):
        apexes.append(-0.6 * apexes[-1] + 0.16)  # fixed point 0.1, oscillating approach
    rm = return_map(apexes)
    assert rm["slope"] == pytest.approx(-0.6, rel=1e-9)
    assert rm["fixed_point_m"] == pytest.approx(0.1, rel=1e-9) and rm["stable"] is True
    diverging = [0.1 + 1e-3 * 1.5**n for n in range(8)]
    assert return_map(diverging)["stable"] is False
    flat = return_map([0.2] * 8)
    assert math.isnan(flat["slope"]) and flat["stable"] is None


def test_hop_table_accounts_for_every_hop(tmp_path):
    path, result = _trial_file(tmp_path, duration_s=4.0, gain=2.0, offset=0.1)
    log, analysis = analyze_file(path)
    hops = analysis.hops
    apexes = result.metrics["apex_heights_m"]
    assert hops[0]["apex_m"] == pytest.approx(1.2 - 0.99)
    assert [h["apex_m"] for h in hops[1:len(apexes) + 1]] == apexes
    phase = log.columns["phase"]
    dt = analysis.params.dt_s
    assert sum(h["contact_time_s"] for h in hops) == pytest.approx(
        np.count_nonzero(phase == Phase.STANCE) * dt)
    assert sum(h["flight_time_s"] for h in hops) == pytest.approx(
        np.count_nonzero(phase == Phase.FLIGHT) * dt)
    assert all(h["complete"] for h in hops[:-1]) and not hops[-1]["complete"]
    assert max(h["peak_force_n"] for h in hops if h["contact_time_s"]) == pytest.approx(
        float(log.columns["force_n"][phase == Phase.STANCE].max()))
    assert hop_table({**log.columns, "phase": phase[:0]}, analysis.params, []) == []


def test_timing_summary_of_a_real_time_log(tmp_path):
    path = tmp_path / "rt.mcap"
    tet = np.arange(1000) % 600.0  # 99 of every 600 ticks over the 500 µs budget
    lateness = np.linspace(0.0, 99.9, 1000)
    with TrialLogWriter(path, 0.0005) as log:
        for k in range(1000):
            log.write(TICK_TOPIC, k, {"tick": k, "time_s": k * 0.0005, "phase": 0, "y_m": 1.2,
                                      "ydot_m_per_s": 0.0, "force_n": 0.0, "l_mtc_m": 0.03,
                                      "l_ce_m": 0.024, "activation": 0.0, "stim": 0.0,
                                      "lateness_us": lateness[k], "tet_us": tet[k],
                                      "lag_ticks": int(k % 4 == 0)})
        log.write(EVENTS_TOPIC, 700, {"tick": 700, "kind": "overrun"})
    timing = timing_summary(read_trial_log(path), 0.0005)
    assert timing["tet_us"]["max"] == 599.0
    assert timing["lateness_us"]["p50"] == pytest.approx(np.percentile(lateness, 50))
    assert timing["lateness_us"]["p999"] == pytest.approx(np.percentile(lateness, 99.9))
    assert timing["ticks_over_budget"] == int(np.count_nonzero(tet > 500.0))
    assert timing["overrun_events"] == 1
    assert timing["one_period_share"] == 0.75


def test_offline_logs_have_no_timing(tmp_path):
    path, _ = _trial_file(tmp_path, duration_s=1.0)
    assert analyze_file(path)[1].timing is None


def test_cli_json_has_simulate_keys_and_plots(tmp_path, capsys):
    path, result = _trial_file(tmp_path, duration_s=4.0, gain=2.0, offset=0.1)
    plots = tmp_path / "plots"
    assert main(["analyze", str(path), "--json", "--plots", str(plots)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) >= SIMULATE_KEYS | {"hops", "return_map", "timing"}
    assert out["apex_heights_m"] == result.metrics["apex_heights_m"]
    assert {p.name for p in plots.iterdir()} == FIGURES
    assert main(["analyze", str(path)]) == 0
    assert "return map" in capsys.readouterr().out


@pytest.mark.parametrize(("content", "needle"), [
    (None, "no such file"),
    (b"not an mcap file", "not an MCAP file"),
])
def test_cli_refuses_what_is_not_a_trial(tmp_path, capsys, content, needle):
    path = tmp_path / "x.mcap"
    if content is not None:
        path.write_bytes(content)
    assert main(["analyze", str(path)]) == 2
    assert needle in capsys.readouterr().err


def test_report_of_one_trial_is_self_contained_html(tmp_path, capsys):
    path, _ = _trial_file(tmp_path, duration_s=3.0)
    assert main(["report", str(path)]) == 0
    html = (tmp_path / "trial.html").read_text()
    assert html.startswith("<!DOCTYPE html>") and html.count('src=\'data:image/png;base64,') == 6
    assert "Return map" in html and "Hops" in html and "<script" not in html


def test_report_of_a_run_directory_covers_every_trial(tmp_path, capsys):
    run = tmp_path / "data" / "protocol_runs" / "run-1"
    run.mkdir(parents=True)
    for i, h in enumerate((1.1, 1.3)):
        _trial_file(run, name=f"00{i}-trial-a0.mcap", duration_s=2.0, initial_height_m=h)
    (run / "002-isometric-a0.mcap").write_bytes(b"not an mcap file")
    assert main(["report", "run-1", "--data-dir", str(tmp_path / "data")]) == 0
    assert "2 trial(s), 1 file(s) not reported" in capsys.readouterr().out
    html = (run / "report.html").read_text()
    assert "Run summary" in html and "000-trial-a0.mcap" in html and "001-trial-a0.mcap" in html
    assert "002-isometric-a0.mcap: not reported" in html
    assert html.count("data:image/png;base64,") == 1 + 2 * 6


def test_report_of_an_unknown_target_is_refused(tmp_path, capsys):
    assert main(["report", "nope", "--data-dir", str(tmp_path)]) == 2
    assert "TARGET 'nope'" in capsys.readouterr().err


def test_the_summarys_hop_count_is_the_tables(tmp_path, capsys):
    path, _ = _trial_file(tmp_path, duration_s=6.0, gain=2.0, offset=0.1)
    assert main(["analyze", str(path)]) == 0
    out = capsys.readouterr().out
    said = re.search(r"ticks, (\d+) hops(?: and (\d+) incomplete)?", out)
    assert said is not None, out
    rows = [line for line in out.splitlines() if re.match(r"\s+\d+\s+(-?\d+\.\d|nan)", line)]
    incomplete = [r for r in rows if r.endswith("(incomplete)")]
    assert int(said[1]) == len(rows) - len(incomplete) and int(said[1]) > 0
    assert int(said[2] or 0) == len(incomplete)


def test_the_contour_marks_every_collapsed_cell_even_one_with_an_apex():
    """cells.csv's collapsed=True is what is marked, not only the cells with no apex: a trial
    can hop steadily before it falls."""
    gains, offsets = [1.0, 2.0, 3.0], [0.01, 0.1]
    apex = np.array([[np.nan, 0.3, 0.4], [0.2, 0.3, 0.4]])
    collapsed = np.array([[1, 1, 0], [0, 0, 0]])  # (2.0, 0.01) collapsed after a steady apex
    fig = apex_contour_figure(gains, offsets, apex, "t", collapsed=collapsed)
    (marked,) = [line for line in fig.axes[0].lines if line.get_label() == "collapsed"]
    assert sorted(zip(marked.get_xdata(), marked.get_ydata(), strict=True)) == [
        (1.0, 0.01), (2.0, 0.01)]
    legend = fig.axes[0].get_legend()
    assert legend.get_bbox_to_anchor().y0 < fig.axes[0].bbox.y0  # under the axes, off the data
