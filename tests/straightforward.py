"""A direct transcription of docs/design/model.md §6, kept as the oracle for the fast tick.

Generic ode5 over a closure, a deque for the delay line, everything recomputed from the
parameters every tick: slow and obvious. ``hilctl.virtual_env.simulation.simulate`` must give
exactly the same numbers (tests/test_tick_equivalence.py), and bench/bench_model.py times both.
"""

from __future__ import annotations

import math
from collections import deque

from hilctl.virtual_env.controller import Phase
from hilctl.virtual_env.muscle import HillMuscle
from hilctl.virtual_env.ode5 import DormandPrince5
from hilctl.virtual_env.params import Trial


def simulate_straightforward(trial: Trial) -> list[tuple]:
    """Rows of (tick, phase, y, ẏ, force, l_mtc, l_ce, A, stim), one per tick."""
    p = trial.params
    muscle = HillMuscle(p)
    half_inv_ls = 1.0 / (2.0 * p.segment_length_m)
    l_at_theta0 = p.l_ref + p.moment_arm_m * math.radians(p.theta_ref_deg)

    def l_mtc_of(y):
        return l_at_theta0 - p.moment_arm_m * 2.0 * math.asin(y * half_inv_ls)

    def leg_rhs(force, stance):
        r_over_m_ls = p.moment_arm_m / (p.mass_kg * p.segment_length_m)

        def f(t, x):
            if not stance:
                return [x[1], -p.g_m_per_s2]
            q = x[0] * half_inv_ls
            return [x[1], r_over_m_ls * force / math.sqrt(1.0 - q * q) - p.g_m_per_s2]
        return f

    y, ydot, phase = trial.initial_height_m, 0.0, Phase.FLIGHT
    l_frozen = l_mtc_of(p.landing_height_m)
    l_plant = l_frozen
    l_ce, act = l_frozen - p.l_slack_m, 0.0
    delay = deque([0.0] * p.delay_ticks)
    ext_left, saved_ydot = 0, 0.0
    rows = []
    for k in range(trial.ticks):
        force = muscle.se_force(l_plant - l_ce)
        if phase == Phase.FLIGHT and y <= p.landing_height_m and ydot < 0:
            if p.ext_ticks > 0:
                phase, ext_left, saved_ydot, ydot = Phase.EXT_FLIGHT, p.ext_ticks, ydot, 0.0
            else:
                phase = Phase.STANCE
        if phase == Phase.EXT_FLIGHT and ext_left == 0:
            phase, ydot = Phase.STANCE, saved_ydot
        if phase == Phase.STANCE and y >= p.landing_height_m and ydot > 0:
            phase, l_frozen = Phase.FLIGHT, l_mtc_of(y)
        if not (y >= p.collapse_height_m and math.isfinite(ydot)):
            phase = Phase.COLLAPSED
        l_mtc = l_mtc_of(y) if phase == Phase.STANCE else l_frozen
        if delay:
            delay.append(force)
            f_del = delay.popleft()
        else:
            f_del = force
        stim = 0.0
        if phase == Phase.STANCE:
            stim = min(max(p.offset + p.gain / p.f_max_n * f_del, 0.0), 1.0)
        rows.append((k, int(phase), y, ydot, force, l_mtc, l_ce, act, stim))
        if phase == Phase.COLLAPSED:
            break
        if phase in (Phase.STANCE, Phase.FLIGHT):
            y, ydot = DormandPrince5.step(leg_rhs(force, phase == Phase.STANCE), k * p.dt_s,
                                          [y, ydot], p.dt_s)
        else:
            ext_left -= 1
        l_plant = l_mtc_of(y) if phase == Phase.STANCE else l_frozen
        l_ce, act = muscle.step(l_ce, act, l_plant, stim)
    return rows
