"""docs/design/model.md §9 metrics on series whose answers are known in closed form."""

import math

import numpy as np
import pytest

from hilctl.virtual_env.controller import Phase
from hilctl.virtual_env.metrics import apex_heights, cycle_period, hop_frequency, work_loop


def test_apex_of_a_ballistic_arc():
    g, dt = 9.81, 5e-4
    t = np.arange(0, 0.3, dt)
    ydot = 1.0 - g * t
    y = 1.0 + t - 0.5 * g * t * t
    phase = np.full(t.size, Phase.FLIGHT, dtype=np.int8)
    apex = apex_heights(phase, y, ydot, g)
    assert apex.size == 1
    assert apex[0] == pytest.approx(1.0 + 1.0 / (2 * g), abs=1e-12)


def test_cycle_period_finds_period_two_and_irregular():
    assert cycle_period(np.array([0.2] * 6)) == 1
    assert cycle_period(np.array([0.1, 0.3] * 6)) == 2
    assert cycle_period(np.array([0.1, 0.2, 0.35, 0.15, 0.4, 0.05, 0.3, 0.22, 0.5, 0.13,
                                  0.45, 0.02, 0.33, 0.27, 0.19, 0.41, 0.07])) == 0


def test_hop_frequency_uses_touchdown_periods_in_model_time():
    phase = np.array(([Phase.FLIGHT] * 30 + [Phase.STANCE] * 20) * 8, dtype=np.int8)
    model_time = np.arange(phase.size) * 0.01
    assert hop_frequency(phase, model_time) == pytest.approx(2.0)


def test_a_linear_spring_has_no_hysteresis():
    k, x_max = 50.0, 0.1
    x = x_max * np.sin(np.linspace(0, math.pi, 401))
    y_land = 0.99
    loop = work_loop(k * x, y_land - x, y_land, slice(0, x.size))
    assert loop["w_in_j"] == pytest.approx(0.5 * k * x_max**2, rel=1e-4)
    assert loop["net_j"] == pytest.approx(0.0, abs=1e-9)
    assert loop["hysteresis"] == pytest.approx(0.0, abs=1e-6)
    assert loop["linearity_r2"] == pytest.approx(1.0)


def test_a_damped_spring_absorbs_energy():
    k, c, x_max = 50.0, 2.0, 0.1
    s = np.linspace(0, math.pi, 401)
    x, v = x_max * np.sin(s), x_max * np.cos(s)
    loop = work_loop(k * x + c * v, 0.99 - x, 0.99, slice(0, x.size))
    assert loop["net_j"] > 0.0
    assert loop["lobe_absorb_j"] == pytest.approx(loop["net_j"], rel=0.02)
    assert loop["hysteresis"] > 0.1
