"""The thesis's qualitative results, and the default scheme against the ode5 reference."""

import itertools

import numpy as np
import pytest

from hilctl.virtual_env.metrics import trial_metrics
from hilctl.virtual_env.params import ModelParams, Trial
from hilctl.virtual_env.simulation import simulate, simulate_reference


def _metrics(duration_s=15.0, initial_height_m=1.2, n_sub=None, **params):
    trial = Trial(params=ModelParams(**params), initial_height_m=initial_height_m,
                  duration_s=duration_s)
    series = simulate(trial) if n_sub is None else simulate_reference(trial, n_sub)
    return trial_metrics(series.columns, trial.params, series.collapsed)


def test_steady_apex_is_independent_of_initial_height():
    y_land = ModelParams().landing_height_m
    apexes = []
    for factor in (1.02, 1.08, 1.14, 1.20):
        m = _metrics(initial_height_m=factor * y_land)
        assert not m["collapsed"] and m["cycle"] == 1
        apexes.append(m["steady_apex_m"])
    assert max(apexes) - min(apexes) < 0.01 * np.mean(apexes)


def test_apex_falls_as_offset_rises_at_gain_two():
    apexes = [_metrics(gain=2.0, offset=b)["steady_apex_m"] for b in (0.05, 0.1, 0.2, 0.3)]
    assert all(a > b for a, b in itertools.pairwise(apexes)), apexes


def test_force_feedback_work_loop_is_more_spring_like_than_constant_stimulation():
    reflex = _metrics(gain=1.0, offset=0.05)["work_loop"]
    constant = _metrics(gain=0.0, offset=0.6)["work_loop"]
    assert reflex["hysteresis"] < 0.5 * constant["hysteresis"]
    assert reflex["linearity_r2"] > constant["linearity_r2"]


@pytest.mark.parametrize("delay_ms", [0.0, 10.0, 20.0, 30.0])
def test_period_one_hopping_across_delays(delay_ms):
    m = _metrics(delay_ms=delay_ms)
    assert not m["collapsed"]
    assert m["cycle"] == 1


@pytest.mark.parametrize(("gain", "offset"), [(1.0, 0.05), (2.0, 0.1)])
def test_default_scheme_within_five_percent_of_substepped_reference(gain, offset):
    fast = _metrics(duration_s=4.0, gain=gain, offset=offset)
    ref = _metrics(duration_s=4.0, n_sub=20, gain=gain, offset=offset)
    assert len(fast["apex_heights_m"]) == len(ref["apex_heights_m"]) >= 3
    for a, b in zip(fast["apex_heights_m"], ref["apex_heights_m"], strict=True):
        assert a == pytest.approx(b, rel=0.05)


@pytest.mark.slow
def test_default_scheme_against_converged_reference():
    fast = _metrics(duration_s=10.0)
    ref = _metrics(duration_s=10.0, n_sub=50)
    assert fast["steady_apex_m"] == pytest.approx(ref["steady_apex_m"], rel=0.05)
    assert fast["hop_frequency_hz"] == pytest.approx(ref["hop_frequency_hz"], rel=0.05)
