"""The Hill-type muscle–tendon complex of docs/design/model.md §3, and its unconditionally stable
tick step.

A contractile element (CE: activation × force–length × force–velocity) in series with a
quadratic series elastic element (SE). The CE–SE pair is stiff at the frog's scale — an explicit
step at 0.5 ms goes non-finite in the first stance (docs/design/model.md §7) — so the per-tick
step is implicit: exact exponential activation, backward-Euler CE, its velocity found by Illinois
regula falsi on a bracket that always contains exactly one root.

The arithmetic is in the module's functions, over plain floats, so that the compiled engine
(:mod:`hilctl.offline.sweep_engine`) runs this very code; :class:`HillMuscle` holds the constants
of one parameter set and passes them in. The functions name them by the model's symbols:
l_slack, k_se = F_max/ε_ref² (the SE), l_opt, inv_w = 1/(l_opt w), fl_c (f_l), n, k, v_max (f_v),
a_min, f_max, dt and tol, the root's tolerance in newtons.

Signs: force positive in tension, CE velocity positive when the fibre lengthens.
"""

from __future__ import annotations

import math

from hilctl.virtual_env.params import ModelParams

#: Eccentric slope constant of the thesis's eq 2.4.
_ECC_SLOPE = 7.56
_ROOT_TOL_REL = 1e-12
_MAX_ITER = 200


# -- force laws ------------------------------------------------------------------------------------

def se_force(l_se: float, l_slack: float, k_se: float) -> float:
    """F_se = F_max (ε/ε_ref)² = k_se ε² when stretched, 0 when slack (eq 2.1)."""
    eps = (l_se - l_slack) / l_slack
    return k_se * eps * eps if eps > 0.0 else 0.0


def se_length(force: float, l_slack: float, k_se: float) -> float:
    """Inverse of :func:`se_force` when stretched: l_se = l_slack (1 + ε_ref √(F/F_max))."""
    return l_slack * (1.0 + math.sqrt(max(force, 0.0) / k_se))


def force_length(l_ce: float, l_opt: float, inv_w: float, fl_c: float) -> float:
    """f_l = exp(c |(l_ce − l_opt)/(l_opt w)|³) (eq 2.5)."""
    x = abs(l_ce - l_opt) * inv_w
    return math.exp(fl_c * x * x * x)


def force_velocity(v: float, n: float, k: float, v_max: float) -> float:
    """f_v: Hill's hyperbola when shortening (eq 2.3), Geyer's eccentric branch (eq 2.4)."""
    if v < 0.0:
        return (v_max + v) / (v_max - k * v)
    return n + (n - 1.0) * (v - v_max) / (_ECC_SLOPE * k * v + v_max)


def force_velocity_slope(v: float, n: float, k: float, v_max: float) -> float:
    """df_v/dv, the fibre's damping per unit of A·F_max·f_l (the implicit coupling's c)."""
    if v < 0.0:
        return v_max * (1.0 + k) / (v_max - k * v) ** 2
    return (n - 1.0) * v_max * (1.0 + _ECC_SLOPE * k) / (_ECC_SLOPE * k * v + v_max) ** 2


def inverse_force_velocity(f_v: float, n: float, k: float, v_max: float) -> float:
    """v such that f_v(v) = f_v; defined on [0, the eccentric asymptote)."""
    if f_v < 1.0:
        return v_max * (f_v - 1.0) / (1.0 + k * f_v)
    return v_max * (f_v - 1.0) / ((n - 1.0) + _ECC_SLOPE * k * (n - f_v))


def ce_velocity(l_ce: float, l_mtc: float, activation: float, l_slack: float, k_se: float,
                l_opt: float, inv_w: float, fl_c: float, n: float, k: float, v_max: float,
                a_min: float, f_max: float) -> float:
    """The explicit CE velocity v = f_v⁻¹(F_se / (max(A, A_min) F_max f_l)).

    The ratio is clipped to [0, N] as public Geyer-model code does, so the reference
    integration stays finite when the SE is pulled harder than the CE can hold.
    """
    f_se = se_force(l_mtc - l_ce, l_slack, k_se)
    ratio = f_se / (max(activation, a_min) * f_max * force_length(l_ce, l_opt, inv_w, fl_c))
    return inverse_force_velocity(min(ratio, n), n, k, v_max)


def activation_rate(activation: float, stim: float, tau_act: float) -> float:
    """τ dA/dt = stim − A (App. B)."""
    return (stim - activation) / tau_act


# -- the per-tick step -----------------------------------------------------------------------------

def activate(activation: float, stim: float, tau_decay: float) -> float:
    """Exact first-order activation over one tick: A⁺ = stim + (A − stim) e^(−dt/τ)."""
    return stim + (activation - stim) * tau_decay


def residual(v: float, l_ce: float, l_mtc_next: float, a_eff: float, dt: float, l_slack: float,
             k_se: float, l_opt: float, inv_w: float, fl_c: float, n: float, k: float,
             v_max: float) -> float:
    """g(v) = F_se(l_mtc⁺ − l_ce − dt v) − a_eff f_l(l_ce + dt v) f_v(v), a_eff = max(A⁺, A_min)
    F_max: the SE's pull less the CE's at the end of the tick, if the CE moves at v."""
    l_ce_next = l_ce + dt * v
    return se_force(l_mtc_next - l_ce_next, l_slack, k_se) - (
        a_eff * force_length(l_ce_next, l_opt, inv_w, fl_c) * force_velocity(v, n, k, v_max)
    )


def contract(l_ce: float, a_next: float, l_mtc_next: float, dt: float, l_slack: float,
             k_se: float, l_opt: float, inv_w: float, fl_c: float, n: float, k: float,
             v_max: float, a_min: float, f_max: float, tol: float) -> float:
    """Backward-Euler CE length at the end of the tick, the MTC ending at ``l_mtc_next``: the
    root of :func:`residual`.

    g(−v_max) ≥ 0 (no CE force at maximal shortening) and g ≤ 0 once the SE goes slack, at
    v_hi = (l_mtc⁺ − l_ce − l_slack)/dt, so the root is bracketed; it is unique because the
    SE term falls and the CE term rises with v. Illinois regula falsi finds it: the secant
    through the bracket's ends, halving the weight of an end that is kept twice in a row, so
    the bracket shrinks from both sides.
    """
    lo = -v_max
    hi = (l_mtc_next - l_ce - l_slack) / dt
    if hi <= lo:  # the tendon stays slack even at maximal shortening: the CE runs unloaded
        return l_ce + dt * lo
    a_eff = (a_min if a_min > a_next else a_next) * f_max  # max(a_next, a_min), spelled out
    g_lo = residual(lo, l_ce, l_mtc_next, a_eff, dt, l_slack, k_se, l_opt, inv_w, fl_c, n, k,
                    v_max)
    g_hi = residual(hi, l_ce, l_mtc_next, a_eff, dt, l_slack, k_se, l_opt, inv_w, fl_c, n, k,
                    v_max)
    if g_lo <= tol:
        return l_ce + dt * lo
    if -g_hi <= tol:
        return l_ce + dt * hi
    side = 0  # which end moved last: 1 lo, -1 hi
    v = lo
    for _ in range(_MAX_ITER):
        v = (lo * g_hi - hi * g_lo) / (g_hi - g_lo)
        g = residual(v, l_ce, l_mtc_next, a_eff, dt, l_slack, k_se, l_opt, inv_w, fl_c, n, k,
                     v_max)
        if abs(g) <= tol or not lo < v < hi:
            break
        if g > 0.0:
            lo, g_lo = v, g
            if side == 1:
                g_hi *= 0.5
            side = 1
        else:
            hi, g_hi = v, g
            if side == -1:
                g_lo *= 0.5
            side = -1
    return l_ce + dt * v


def step(l_ce: float, activation: float, l_mtc_next: float, stim: float, tau_decay: float,
         dt: float, l_slack: float, k_se: float, l_opt: float, inv_w: float, fl_c: float,
         n: float, k: float, v_max: float, a_min: float, f_max: float, tol: float
         ) -> tuple[float, float]:
    """Advance (l_ce, A) one tick with ``stim`` held, the MTC ending at ``l_mtc_next``: the
    activation first, then the CE against it."""
    a_next = activate(activation, stim, tau_decay)
    return contract(l_ce, a_next, l_mtc_next, dt, l_slack, k_se, l_opt, inv_w, fl_c, n, k,
                    v_max, a_min, f_max, tol), a_next


class HillMuscle:
    """Force laws and the per-tick step of one muscle, with constants fixed at construction; each
    method is the module function of the same name with them."""

    __slots__ = (
        "a_min",
        "contract_constants",
        "dt_s",
        "ecc_asymptote",
        "f_max_n",
        "fl_c",
        "inv_width_l_opt",
        "k",
        "k_se",
        "l_opt_m",
        "l_slack_m",
        "n",
        "root_tol_n",
        "tau_act_s",
        "tau_decay",
        "v_max",
    )

    def __init__(self, params: ModelParams) -> None:
        p = params
        self.f_max_n = p.f_max_n
        self.l_opt_m = p.l_opt_m
        self.l_slack_m = p.l_slack_m
        self.k_se = p.f_max_n / (p.eps_ref * p.eps_ref)  # F_se = k_se·ε² for ε > 0
        self.fl_c = p.fl_c
        self.inv_width_l_opt = 1.0 / (p.l_opt_m * p.fl_width)
        self.n = p.fv_n
        self.k = p.fv_k
        self.v_max = p.v_max_m_per_s
        self.ecc_asymptote = p.fv_n + (p.fv_n - 1.0) / (_ECC_SLOPE * p.fv_k)
        self.a_min = p.a_min
        self.dt_s = p.dt_s
        self.tau_act_s = p.tau_act_s
        self.tau_decay = math.exp(-p.dt_s / p.tau_act_s)
        self.root_tol_n = _ROOT_TOL_REL * p.f_max_n
        #: What :func:`contract` takes after its three variables (:func:`residual` the first
        #: nine, after its four), in its order.
        self.contract_constants = (
            self.dt_s, self.l_slack_m, self.k_se, self.l_opt_m, self.inv_width_l_opt, self.fl_c,
            self.n, self.k, self.v_max, self.a_min, self.f_max_n, self.root_tol_n,
        )

    def se_force(self, l_se_m: float) -> float:
        return se_force(l_se_m, self.l_slack_m, self.k_se)

    def se_length(self, force_n: float) -> float:
        return se_length(force_n, self.l_slack_m, self.k_se)

    def force_length(self, l_ce_m: float) -> float:
        return force_length(l_ce_m, self.l_opt_m, self.inv_width_l_opt, self.fl_c)

    def force_velocity(self, v: float) -> float:
        return force_velocity(v, self.n, self.k, self.v_max)

    def force_velocity_slope(self, v: float) -> float:
        return force_velocity_slope(v, self.n, self.k, self.v_max)

    def inverse_force_velocity(self, f_v: float) -> float:
        return inverse_force_velocity(f_v, self.n, self.k, self.v_max)

    def ce_velocity(self, l_ce_m: float, l_mtc_m: float, activation: float) -> float:
        return ce_velocity(l_ce_m, l_mtc_m, activation, self.l_slack_m, self.k_se, self.l_opt_m,
                           self.inv_width_l_opt, self.fl_c, self.n, self.k, self.v_max,
                           self.a_min, self.f_max_n)

    def activation_rate(self, activation: float, stim: float) -> float:
        return activation_rate(activation, stim, self.tau_act_s)

    def step(self, l_ce_m: float, activation: float, l_mtc_next_m: float, stim: float
             ) -> tuple[float, float]:
        return step(l_ce_m, activation, l_mtc_next_m, stim, self.tau_decay,
                    *self.contract_constants)

    def activate(self, activation: float, stim: float) -> float:
        return activate(activation, stim, self.tau_decay)

    def contract(self, l_ce_m: float, a_next: float, l_mtc_next_m: float) -> float:
        return contract(l_ce_m, a_next, l_mtc_next_m, *self.contract_constants)

    def _residual(self, v: float, l_ce_m: float, l_mtc_next_m: float, a_eff: float) -> float:
        return residual(v, l_ce_m, l_mtc_next_m, a_eff, *self.contract_constants[:9])
