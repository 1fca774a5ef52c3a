"""The compiled engine is ``simulate``: every column, event and metric, bit for bit, compiled
or interpreted, and it is what offline trials run on."""

import json
import os
import pickle
import subprocess
import sys

import numpy as np
import pytest

from hilctl.json_values import json_safe
from hilctl.offline import sweep_engine
from hilctl.offline.trials import run_offline
from hilctl.recording.trial_log import TICK_FIELDS
from hilctl.virtual_env.metrics import trial_metrics
from hilctl.virtual_env.params import ModelParams, Trial
from hilctl.virtual_env.simulation import COLUMNS, simulate

#: Gains, offsets, heights, delays, a collapse, extended flight and every flight_muscle mode.
CASES = [
    ({"gain": 4.0, "offset": 0.1}, 1.2),
    ({"gain": 1.0, "offset": 0.05}, 1.05),
    ({"gain": 2.5, "offset": 0.2, "delay_ms": 7.5}, 1.4),
    ({"gain": 0.0, "offset": 0.0}, 1.2),  # collapses on the first landing
    ({"gain": 3.0, "offset": 0.1, "t_ext_s": 0.05}, 1.2),  # extended flight
    ({"gain": 4.0, "offset": 0.01, "flight_muscle": "reset"}, 1.3),
    ({"gain": 3.0, "offset": 0.1, "flight_muscle": "freeze", "delay_ms": 0.0}, 1.1),
]


def _trial(changes: dict, height_m: float, duration_s: float = 3.0) -> Trial:
    return Trial(params=ModelParams(**changes), initial_height_m=height_m, duration_s=duration_s)


def _assert_same_bits(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> None:
    assert set(a) == set(b) == set(COLUMNS)
    for name in COLUMNS:
        assert a[name].dtype == b[name].dtype, name
        assert a[name].tobytes() == b[name].tobytes(), name  # -0.0 and NaN payloads included


@pytest.mark.parametrize(("changes", "height_m"), CASES)
def test_engine_series_is_simulate_bit_for_bit(changes, height_m):
    trial = _trial(changes, height_m)
    fast, model = sweep_engine.simulate_fast(trial), simulate(trial)
    _assert_same_bits(fast.columns, model.columns)
    assert set(TICK_FIELDS) <= set(fast.columns)
    assert fast.events == model.events and fast.collapsed == model.collapsed
    assert json.dumps(json_safe(trial_metrics(fast.columns, trial.params, fast.collapsed))) == (
        json.dumps(json_safe(trial_metrics(model.columns, trial.params, model.collapsed))))


def test_the_cases_cover_a_collapse_and_every_event():
    kinds = set()
    collapsed = []
    for changes, height_m in CASES:
        series = sweep_engine.simulate_fast(_trial(changes, height_m))
        kinds |= {kind for _, kind in series.events}
        collapsed.append(series.collapsed)
    assert kinds == {"touchdown", "stance_start", "takeoff", "collapse"}
    assert any(collapsed) and not all(collapsed)


def test_offline_trials_run_on_the_engine(monkeypatch):
    trial = _trial({"gain": 2.0, "offset": 0.1}, 1.2)
    calls = []
    real = sweep_engine.simulate_fast
    monkeypatch.setattr("hilctl.offline.trials.simulate_fast", lambda t: calls.append(t) or real(t))
    result = run_offline(trial)
    assert calls == [trial]
    _assert_same_bits(result.series.columns, simulate(trial).columns)


_CHILD = """
import pickle, sys
from hilctl.offline import sweep_engine
from hilctl.virtual_env.params import ModelParams, Trial
cases = pickle.loads(sys.stdin.buffer.read())
out = [sweep_engine.simulate_fast(Trial(params=ModelParams(**c), initial_height_m=h,
                                        duration_s=3.0)) for c, h in cases]
sys.stdout.buffer.write(pickle.dumps((sweep_engine.COMPILED,
                                      [(s.columns, s.events, s.collapsed) for s in out])))
"""


@pytest.mark.parametrize("how", ["NUMBA_DISABLE_JIT", "no numba"])
def test_the_interpreted_kernel_gives_the_compiled_bits(how, tmp_path):
    """The pure-Python path a platform without numba runs (so with no module built ahead of
    time in its cache), against the compiled one here."""
    code = ("import sys; sys.modules['numba'] = None\n" if how == "no numba" else "") + _CHILD
    env = {**os.environ, "NUMBA_DISABLE_JIT": "1" if how == "NUMBA_DISABLE_JIT" else "0",
           "HILCTL_CACHE_DIR": str(tmp_path)}
    cases = CASES[:5]
    proc = subprocess.run([sys.executable, "-c", code], input=pickle.dumps(cases), env=env,
                          capture_output=True, check=True)
    compiled, results = pickle.loads(proc.stdout)
    assert compiled is False
    assert sweep_engine.COMPILED  # numba is a default dependency
    for (changes, height_m), (columns, events, collapsed) in zip(cases, results, strict=True):
        here = sweep_engine.simulate_fast(_trial(changes, height_m))
        _assert_same_bits(columns, here.columns)
        assert (events, collapsed) == (here.events, here.collapsed)


def test_loading_the_kernel_leaves_scipy_linalg_out_and_importable():
    """numba's BLAS probe would import scipy.linalg at every simulate and sweep start."""
    code = ("import sys\n"
            "from hilctl.offline.sweep_engine import COMPILED, load_kernel\n"
            "load_kernel()\n"
            "assert not COMPILED or 'scipy.linalg' not in sys.modules, 'imported'\n"
            "import scipy.linalg\n"
            "assert scipy.linalg.norm([3.0, 4.0]) == 5.0\n")
    subprocess.run([sys.executable, "-c", code], check=True)
