"""ode5 is fifth order, free flight keeps its energy, and the unrolled leg step is exact ode5."""

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from hilctl.virtual_env.leg import Leg
from hilctl.virtual_env.ode5 import DormandPrince5
from hilctl.virtual_env.params import ModelParams


def _integrate(h: float, t_end: float) -> list[float]:
    """x'' = −x from (1, 0): exact solution (cos t, −sin t)."""
    x, t = [1.0, 0.0], 0.0
    for _ in range(round(t_end / h)):
        x = DormandPrince5.step(lambda t, x: [x[1], -x[0]], t, x, h)
        t += h
    return x


def test_tableau_is_consistent():
    a, b, c = DormandPrince5.A, DormandPrince5.B, DormandPrince5.C
    assert math.isclose(sum(b), 1.0, rel_tol=1e-15)
    for row, ci in zip(a, c, strict=True):
        assert math.isclose(sum(row), ci, abs_tol=1e-15)


def test_error_falls_32_fold_per_halving():
    t_end = 2.0
    errors = []
    for h in (0.2, 0.1, 0.05):
        x = _integrate(h, t_end)
        errors.append(math.hypot(x[0] - math.cos(t_end), x[1] + math.sin(t_end)))
    ratios = [errors[i] / errors[i + 1] for i in range(len(errors) - 1)]
    for ratio in ratios:
        assert 26.0 < ratio < 38.0, ratios  # 2^5 = 32


def test_free_flight_conserves_energy():
    leg = Leg(ModelParams())
    y, v, g = 1.2, 0.0, 9.81
    energy0 = g * y + 0.5 * v * v
    for _ in range(4000):
        y, v = leg.step(y, v, 0.0, False, 5e-4)
        assert abs(g * y + 0.5 * v * v - energy0) < 1e-10


@given(y=st.floats(0.5, 0.995), v=st.floats(-3.0, 3.0), force=st.floats(0.0, 3.0),
       stance=st.booleans())
def test_unrolled_leg_step_equals_generic_ode5(y, v, force, stance):
    leg = Leg(ModelParams())
    expected = DormandPrince5.step(leg.rhs(force, stance), 0.0, [y, v], 5e-4)
    assert list(leg.step(y, v, force, stance, 5e-4)) == expected


@pytest.mark.parametrize("stance", [True, False])
def test_leg_step_agrees_with_a_fine_integration(stance):
    leg = Leg(ModelParams())
    coarse = leg.step(0.95, -0.5, 1.0, stance, 5e-4)
    fine = [0.95, -0.5]
    for _ in range(100):
        fine = DormandPrince5.step(leg.rhs(1.0, stance), 0.0, fine, 5e-6)
    assert coarse == pytest.approx(fine, abs=1e-13)
