"""Sweeps: grid parsing, the batch engine against ``simulate``, resume, outputs and refusals."""

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from hilctl.cli import main
from hilctl.errors import UserError
from hilctl.json_values import json_safe
from hilctl.offline.sweep import AXES, SweepSpec, parse_values, run_sweep
from hilctl.offline.sweep_engine import simulate_batch
from hilctl.offline.trials import run_offline
from hilctl.virtual_env.params import ModelParams, Trial
from hilctl.virtual_env.simulation import simulate


def _close(a, b, rel=1e-9, where="") -> None:
    """Recursive equality, floats to ``rel`` relative (NaN/None equal to each other)."""
    if isinstance(a, dict):
        assert set(a) == set(b), where
        for k in a:
            _close(a[k], b[k], rel, f"{where}.{k}")
    elif isinstance(a, list):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _close(x, y, rel, f"{where}[{i}]")
    elif isinstance(a, float) and isinstance(b, float):
        assert a == pytest.approx(b, rel=rel, abs=0.0), where
    else:
        assert a == b, where


# -- grid parsing ----------------------------------------------------------------------------------

def test_lists_and_ranges_parse():
    assert parse_values("--gain", "1,2.5,4") == [1.0, 2.5, 4.0]
    assert parse_values("--offset", "0.01:0.2:5") == [0.01, 0.0575, 0.105, 0.1525, 0.2]
    assert parse_values("--delay-ms", "0:40:5") == [0.0, 10.0, 20.0, 30.0, 40.0]
    assert parse_values("--gain", "3:3:1") == [3.0]


@pytest.mark.parametrize(("text", "needle"), [
    ("1:2", "start:stop:count"),
    ("1:2:0", "count '0' must be a whole number"),
    ("1:2:1.5", "count '1.5'"),
    ("1:2:1", "count of 1 needs start = stop"),
    ("1,x", "'x' is not a number"),
    ("1,nan", "not a finite number"),
    ("1,2,1", "repeated value(s) 1.0"),
    ("", "'' is not a number"),
])
def test_bad_lists_are_refused_naming_flag_and_value(text, needle):
    with pytest.raises(UserError) as err:
        parse_values("--gain", text)
    assert str(err.value).startswith(f"--gain {text!r}") and needle in str(err.value)


def test_a_bad_cell_is_refused_before_anything_runs(tmp_path):
    spec = SweepSpec({"gain": [1.0], "offset": [0.05], "delay_ms": [20.0, 0.3],
                      "initial_height_m": [1.2]}, 1.0, {})
    with pytest.raises(UserError, match=r"delay_ms 0\.3.*whole number of ticks"):
        run_sweep(spec, tmp_path / "out")
    assert not (tmp_path / "out").exists()


# -- the batch engine is simulate() --------------------------------------------------------------

@pytest.mark.parametrize("changes", [
    {"gain": 2.0, "offset": 0.1},
    {"gain": 4.0, "offset": 0.01, "flight_muscle": "reset"},
    {"gain": 3.0, "offset": 0.1, "flight_muscle": "freeze", "delay_ms": 0.0},
    {"gain": 1.0, "offset": 0.05, "t_ext_s": 0.05, "delay_ms": 7.5},
    {"gain": 0.0, "offset": 0.0},  # collapses on the first landing
])
def test_batch_columns_are_simulate_columns_bit_for_bit(changes):
    trials = [Trial(params=ModelParams(**changes), initial_height_m=h, duration_s=2.0)
              for h in (1.1, 1.3)]
    for trial, record in zip(trials, simulate_batch(trials), strict=True):
        series = simulate(trial)
        assert record.collapsed == series.collapsed
        for name, column in record.columns.items():
            np.testing.assert_array_equal(column, series.columns[name], err_msg=name)


def test_interpreted_fallback_without_numba_gives_the_same_columns(tmp_path):
    code = (
        "import sys; sys.modules['numba'] = None\n"
        "import numpy as np\n"
        "from hilctl.offline import sweep_engine as se\n"
        "from hilctl.virtual_env.params import ModelParams, Trial\n"
        "from hilctl.virtual_env.simulation import simulate\n"
        "t = Trial(params=ModelParams(gain=3.0, offset=0.1), duration_s=1.0)\n"
        "r = se.simulate_batch([t])[0]; s = simulate(t)\n"
        "print(se.COMPILED, all(np.array_equal(r.columns[k], s.columns[k]) for k in r.columns))\n"
    )
    env = {**os.environ, "HILCTL_CACHE_DIR": str(tmp_path)}  # no module built ahead of time
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env=env, check=True).stdout.split()
    assert out == ["False", "True"]


# -- sweeps ---------------------------------------------------------------------------------------

def _spec(duration_s=3.0, **axes) -> SweepSpec:
    base = {"gain": [1.0, 4.0], "offset": [0.01, 0.1], "delay_ms": [0.0, 12.5],
            "initial_height_m": [1.3]}
    return SweepSpec({**base, **axes}, duration_s, {})


def test_sweep_cells_equal_single_simulations(tmp_path):
    spec = _spec()
    result = run_sweep(spec, tmp_path, jobs=2, progress=False)
    assert [tuple(r[a] for a in AXES) for r in result.rows] == [
        tuple(getattr(c, a) for a in AXES) for c in spec.cells()]
    assert any(r["collapsed"] for r in result.rows) and not all(r["collapsed"]
                                                                for r in result.rows)
    for cell, row in zip(spec.cells(), result.rows, strict=True):
        single = json_safe(run_offline(spec.trial(cell)).metrics)
        _close({k: v for k, v in row.items() if k not in AXES}, single, where=cell.key)
    on_disk = json.loads((tmp_path / "cells.json").read_text())
    assert on_disk == result.rows
    csv_lines = (tmp_path / "cells.csv").read_text().splitlines()
    assert len(csv_lines) == 1 + len(result.rows)
    assert csv_lines[0].startswith("gain,offset,delay_ms,initial_height_m,steady_apex_m")
    assert "work_loop.hysteresis" in csv_lines[0]


def test_resume_skips_finished_cells_and_keeps_their_files(tmp_path, capsys):
    first = run_sweep(_spec(gain=[1.0], delay_ms=[0.0]), tmp_path, progress=False)
    assert first.skipped == 0 and len(first.rows) == 2
    cells = sorted((tmp_path / "cells").glob("*.json"))
    before = {p: (p.stat().st_mtime_ns, p.read_bytes()) for p in cells}

    assert main(["sweep", "--gain", "1,4", "--offset", "0.01,0.1", "--delay-ms", "0",
                 "--initial-height-m", "1.3", "--duration-s", "3", "--jobs", "1",
                 "--out", str(tmp_path), "--json", "--no-plots"]) == 0
    captured = capsys.readouterr()
    assert "resumed: 2 of 4 cells" in captured.err
    out = json.loads(captured.out)
    assert set(out) == {"cells", "wall_s"} and len(out["cells"]) == 4
    assert {p: (p.stat().st_mtime_ns, p.read_bytes()) for p in cells} == before
    assert len(list((tmp_path / "cells").glob("*.json"))) == 4


def test_a_different_sweep_in_the_same_directory_is_refused(tmp_path):
    run_sweep(_spec(duration_s=1.0, gain=[1.0], offset=[0.1], delay_ms=[0.0]), tmp_path,
              progress=False)
    with pytest.raises(UserError, match=r"--out .*duration_s"):
        run_sweep(_spec(duration_s=2.0, gain=[1.0], offset=[0.1], delay_ms=[0.0]), tmp_path,
                  progress=False)


def test_cli_writes_contours_and_delay_curves(tmp_path, capsys):
    assert main(["sweep", "--gain", "2,4", "--offset", "0.05,0.1", "--delay-ms", "10,20",
                 "--duration-s", "2", "--jobs", "1", "--out", str(tmp_path)]) == 0
    assert "8 cells (8 run, 0 skipped)" in capsys.readouterr().out
    pngs = sorted(p.name for p in tmp_path.glob("*.png"))
    assert pngs == ["apex_contour_delay10ms_h1.2m.png", "apex_contour_delay20ms_h1.2m.png",
                    "delay_curves_offset0.05_h1.2m.png", "delay_curves_offset0.1_h1.2m.png"]
    assert all((tmp_path / p).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in pngs)


def test_cli_writes_convergence_when_initial_heights_are_swept(tmp_path):
    assert main(["sweep", "--gain", "2,4", "--offset", "0.1", "--initial-height-m", "1.1,1.4",
                 "--duration-s", "2", "--jobs", "1", "--out", str(tmp_path)]) == 0
    assert sorted(p.name for p in tmp_path.glob("*.png")) == [
        "convergence_gain2_offset0.1_delay20ms.png", "convergence_gain4_offset0.1_delay20ms.png"]


def test_swept_parameters_cannot_also_be_set(tmp_path, capsys):
    assert main(["sweep", "--set", "gain=2", "--out", str(tmp_path)]) == 2
    assert "--set gain: swept by its own flag" in capsys.readouterr().err


def test_scheduler_without_dask_says_which_extra(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "dask.distributed", None)  # as if the extra were absent
    assert main(["sweep", "--scheduler", "tcp://127.0.0.1:1", "--duration-s", "1",
                 "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "--scheduler tcp://127.0.0.1:1" in err and "hilctl[dask]" in err


def test_metrics_of_a_collapsed_cell_are_null_not_nan(tmp_path):
    result = run_sweep(_spec(duration_s=1.0, gain=[0.0], offset=[0.0], delay_ms=[0.0]),
                       tmp_path, progress=False)
    row = result.rows[0]
    assert row["collapsed"] and row["steady_apex_m"] is None
    assert not any(isinstance(v, float) and math.isnan(v) for v in row.values())


def test_a_dask_cluster_gives_the_same_cells(tmp_path):
    distributed = pytest.importorskip("distributed")
    spec = _spec(duration_s=1.0, gain=[2.0, 4.0], delay_ms=[20.0])
    local = run_sweep(spec, tmp_path / "local", progress=False).rows
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False,
                                  protocol="tcp", dashboard_address=None) as cluster:
        remote = run_sweep(spec, tmp_path / "dask", scheduler=cluster.scheduler_address,
                           progress=False).rows
    assert remote == local
