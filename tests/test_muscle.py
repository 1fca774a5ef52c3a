"""Hill-muscle identities and the uniqueness of the backward-Euler CE root."""

import itertools
import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from hilctl.virtual_env.muscle import HillMuscle
from hilctl.virtual_env.params import ModelParams

P = ModelParams()
M = HillMuscle(P)


def test_force_length_peaks_at_optimum():
    assert M.force_length(P.l_opt_m) == 1.0
    assert M.force_length(P.l_opt_m * 1.1) < 1.0
    assert M.force_length(P.l_opt_m * 0.9) < 1.0
    # c = ln 0.05: at one width from the optimum the force is 5 % of the maximum
    assert M.force_length(P.l_opt_m * (1 + P.fl_width)) == pytest.approx(0.05)


def test_force_velocity_identities():
    assert M.force_velocity(0.0) == 1.0
    assert M.force_velocity(-P.v_max_m_per_s) == 0.0
    assert M.force_velocity(1e6) == pytest.approx(M.ecc_asymptote, rel=1e-4)
    assert M.force_velocity(-0.01) < 1.0 < M.force_velocity(0.01)


@given(st.one_of(st.floats(-0.13, -1e-4), st.floats(1e-4, 5.0)))
def test_force_velocity_slope_is_its_derivative(v):
    h = 1e-6 * max(abs(v), 1e-3)  # a step that keeps clear of the kink at v = 0
    numeric = (M.force_velocity(v + h) - M.force_velocity(v - h)) / (2 * h)
    assert M.force_velocity_slope(v) == pytest.approx(numeric, rel=1e-5, abs=1e-8)


@given(st.floats(-0.14, 0.0))
def test_force_velocity_inverse_round_trip_concentric(v):
    assert M.inverse_force_velocity(M.force_velocity(v)) == pytest.approx(v, abs=1e-12)


@given(st.floats(0.0, 10.0))
def test_force_velocity_inverse_round_trip_eccentric(v):
    assert M.inverse_force_velocity(M.force_velocity(v)) == pytest.approx(v, rel=1e-9, abs=1e-12)


def test_slack_tendon_carries_no_force():
    assert M.se_force(P.l_slack_m) == 0.0
    assert M.se_force(P.l_slack_m * 0.5) == 0.0
    assert M.se_force(P.l_slack_m * (1 + P.eps_ref)) == pytest.approx(P.f_max_n)


@given(st.floats(0.0, 3.0))
def test_se_length_inverts_se_force(force):
    assert M.se_force(M.se_length(force)) == pytest.approx(force, rel=1e-12, abs=1e-15)


@given(l_ce=st.floats(0.020, 0.034), a=st.floats(0.0, 1.0), stretch_mm=st.floats(-1.0, 1.0),
       stim=st.floats(0.0, 1.0))
def test_ce_root_is_bracketed_and_unique(l_ce, a, stretch_mm, stim):
    l_mtc_next = l_ce + P.l_slack_m + stretch_mm * 1e-3
    a_next = M.activate(a, stim)
    a_eff = max(a_next, P.a_min) * P.f_max_n
    lo = -P.v_max_m_per_s
    hi = (l_mtc_next - l_ce - P.l_slack_m) / P.dt_s
    l_ce_next = M.contract(l_ce, a_next, l_mtc_next)
    v = (l_ce_next - l_ce) / P.dt_s
    if hi <= lo:
        assert v == pytest.approx(lo)
        return
    assert lo <= v <= hi
    g_lo = M._residual(lo, l_ce, l_mtc_next, a_eff)
    assert g_lo >= 0.0 >= M._residual(hi, l_ce, l_mtc_next, a_eff)
    # the root solves the implicit equation to the tolerance ...
    assert abs(M._residual(v, l_ce, l_mtc_next, a_eff)) <= 1e-9 * P.f_max_n
    # ... and is the only sign change: the residual decreases across the bracket
    grid = [lo + (hi - lo) * i / 64 for i in range(65)]
    values = [M._residual(x, l_ce, l_mtc_next, a_eff) for x in grid]
    assert all(b <= a_ + 1e-12 for a_, b in itertools.pairwise(values))


def test_activation_update_is_exact_exponential():
    a = M.activate(0.0, 1.0)
    assert a == pytest.approx(1.0 - math.exp(-P.dt_s / P.tau_act_s), rel=1e-15)
    assert M.activate(0.3, 0.3) == 0.3


def test_step_stays_finite_where_explicit_ode5_fails():
    # touchdown: MTC stretched at about v_max with the muscle at rest (docs/design/model.md §7)
    l_ce, a = 0.028, 0.0
    l_mtc = l_ce + P.l_slack_m
    for _ in range(200):
        l_mtc += P.v_max_m_per_s * P.dt_s
        l_ce, a = M.step(l_ce, a, l_mtc, 0.5)
        assert math.isfinite(l_ce) and math.isfinite(a)
    assert 0.0 < M.se_force(l_mtc - l_ce) < 3.0 * P.f_max_n
