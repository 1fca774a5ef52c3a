"""A simulated frog nerve–muscle preparation: stimulus pulses in, tendon force out.

The software muscle of the hopper model takes a continuous stimulation u and a first-order
activation (τ dA/dt = u − A). A real preparation takes *pulses* on its nerve, and responds as a
frog muscle does: a twitch that peaks 25–45 ms after its pulse, summation and fusion as the rate
rises (unfused at 30 pps, fused at 100–120 pps), recruitment of more motor units as the pulse
charge rises, and fatigue that builds with use and recovers with rest. This module is that
preparation, as pure model code (no I/O, no clock): the simulated rig's plant advances it, and
``hilctl simulate --calibration`` runs the hopper model with a fitted copy of it.

Excitation–contraction coupling — the two-step pulse-driven model of Ding, Binder-Macleod &
Wexler (J Appl Physiol 85:2176–2189, 1998). Each pulse i at t_i releases calcium R_i into a
critically damped two-stage store, so that between pulses

    dE/dt = −E/τ_c,   E ← E + R_i at each pulse,   R_i = 1 + (R_0 − 1) exp(−(t_i − t_{i−1})/τ_c)
    dC/dt = (E − C)/τ_c                            (C_N of Ding et al.: Σ R_i (t−t_i)/τ_c e^…)
    x     = C/(K_m + C)
    da/dt = x/(τ_1 + τ_2) − a/(τ_1 + τ_2 x)        (their dF/dt, with A = F/(τ_1 + τ_2))

``a`` is the fraction of the muscle's maximal force the recruited units develop: with the force
scale A of Ding et al. set to 1/(τ_1 + τ_2), a fused train (x → 1) gives a → 1, so ``a`` is an
activation the Hill mechanics can take. R_0 > 1 is their facilitation of closely spaced pulses.
Both stages are advanced exactly between pulses (E and C in closed form, a by the exponential of
its linear equation with x held over the sub-step), so the step is stable at any rate.

Recruitment — the fraction ρ of motor units a pulse excites is a sigmoid of its charge
q = amplitude·width (Durfee & MacLean, "Methods for estimating isometric recruitment curves of
electrically stimulated muscle", IEEE TBME 36:654, 1989, for the shape), rescaled so that a pulse
of no charge recruits nothing. Newly recruited (or dropped) units take up (or lose) their force
over τ_c, the time their calcium transient takes to build.

Fatigue — after Ding, Wexler & Binder-Macleod (J Appl Physiol 89:1322–1332, 2000): force capacity
falls in proportion to the force produced and recovers exponentially with rest; the relaxation
time τ_1 lengthens with it. Two components, a fast one (recovers in about a minute: within a
trial) and a slow one (recovers over tens of minutes: across a session), because a frog
preparation allows only a few trials about five minutes apart (Wongviriyawong 2007, sec. 3.4).
Potentiation is not modelled.

Mechanics — the Hill-type contractile element of the hopper model (force–length, force–velocity)
with activation ρ·a·capacity, in series with its quadratic tendon, advanced by the same
unconditionally stable backward-Euler step (:class:`hilctl.virtual_env.muscle.HillMuscle`).

A seed draws a preparation within physiological ranges (:func:`draw_preparation`),
deterministically: the same seed, the same frog.
"""

from __future__ import annotations

import math
import random

from pydantic import BaseModel, ConfigDict, Field

from hilctl.virtual_env.muscle import (
    HillMuscle,
    contract,
    force_length,
    force_velocity,
    se_force,
)
from hilctl.virtual_env.params import ModelParams, with_overrides

#: The calibration protocol's pulse width; recruitment thresholds are quoted at it.
REFERENCE_PULSE_WIDTH_S = 0.2e-3


class PreparationParams(BaseModel):
    """One preparation: its excitation–contraction coupling, recruitment, fatigue and size."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    # size (the Hill mechanics take the rest of their constants from ModelParams)
    f_max_n: float = Field(1.5, gt=0.0, le=100.0, description="isometric maximum force")
    # excitation–contraction coupling (Ding et al. 1998)
    latency_s: float = Field(0.010, ge=0.0, le=0.05, description="nerve conduction, "
                                                                 "transmission and excitation")
    tau_c_s: float = Field(0.0045, gt=0.0, le=0.2, description="calcium-stage time constant")
    r0: float = Field(1.5, ge=1.0, le=5.0, description="facilitation of a pulse that follows "
                                                       "at once (R_0)")
    k_m: float = Field(0.05, gt=0.0, le=10.0, description="calcium level of half force (K_m)")
    tau_1_s: float = Field(0.010, gt=0.0, le=1.0, description="force relaxation time, "
                                                              "unbound (τ_1)")
    tau_2_s: float = Field(0.010, ge=0.0, le=1.0, description="added relaxation time when "
                                                              "bound (τ_2)")
    # recruitment, at the reference pulse width (0.2 ms)
    recruit_half_v: float = Field(3.6, gt=0.0, le=100.0, description="amplitude recruiting "
                                                                     "half the units at 0.2 ms")
    recruit_slope_v: float = Field(0.5, gt=0.0, le=50.0, description="sigmoid's width at 0.2 ms")
    # fatigue (Ding et al. 2000): capacity lost per second at full force, and recovery
    fatigue_fast_per_s: float = Field(0.004, ge=0.0, le=1.0, description="fast capacity loss "
                                                                         "per s at full force")
    recovery_fast_s: float = Field(60.0, gt=0.0, le=1e5, description="fast recovery time")
    fatigue_slow_per_s: float = Field(0.02, ge=0.0, le=1.0, description="slow capacity loss "
                                                                        "per s at full force")
    recovery_slow_s: float = Field(1800.0, gt=0.0, le=1e6, description="slow recovery time")
    fatigue_slowing: float = Field(0.5, ge=0.0, le=10.0, description="τ_1 lengthening per unit "
                                                                    "of capacity lost")

    def muscle_params(self, base: ModelParams | None = None) -> ModelParams:
        """The Hill mechanics of this preparation: ``base`` with its maximal force."""
        return with_overrides(base or ModelParams(), f_max_n=self.f_max_n)

    def recruited(self, amplitude_v: float, width_s: float) -> float:
        """Fraction of motor units a pulse recruits: a sigmoid of its charge, 0 at no charge.

        The charge is scaled to the reference width, so ``recruit_half_v`` is the amplitude
        that recruits half at 0.2 ms and half the amplitude at 0.4 ms."""
        if amplitude_v <= 0.0 or width_s <= 0.0:
            return 0.0
        v_eq = amplitude_v * width_s / REFERENCE_PULSE_WIDTH_S
        s0 = _sigmoid(-self.recruit_half_v / self.recruit_slope_v)
        s = _sigmoid((v_eq - self.recruit_half_v) / self.recruit_slope_v)
        return (s - s0) / (1.0 - s0)


#: The physiological ranges a seed draws from, as (low, high) of a uniform draw.
DRAW_RANGES: dict[str, tuple[float, float]] = {
    "f_max_n": (1.2, 1.8),
    "latency_s": (0.008, 0.012),
    "tau_c_s": (0.004, 0.0055),
    "r0": (1.3, 1.7),
    "k_m": (0.035, 0.06),
    "tau_1_s": (0.008, 0.012),
    "tau_2_s": (0.005, 0.015),
    "recruit_half_v": (3.2, 4.2),
    "recruit_slope_v": (0.4, 0.55),
    "fatigue_fast_per_s": (0.003, 0.005),
    "fatigue_slow_per_s": (0.018, 0.022),
}


def draw_preparation(seed: int) -> PreparationParams:
    """A preparation drawn within :data:`DRAW_RANGES`; seed 0 is the default preparation."""
    if seed == 0:
        return PreparationParams()
    rng = random.Random(f"preparation:{seed}")
    return PreparationParams(**{name: rng.uniform(lo, hi)
                                for name, (lo, hi) in DRAW_RANGES.items()})


def _sigmoid(z: float) -> float:
    return 1.0 / (1.0 + math.exp(-z))


class Preparation:
    """State of one preparation, advanced in sub-steps of a fixed length ``dt_s``.

    ``pulse()`` delivers a pulse at the start of the next sub-step; ``advance(l_mtc)`` moves the
    state to the end of that sub-step with the muscle–tendon length ending at ``l_mtc`` (the rig's
    VCM holds it) and returns the tendon force. ``advance_fibre(l_ce, v)`` is the thesis's split,
    where the VCM moves the fibre itself and the tendon is software: it returns the fibre's force.
    ``rest(duration_s)`` lets time pass with no pulse and the length held, in closed form for the
    fatigue (the fibre's own dynamics settle within a second).
    """

    __slots__ = (
        "_fast_decay",
        "_h_over_tau_c",
        "_pending",
        "_slow_decay",
        "_tau_c_decay",
        "a",
        "activation",
        "c",
        "e",
        "excite_constants",
        "fatigue_fast",
        "fatigue_slow",
        "force_n",
        "l_ce_m",
        "last_pulse_s",
        "muscle",
        "params",
        "recruited",
        "recruited_target",
        "time_s",
    )

    def __init__(self, params: PreparationParams, dt_s: float, l_ce_m: float,
                 base: ModelParams | None = None) -> None:
        self.params = params
        self.muscle = HillMuscle(with_overrides(params.muscle_params(base), dt_s=dt_s))
        self._tau_c_decay = math.exp(-dt_s / params.tau_c_s)
        self._h_over_tau_c = dt_s / params.tau_c_s
        self._fast_decay = math.exp(-dt_s / params.recovery_fast_s)
        self._slow_decay = math.exp(-dt_s / params.recovery_slow_s)
        #: What :func:`excite` takes after its state, in its order.
        self.excite_constants = (
            self.muscle.dt_s, self._tau_c_decay, self._h_over_tau_c, self._fast_decay,
            self._slow_decay, params.k_m, params.tau_1_s, params.tau_2_s, params.fatigue_slowing,
            params.fatigue_fast_per_s, params.recovery_fast_s, params.fatigue_slow_per_s,
            params.recovery_slow_s)
        self.e = self.c = self.a = 0.0
        self.recruited = self.recruited_target = 0.0
        self.fatigue_fast = self.fatigue_slow = 0.0
        self.activation = 0.0  # over the last sub-step
        self.last_pulse_s = -math.inf
        self.time_s = 0.0
        self.l_ce_m = l_ce_m
        self.force_n = 0.0
        #: (time the pulse's action potential reaches the fibres, its recruited fraction)
        self._pending: list[tuple[float, float]] = []

    @property
    def dt_s(self) -> float:
        return self.muscle.dt_s

    @property
    def capacity(self) -> float:
        """Force capacity left, 1 when fresh (fatigue lowers it)."""
        return max(0.0, 1.0 - self.fatigue_fast - self.fatigue_slow)

    def pulse(self, amplitude_v: float, width_s: float) -> None:
        """A nerve pulse now; the fibres are excited ``latency_s`` later."""
        self._pending.append((self.time_s + self.params.latency_s,
                              self.params.recruited(amplitude_v, width_s)))

    def advance(self, l_mtc_m: float) -> float:
        """One sub-step, tendon on the rig: the MTC ends at ``l_mtc_m``; the tendon's force."""
        self.deliver_pulses()
        (self.l_ce_m, self.force_n, self.e, self.c, self.a, self.recruited, self.fatigue_fast,
         self.fatigue_slow, self.activation) = mtc_step(
            l_mtc_m, self.l_ce_m, *self.excite_state(), self.excite_constants,
            self.muscle.contract_constants)
        self.time_s += self.muscle.dt_s
        return self.force_n

    def advance_fibre(self, l_ce_m: float, v_m_per_s: float) -> float:
        """One sub-step, tendon in software: the fibre at ``l_ce_m`` moving at ``v``; its force."""
        self.deliver_pulses()
        (self.l_ce_m, self.force_n, self.e, self.c, self.a, self.recruited, self.fatigue_fast,
         self.fatigue_slow, self.activation) = fibre_step(
            l_ce_m, v_m_per_s, *self.excite_state(), self.excite_constants,
            self.muscle.contract_constants)
        self.time_s += self.muscle.dt_s
        return self.force_n

    def rest(self, duration_s: float) -> None:
        """Let ``duration_s`` pass unstimulated: the force decays, the fatigue recovers."""
        p = self.params
        self.e = self.c = self.a = 0.0
        self.fatigue_fast *= math.exp(-duration_s / p.recovery_fast_s)
        self.fatigue_slow *= math.exp(-duration_s / p.recovery_slow_s)
        self.time_s += duration_s

    def deliver_pulses(self) -> None:
        """The pulses whose action potentials reach the fibres in this sub-step: each releases
        its calcium and sets the recruited fraction (the sub-step's arithmetic is
        :func:`excite`'s)."""
        pending = self._pending
        if not pending:
            return
        p = self.params
        h = self.muscle.dt_s
        while pending and pending[0][0] <= self.time_s + 0.5 * h:
            _, fraction = pending.pop(0)
            interval = self.time_s - self.last_pulse_s
            self.e += 1.0 + (p.r0 - 1.0) * math.exp(-interval / p.tau_c_s)
            self.recruited_target = fraction
            self.last_pulse_s = self.time_s

    def pulse_free_substeps(self, n: int) -> int:
        """How many of the next ``n`` sub-steps can run before one a pending pulse arrives in
        (at least 1: this sub-step's pulses are delivered)."""
        pending = self._pending
        if not pending:
            return n
        due, h, t = pending[0][0], self.muscle.dt_s, self.time_s
        for m in range(1, n):
            t += h
            if due <= t + 0.5 * h:  # deliver_pulses' test at the m-th sub-step from now
                return m
        return n

    def excite_state(self) -> tuple[float, float, float, float, float, float, float]:
        """:func:`excite`'s state arguments, in its order."""
        return (self.e, self.c, self.a, self.recruited, self.recruited_target, self.fatigue_fast,
                self.fatigue_slow)


def excite(e: float, c: float, a: float, recruited: float, recruited_target: float,
           fatigue_fast: float, fatigue_slow: float, h: float, tau_c_decay: float,
           h_over_tau_c: float, fast_decay: float, slow_decay: float, k_m: float,
           tau_1_s: float, tau_2_s: float, fatigue_slowing: float, fatigue_fast_per_s: float,
           recovery_fast_s: float, fatigue_slow_per_s: float, recovery_slow_s: float
           ) -> tuple[float, float, float, float, float, float, float]:
    """Advance the calcium, force and fatigue states one sub-step of ``h`` (the pulses already
    delivered): (E, C, a, recruited, fast fatigue, slow fatigue, the activation over it). The
    constants after ``fatigue_slow`` are :attr:`Preparation.excite_constants`."""
    # E(t) = E₀ e^(−t/τ_c) feeding dC/dt = (E − C)/τ_c: C(t) = (C₀ + E₀ t/τ_c) e^(−t/τ_c)
    c = (c + e * h_over_tau_c) * tau_c_decay
    e *= tau_c_decay
    recruited = recruited_target + (recruited - recruited_target) * tau_c_decay
    x = c / (k_m + c)
    lost = fatigue_fast + fatigue_slow
    tau_1 = tau_1_s * (1.0 + fatigue_slowing * lost)
    tau_f = tau_1 + tau_2_s * x
    a_ss = x * tau_f / (tau_1 + tau_2_s)  # 1 when fused (x → 1), fatigued or not
    a = a_ss + (a - a_ss) * math.exp(-h / tau_f)
    # what the Hill element takes: recruited fraction × developed force × capacity
    act = recruited * a * max(0.0, 1.0 - fatigue_fast - fatigue_slow)
    # dD/dt = α·act − D/τ_rec, act held over the sub-step
    fatigue_fast = (fatigue_fast * fast_decay + fatigue_fast_per_s
                    * recovery_fast_s * act * (1.0 - fast_decay))
    fatigue_slow = (fatigue_slow * slow_decay + fatigue_slow_per_s
                    * recovery_slow_s * act * (1.0 - slow_decay))
    return e, c, a, recruited, fatigue_fast, fatigue_slow, act


def mtc_step(l_mtc: float, l_ce: float, e: float, c: float, a: float, recruited: float,
             recruited_target: float, fatigue_fast: float, fatigue_slow: float,
             excite_constants: tuple, contract_constants: tuple) -> tuple:
    """One sub-step with the tendon on the rig, the MTC ending at ``l_mtc``: (l_ce, the tendon's
    force, then :func:`excite`'s results)."""
    e, c, a, recruited, fatigue_fast, fatigue_slow, act = excite(
        e, c, a, recruited, recruited_target, fatigue_fast, fatigue_slow, *excite_constants)
    l_ce = contract(l_ce, act, l_mtc, *contract_constants)
    force = se_force(l_mtc - l_ce, contract_constants[1], contract_constants[2])
    return l_ce, force, e, c, a, recruited, fatigue_fast, fatigue_slow, act


def fibre_step(l_ce: float, v: float, e: float, c: float, a: float, recruited: float,
               recruited_target: float, fatigue_fast: float, fatigue_slow: float,
               excite_constants: tuple, contract_constants: tuple) -> tuple:
    """One sub-step with the tendon in software, the fibre at ``l_ce`` moving at ``v``: (l_ce,
    the fibre's force, then :func:`excite`'s results)."""
    e, c, a, recruited, fatigue_fast, fatigue_slow, act = excite(
        e, c, a, recruited, recruited_target, fatigue_fast, fatigue_slow, *excite_constants)
    _, _, _, l_opt, inv_w, fl_c, n, k, v_max, _, f_max, _ = contract_constants
    force = max(0.0, act * f_max * force_length(l_ce, l_opt, inv_w, fl_c)
                * force_velocity(v, n, k, v_max))
    return l_ce, force, e, c, a, recruited, fatigue_fast, fatigue_slow, act
