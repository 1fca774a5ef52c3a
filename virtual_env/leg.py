"""The virtual leg: two massless segments, a point mass, one knee extensor (docs/design/model.md
§2).

y = 2 L_s sin(θ/2),  l_mtc = l_ref − r (θ − θ_ref),  stance ÿ = r F / (m L_s cos(θ/2)) − g.

The arithmetic is in the module's functions, over plain floats, so that the compiled engine
(:mod:`hilctl.offline.sweep_engine`) runs this very code; :class:`Leg` holds the constants of one
parameter set and passes them in.

:func:`leg_step` is one ode5 step of (y, ẏ) with the muscle force held over the tick (the rig's
sample-and-hold). It is :class:`~hilctl.virtual_env.ode5.DormandPrince5` unrolled for this two-state
system — the same operations in the same order, so the result is bit-identical to
``DormandPrince5.step(leg.rhs(force_n, stance), ...)`` (tested) at a fraction of the cost.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

from hilctl.virtual_env.ode5 import DormandPrince5
from hilctl.virtual_env.params import ModelParams

_A = DormandPrince5.A
_A21 = _A[1][0]
_A31, _A32 = _A[2]
_A41, _A42, _A43 = _A[3]
_A51, _A52, _A53, _A54 = _A[4]
_A61, _A62, _A63, _A64, _A65 = _A[5]
_B1, _B2, _B3, _B4, _B5, _B6 = DormandPrince5.B
assert _B2 == 0.0  # the unrolled step drops the zero weight


# -- the leg's arithmetic: y the height, l_at_theta0 = l_ref + r θ_ref, half_inv_ls = 1/(2 L_s) --

def mtc_length(y: float, l_at_theta0: float, r: float, half_inv_ls: float) -> float:
    """l_mtc(y) = l_ref − r (θ − θ_ref), θ = 2 asin(y / 2L_s): flexing the knee (θ falls, π for
    a straight leg) lengthens the extensor."""
    return l_at_theta0 - r * 2.0 * math.asin(y * half_inv_ls)


def leg_force(force: float, y: float, r: float, l_s: float, half_inv_ls: float) -> float:
    """F_leg = r F_m / (L_s cos(θ/2)), the ground force the muscle produces (virtual work)."""
    q = y * half_inv_ls
    return r * force / (l_s * math.sqrt(1.0 - q * q))


def stance_acceleration(force: float, y: float, r_over_m_ls: float, g: float, half_inv_ls: float
                        ) -> float:
    """ÿ = r F / (m L_s cos(θ/2)) − g, cos(θ/2) = √(1 − (y/2L_s)²)."""
    q = y * half_inv_ls
    return r_over_m_ls * force / math.sqrt(1.0 - q * q) - g


def leg_step(y: float, v: float, force: float, stance: bool, h: float, r_over_m_ls: float,
             g: float, half_inv_ls: float) -> tuple[float, float]:
    """One ode5 step of (y, ẏ) over h, the force held; stance, or ballistic flight.

    The six stage accelerations are :func:`stance_acceleration` written out, the same operations
    in the same order: in the interpreter six calls a step would cost more than their arithmetic.
    """
    if not stance:
        return ballistic_step(y, v, -g, h)
    c = r_over_m_ls * force
    s = half_inv_ls
    k1y = v
    q = y * s
    k1v = c / math.sqrt(1.0 - q * q) - g
    y2 = y + h * (_A21 * k1y)
    k2y = v + h * (_A21 * k1v)
    q = y2 * s
    k2v = c / math.sqrt(1.0 - q * q) - g
    y3 = y + h * (_A31 * k1y + _A32 * k2y)
    k3y = v + h * (_A31 * k1v + _A32 * k2v)
    q = y3 * s
    k3v = c / math.sqrt(1.0 - q * q) - g
    y4 = y + h * (_A41 * k1y + _A42 * k2y + _A43 * k3y)
    k4y = v + h * (_A41 * k1v + _A42 * k2v + _A43 * k3v)
    q = y4 * s
    k4v = c / math.sqrt(1.0 - q * q) - g
    y5 = y + h * (_A51 * k1y + _A52 * k2y + _A53 * k3y + _A54 * k4y)
    k5y = v + h * (_A51 * k1v + _A52 * k2v + _A53 * k3v + _A54 * k4v)
    q = y5 * s
    k5v = c / math.sqrt(1.0 - q * q) - g
    y6 = y + h * (_A61 * k1y + _A62 * k2y + _A63 * k3y + _A64 * k4y + _A65 * k5y)
    k6y = v + h * (_A61 * k1v + _A62 * k2v + _A63 * k3v + _A64 * k4v + _A65 * k5v)
    q = y6 * s
    k6v = c / math.sqrt(1.0 - q * q) - g
    return (
        y + h * (_B1 * k1y + _B3 * k3y + _B4 * k4y + _B5 * k5y + _B6 * k6y),
        v + h * (_B1 * k1v + _B3 * k3v + _B4 * k4v + _B5 * k5v + _B6 * k6v),
    )


def ballistic_step(y: float, v: float, acc: float, h: float) -> tuple[float, float]:
    """ode5 with a constant acceleration (stage 2 carries only the zero weight b2)."""
    k3y = v + h * (_A31 * acc + _A32 * acc)
    k4y = v + h * (_A41 * acc + _A42 * acc + _A43 * acc)
    k5y = v + h * (_A51 * acc + _A52 * acc + _A53 * acc + _A54 * acc)
    k6y = v + h * (_A61 * acc + _A62 * acc + _A63 * acc + _A64 * acc + _A65 * acc)
    return (
        y + h * (_B1 * v + _B3 * k3y + _B4 * k4y + _B5 * k5y + _B6 * k6y),
        v + h * (_B1 * acc + _B3 * acc + _B4 * acc + _B5 * acc + _B6 * acc),
    )


class Leg:
    """Geometry and dynamics of the virtual leg, constants fixed at construction; each method is
    the module function of the same name with them."""

    __slots__ = ("g", "half_inv_ls", "l_at_theta0", "l_s", "r", "r_over_m_ls", "two_ls", "y_max")

    def __init__(self, params: ModelParams) -> None:
        p = params
        self.r = p.moment_arm_m
        self.l_s = p.segment_length_m
        self.two_ls = 2.0 * p.segment_length_m
        self.half_inv_ls = 1.0 / self.two_ls
        self.l_at_theta0 = p.l_ref + p.moment_arm_m * math.radians(p.theta_ref_deg)
        self.r_over_m_ls = p.moment_arm_m / (p.mass_kg * p.segment_length_m)
        self.g = p.g_m_per_s2
        self.y_max = self.two_ls

    def mtc_length(self, y_m: float) -> float:
        return mtc_length(y_m, self.l_at_theta0, self.r, self.half_inv_ls)

    def leg_force(self, force_n: float, y_m: float) -> float:
        return leg_force(force_n, y_m, self.r, self.l_s, self.half_inv_ls)

    def stance_acceleration(self, force_n: float, y_m: float) -> float:
        return stance_acceleration(force_n, y_m, self.r_over_m_ls, self.g, self.half_inv_ls)

    def rhs(self, force_n: float, stance: bool) -> Callable[[float, Sequence[float]], list[float]]:
        """d(y, ẏ)/dt with the force held, for the generic integrator."""
        if stance:
            return lambda t, x: [x[1], self.stance_acceleration(force_n, x[0])]
        return lambda t, x: [x[1], -self.g]

    def step(self, y: float, v: float, force_n: float, stance: bool, h: float
             ) -> tuple[float, float]:
        return leg_step(y, v, force_n, stance, h, self.r_over_m_ls, self.g, self.half_inv_ls)
