"""Fixed-step explicit Runge–Kutta integration, with the ode5 (Dormand–Prince) tableau.

Simulink's ``ode5`` solver is Dormand–Prince with the 5th-order weights, six stages and no error
estimate (docs/design/model.md §7). It is written here the way ``scipy.integrate._ivp.rk`` writes
its methods:
the Butcher tableau as class constants and one short step. State vectors are plain sequences of
floats: for the handful of states of the hopper, Python floats are several times faster than
numpy arrays (docs/design/architecture.md's measurements).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

Rhs = Callable[[float, Sequence[float]], Sequence[float]]


class ExplicitRungeKutta:
    """x_{n+1} = x_n + h Σ b_i k_i,  k_i = f(t_n + c_i h, x_n + h Σ_j a_ij k_j)."""

    A: tuple[tuple[float, ...], ...] = ()
    B: tuple[float, ...] = ()
    C: tuple[float, ...] = ()
    order: int = 0

    @classmethod
    def step(cls, fun: Rhs, t: float, x: Sequence[float], h: float) -> list[float]:
        """One step of size ``h`` from (t, x)."""
        n = len(x)
        k: list[Sequence[float]] = []
        for a_row, c in zip(cls.A, cls.C, strict=True):
            xi = [x[m] + h * sum(a * kj[m] for a, kj in zip(a_row, k, strict=False))
                  for m in range(n)]
            k.append(fun(t + c * h, xi))
        return [x[m] + h * sum(b * kj[m] for b, kj in zip(cls.B, k, strict=True))
                for m in range(n)]


class DormandPrince5(ExplicitRungeKutta):
    """ode5: the Dormand–Prince pair's 5th-order solution, used at a fixed step."""

    order = 5
    C = (0.0, 1 / 5, 3 / 10, 4 / 5, 8 / 9, 1.0)
    A = (
        (),
        (1 / 5,),
        (3 / 40, 9 / 40),
        (44 / 45, -56 / 15, 32 / 9),
        (19372 / 6561, -25360 / 2187, 64448 / 6561, -212 / 729),
        (9017 / 3168, -355 / 33, 46732 / 5247, 49 / 176, -5103 / 18656),
    )
    B = (35 / 384, 0.0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84)
