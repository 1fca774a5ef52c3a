"""The Hill-type muscle–tendon complex of docs/design/model.md §3, and its unconditionally stable
tick step.

A contractile element (CE: activation × force–length × force–velocity) in series with a
quadratic series elastic element (SE). The CE–SE pair is stiff at the frog's scale — an explicit
step at 0.5 ms goes non-finite in the first stance (docs/design/model.md §7) — so the per-tick step
is
implicit: exact exponential activation, backward-Euler CE, its velocity found by Illinois regula
falsi on a bracket that always contains exactly one root.

Signs: force positive in tension, CE velocity positive when the fibre lengthens.
"""

from __future__ import annotations

import math

from hilctl.virtual_env.params import ModelParams

#: Eccentric slope constant of the thesis's eq 2.4.
_ECC_SLOPE = 7.56
_ROOT_TOL_REL = 1e-12
_MAX_ITER = 200


class HillMuscle:
    """Force laws and the per-tick step of one muscle, with constants fixed at construction."""

    __slots__ = (
        "a_min",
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

    # -- force laws ------------------------------------------------------------------------------

    def se_force(self, l_se_m: float) -> float:
        """F_se = F_max (ε/ε_ref)² when stretched, 0 when slack (eq 2.1)."""
        eps = (l_se_m - self.l_slack_m) / self.l_slack_m
        return self.k_se * eps * eps if eps > 0.0 else 0.0

    def se_length(self, force_n: float) -> float:
        """Inverse of :meth:`se_force` when stretched: l_se = l_slack (1 + ε_ref √(F/F_max))."""
        return self.l_slack_m * (1.0 + math.sqrt(max(force_n, 0.0) / self.k_se))

    def force_length(self, l_ce_m: float) -> float:
        """f_l = exp(c |(l_ce − l_opt)/(l_opt w)|³) (eq 2.5)."""
        x = abs(l_ce_m - self.l_opt_m) * self.inv_width_l_opt
        return math.exp(self.fl_c * x * x * x)

    def force_velocity(self, v: float) -> float:
        """f_v: Hill's hyperbola when shortening (eq 2.3), Geyer's eccentric branch (eq 2.4)."""
        v_max = self.v_max
        if v < 0.0:
            return (v_max + v) / (v_max - self.k * v)
        return self.n + (self.n - 1.0) * (v - v_max) / (_ECC_SLOPE * self.k * v + v_max)

    def force_velocity_slope(self, v: float) -> float:
        """df_v/dv, the fibre's damping per unit of A·F_max·f_l (the implicit coupling's c)."""
        v_max = self.v_max
        if v < 0.0:
            return v_max * (1.0 + self.k) / (v_max - self.k * v) ** 2
        return ((self.n - 1.0) * v_max * (1.0 + _ECC_SLOPE * self.k)
                / (_ECC_SLOPE * self.k * v + v_max) ** 2)

    def inverse_force_velocity(self, f_v: float) -> float:
        """v such that f_v(v) = f_v; defined on [0, the eccentric asymptote)."""
        v_max = self.v_max
        if f_v < 1.0:
            return v_max * (f_v - 1.0) / (1.0 + self.k * f_v)
        return v_max * (f_v - 1.0) / ((self.n - 1.0) + _ECC_SLOPE * self.k * (self.n - f_v))

    def ce_velocity(self, l_ce_m: float, l_mtc_m: float, activation: float) -> float:
        """The explicit CE velocity v = f_v⁻¹(F_se / (max(A, A_min) F_max f_l)).

        The ratio is clipped to [0, N] as public Geyer-model code does, so the reference
        integration stays finite when the SE is pulled harder than the CE can hold.
        """
        f_se = self.se_force(l_mtc_m - l_ce_m)
        ratio = f_se / (max(activation, self.a_min) * self.f_max_n * self.force_length(l_ce_m))
        return self.inverse_force_velocity(min(ratio, self.n))

    def activation_rate(self, activation: float, stim: float) -> float:
        """τ dA/dt = stim − A (App. B)."""
        return (stim - activation) / self.tau_act_s

    # -- the per-tick step ------------------------------------------------------------------------

    def step(self, l_ce_m: float, activation: float, l_mtc_next_m: float, stim: float
             ) -> tuple[float, float]:
        """Advance (l_ce, A) one tick with ``stim`` held, the MTC ending at ``l_mtc_next_m``."""
        a_next = self.activate(activation, stim)
        return self.contract(l_ce_m, a_next, l_mtc_next_m), a_next

    def activate(self, activation: float, stim: float) -> float:
        """Exact first-order activation over one tick: A⁺ = stim + (A − stim) e^(−dt/τ)."""
        return stim + (activation - stim) * self.tau_decay

    def contract(self, l_ce_m: float, a_next: float, l_mtc_next_m: float) -> float:
        """Backward-Euler CE length at the end of the tick, the MTC ending at ``l_mtc_next_m``.

        g(v) = F_se(l_mtc⁺ − l_ce − dt v) − max(A⁺, A_min) F_max f_l(l_ce + dt v) f_v(v) = 0.
        g(−v_max) ≥ 0 (no CE force at maximal shortening) and g ≤ 0 once the SE goes slack, at
        v_hi = (l_mtc⁺ − l_ce − l_slack)/dt, so the root is bracketed; it is unique because the
        SE term falls and the CE term rises with v.
        """
        dt = self.dt_s
        lo = -self.v_max
        hi = (l_mtc_next_m - l_ce_m - self.l_slack_m) / dt
        if hi <= lo:  # the tendon stays slack even at maximal shortening: the CE runs unloaded
            return l_ce_m + dt * lo
        a_eff = max(a_next, self.a_min) * self.f_max_n
        g_lo = self._residual(lo, l_ce_m, l_mtc_next_m, a_eff)
        g_hi = self._residual(hi, l_ce_m, l_mtc_next_m, a_eff)
        return l_ce_m + dt * _illinois(self, lo, hi, g_lo, g_hi, l_ce_m, l_mtc_next_m, a_eff)

    def _residual(self, v: float, l_ce_m: float, l_mtc_next_m: float, a_eff: float) -> float:
        l_ce_next = l_ce_m + self.dt_s * v
        return self.se_force(l_mtc_next_m - l_ce_next) - (
            a_eff * self.force_length(l_ce_next) * self.force_velocity(v)
        )


def _illinois(m: HillMuscle, lo: float, hi: float, g_lo: float, g_hi: float,
              l_ce_m: float, l_mtc_next_m: float, a_eff: float) -> float:
    """Illinois regula falsi for the root of ``m._residual`` in [lo, hi], g(lo) ≥ 0 ≥ g(hi)."""
    tol = m.root_tol_n
    if g_lo <= tol:
        return lo
    if -g_hi <= tol:
        return hi
    side = 0
    for _ in range(_MAX_ITER):
        v = (lo * g_hi - hi * g_lo) / (g_hi - g_lo)
        g = m._residual(v, l_ce_m, l_mtc_next_m, a_eff)
        if abs(g) <= tol or not lo < v < hi:
            return v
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
    return v
