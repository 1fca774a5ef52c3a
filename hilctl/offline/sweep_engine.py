"""The compiled engine of offline trials: ``simulate``'s default scheme, bit for bit, fast.

The tick of :func:`hilctl.virtual_env.simulation.simulate` (controller, ode5 leg, backward-Euler
muscle with Illinois regula falsi) is transcribed here as one flat loop over plain floats, so that
numba can compile it. Every float operation is the one the model performs, in the same order, and
numba's ``math.exp``/``math.asin``/``math.sqrt`` are the C library's, exactly as CPython's, so a
trial's columns and events are bit for bit the ones ``simulate`` returns (tested). It runs
``hilctl simulate``, offline protocol trials and sweeps; the model stays the contract.

Why not numpy vectorised across cells: numpy's SIMD ``exp`` and ``arcsin`` differ from libm in
the last bit for 4.6 % and 8.4 % of arguments on this machine (measured on 10⁶ samples), which
would break bit-equality; and a tick needs ~300 small-array operations once the Illinois
iteration is counted, at ~0.8 µs each here, so ~250 µs per tick whatever the number of cells.

numba is a default dependency; where it cannot be installed (or with ``NUMBA_DISABLE_JIT=1``)
the same functions run interpreted: the same numbers, at about the speed of ``simulate``. The
kernel is compiled on first use and cached on disk (``cache=True``); nothing in the real-time
loop calls it, so no trial on the rig ever waits for a compile.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Sequence

import numpy as np

from hilctl.virtual_env.controller import Event, HopperController, Phase
from hilctl.virtual_env.metrics import trial_metrics
from hilctl.virtual_env.muscle import _ECC_SLOPE, _MAX_ITER, HillMuscle
from hilctl.virtual_env.ode5 import DormandPrince5
from hilctl.virtual_env.params import FlightMuscle, Trial
from hilctl.virtual_env.simulation import TrialSeries

try:
    import numba
except ImportError:  # a platform without numba wheels: run the same kernel interpreted
    numba = None  # type: ignore[assignment]  # mypy's idiom for an optional import

#: True when the kernel is compiled (numba installed and its JIT not disabled).
# numba.config sets DISABLE_JIT at import, from the environment: its types do not list it
COMPILED = numba is not None and not numba.config.DISABLE_JIT  # type: ignore[attr-defined]

_A = DormandPrince5.A
_A21 = _A[1][0]
_A31, _A32 = _A[2]
_A41, _A42, _A43 = _A[3]
_A51, _A52, _A53, _A54 = _A[4]
_A61, _A62, _A63, _A64, _A65 = _A[5]
_B1, _B2, _B3, _B4, _B5, _B6 = DormandPrince5.B

_FLIGHT = int(Phase.FLIGHT)
_STANCE = int(Phase.STANCE)
_EXT_FLIGHT = int(Phase.EXT_FLIGHT)
_COLLAPSED = int(Phase.COLLAPSED)
_NO_EVENT = int(Event.NONE)
_TOUCHDOWN = int(Event.TOUCHDOWN)
_STANCE_START = int(Event.STANCE_START)
_TAKEOFF = int(Event.TAKEOFF)
_COLLAPSE = int(Event.COLLAPSE)
_EVENT_NAMES = {int(e): e.name.lower() for e in Event if e != Event.NONE}
#: The float columns the kernel records, in its ``rec`` rows.
_FLOAT_COLUMNS = ("model_time_s", "y_m", "ydot_m_per_s", "force_n", "l_mtc_m", "l_ce_m",
                  "activation", "stim")
_RELAX, _RESET, _FREEZE = 0, 1, 2
_FLIGHT_MODES = {FlightMuscle.RELAX: _RELAX, FlightMuscle.RESET: _RESET,
                 FlightMuscle.FREEZE: _FREEZE}

#: Float constants of one cell, in the kernel's order; each is taken from the model's own objects.
_CONSTS = (
    "dt", "y_land", "collapse", "gain_per_n", "offset", "r", "half_inv_ls", "l_at_theta0",
    "r_over_m_ls", "g", "l_slack", "k_se", "l_opt", "inv_w", "fl_c", "n", "k", "v_max", "a_min",
    "f_max", "tau_decay", "tol", "y0", "l_mtc0",
)
#: Integer settings of one cell: ticks to run, delay-line length, extended-flight ticks, mode.
_INTS = ("ticks", "delay_ticks", "ext_ticks", "flight_mode")


def _se_force(l_se, l_slack, k_se):
    eps = (l_se - l_slack) / l_slack
    return k_se * eps * eps if eps > 0.0 else 0.0


def _residual(v, l_ce, l_mtc_next, a_eff, c):
    dt, l_slack, k_se, l_opt, inv_w, fl_c, n, k, v_max = (
        c[0], c[10], c[11], c[12], c[13], c[14], c[15], c[16], c[17])
    l_ce_next = l_ce + dt * v
    x = abs(l_ce_next - l_opt) * inv_w
    f_l = math.exp(fl_c * x * x * x)
    if v < 0.0:
        f_v = (v_max + v) / (v_max - k * v)
    else:
        f_v = n + (n - 1.0) * (v - v_max) / (_ECC_SLOPE * k * v + v_max)
    return _se_force(l_mtc_next - l_ce_next, l_slack, k_se) - (a_eff * f_l * f_v)


def _contract(l_ce, a_next, l_mtc_next, c):
    """HillMuscle.contract with its Illinois iteration, operation for operation."""
    dt, l_slack, v_max, a_min, f_max, tol = c[0], c[10], c[17], c[18], c[19], c[21]
    lo = -v_max
    hi = (l_mtc_next - l_ce - l_slack) / dt
    if hi <= lo:
        return l_ce + dt * lo
    a_eff = (a_min if a_min > a_next else a_next) * f_max
    g_lo = _residual(lo, l_ce, l_mtc_next, a_eff, c)
    g_hi = _residual(hi, l_ce, l_mtc_next, a_eff, c)
    if g_lo <= tol:
        return l_ce + dt * lo
    if -g_hi <= tol:
        return l_ce + dt * hi
    side = 0
    v = lo
    for _ in range(_MAX_ITER):
        v = (lo * g_hi - hi * g_lo) / (g_hi - g_lo)
        g = _residual(v, l_ce, l_mtc_next, a_eff, c)
        if abs(g) <= tol or not (lo < v and v < hi):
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


def _leg_step(y, v, force, stance, c):
    """Leg.step: one ode5 step, stance with the force held, or ballistic flight."""
    h, s, r_over_m_ls, g = c[0], c[6], c[8], c[9]
    if not stance:
        acc = -g
        k3y = v + h * (_A31 * acc + _A32 * acc)
        k4y = v + h * (_A41 * acc + _A42 * acc + _A43 * acc)
        k5y = v + h * (_A51 * acc + _A52 * acc + _A53 * acc + _A54 * acc)
        k6y = v + h * (_A61 * acc + _A62 * acc + _A63 * acc + _A64 * acc + _A65 * acc)
        return (y + h * (_B1 * v + _B3 * k3y + _B4 * k4y + _B5 * k5y + _B6 * k6y),
                v + h * (_B1 * acc + _B3 * acc + _B4 * acc + _B5 * acc + _B6 * acc))
    cf = r_over_m_ls * force
    k1y = v
    q = y * s
    k1v = cf / math.sqrt(1.0 - q * q) - g
    y2 = y + h * (_A21 * k1y)
    k2y = v + h * (_A21 * k1v)
    q = y2 * s
    k2v = cf / math.sqrt(1.0 - q * q) - g
    y3 = y + h * (_A31 * k1y + _A32 * k2y)
    k3y = v + h * (_A31 * k1v + _A32 * k2v)
    q = y3 * s
    k3v = cf / math.sqrt(1.0 - q * q) - g
    y4 = y + h * (_A41 * k1y + _A42 * k2y + _A43 * k3y)
    k4y = v + h * (_A41 * k1v + _A42 * k2v + _A43 * k3v)
    q = y4 * s
    k4v = cf / math.sqrt(1.0 - q * q) - g
    y5 = y + h * (_A51 * k1y + _A52 * k2y + _A53 * k3y + _A54 * k4y)
    k5y = v + h * (_A51 * k1v + _A52 * k2v + _A53 * k3v + _A54 * k4v)
    q = y5 * s
    k5v = cf / math.sqrt(1.0 - q * q) - g
    y6 = y + h * (_A61 * k1y + _A62 * k2y + _A63 * k3y + _A64 * k4y + _A65 * k5y)
    k6y = v + h * (_A61 * k1v + _A62 * k2v + _A63 * k3v + _A64 * k4v + _A65 * k5v)
    q = y6 * s
    k6v = cf / math.sqrt(1.0 - q * q) - g
    return (y + h * (_B1 * k1y + _B3 * k3y + _B4 * k4y + _B5 * k5y + _B6 * k6y),
            v + h * (_B1 * k1v + _B3 * k3v + _B4 * k4v + _B5 * k5v + _B6 * k6v))


def _mtc_length(y, c):
    return c[7] - c[5] * 2.0 * math.asin(y * c[6])


def _run_cell(c, ints, buf, rec, codes):
    """One trial of ``simulate``'s loop, recording every column of its rows; returns the ticks.

    ``rec`` rows are the float columns of :data:`_FLOAT_COLUMNS`, ``codes`` rows the phase and
    the event of each tick (0: none).
    """
    dt, y_land, collapse, gain_per_n, offset = c[0], c[1], c[2], c[3], c[4]
    l_slack, k_se, tau_decay = c[10], c[11], c[20]
    ticks, n_buf, ext_ticks, mode = ints[0], ints[1], ints[2], ints[3]
    phase = _FLIGHT
    y, ydot = c[22], 0.0
    saved_ydot = 0.0
    ext_left = 0
    model_time = 0.0
    l_frozen = c[23]
    l_mtc = l_frozen  # the plant's MTC length
    l_ce = l_mtc - l_slack
    act = 0.0
    for tick in range(ticks):
        force = _se_force(l_mtc - l_ce, l_slack, k_se)
        # docs/design/model.md §5: phase switches, in order, on the state at the start of the tick
        event = _NO_EVENT
        if phase == _FLIGHT and y <= y_land and ydot < 0.0:
            event = _TOUCHDOWN
            if ext_ticks > 0:
                phase = _EXT_FLIGHT
                ext_left = ext_ticks
                saved_ydot = ydot
                ydot = 0.0
            else:
                phase = _STANCE
        if phase == _EXT_FLIGHT and ext_left == 0:
            event = _STANCE_START
            phase = _STANCE
            ydot = saved_ydot
        if phase == _STANCE and y >= y_land and ydot > 0.0:
            event = _TAKEOFF
            phase = _FLIGHT
            l_frozen = _mtc_length(y, c)
        if not (y >= collapse and abs(ydot) < math.inf):
            event = _COLLAPSE
            phase = _COLLAPSED
        stance = phase == _STANCE
        rec[0, tick] = model_time
        rec[1, tick] = y
        rec[2, tick] = ydot
        rec[3, tick] = force
        rec[4, tick] = _mtc_length(y, c) if stance else l_frozen
        rec[5, tick] = l_ce
        rec[6, tick] = act
        codes[0, tick] = phase
        codes[1, tick] = event
        if phase == _COLLAPSED:
            rec[7, tick] = 0.0
            return tick + 1
        # delay line (read, then write) and reflex
        if n_buf > 0:
            j = tick % n_buf
            f_del = buf[j]
            buf[j] = force
        else:
            f_del = force
        stim = 0.0
        if stance:
            stim = offset + gain_per_n * f_del
            stim = 0.0 if stim < 0.0 else 1.0 if stim > 1.0 else stim
        rec[7, tick] = stim
        if stance or phase == _FLIGHT:
            y, ydot = _leg_step(y, ydot, force, stance, c)
        l_cmd = _mtc_length(y, c) if stance else l_frozen
        if phase == _EXT_FLIGHT:
            ext_left -= 1
        else:
            model_time += dt
        # the software muscle (SoftwareMuscle.write, or frozen / reset per flight_muscle)
        if mode == _FREEZE and not stance:
            l_mtc = l_cmd
        else:
            a_next = stim + (act - stim) * tau_decay
            l_ce = _contract(l_ce, a_next, l_cmd, c)
            act = a_next
            l_mtc = l_cmd
        if mode == _RESET and event in (_TOUCHDOWN, _TAKEOFF):
            l_ce = l_mtc - l_slack
            act = 0.0
    return ticks


if COMPILED:
    _jit = numba.njit(cache=True, nogil=True)
    _se_force = _jit(_se_force)
    _residual = _jit(_residual)
    _contract = _jit(_contract)
    _leg_step = _jit(_leg_step)
    _mtc_length = _jit(_mtc_length)
    _run_cell = _jit(_run_cell)


def cell_constants(trial: Trial) -> tuple[list[float], list[int]]:
    """A trial's kernel constants, read from the model's own objects so nothing is re-derived."""
    p = trial.params
    ctl = HopperController(p)
    leg, mus = ctl.leg, HillMuscle(p)
    values = {
        "dt": p.dt_s, "y_land": ctl.y_land_m, "collapse": ctl.collapse_height_m,
        "gain_per_n": ctl.gain_per_n, "offset": ctl.offset, "r": leg.r,
        "half_inv_ls": leg.half_inv_ls, "l_at_theta0": leg.l_at_theta0,
        "r_over_m_ls": leg.r_over_m_ls, "g": leg.g, "l_slack": mus.l_slack_m, "k_se": mus.k_se,
        "l_opt": mus.l_opt_m, "inv_w": mus.inv_width_l_opt, "fl_c": mus.fl_c, "n": mus.n,
        "k": mus.k, "v_max": mus.v_max, "a_min": mus.a_min, "f_max": mus.f_max_n,
        "tau_decay": mus.tau_decay, "tol": mus.root_tol_n, "y0": trial.initial_height_m,
        "l_mtc0": leg.mtc_length(ctl.y_land_m),
    }
    ints = {"ticks": trial.ticks, "delay_ticks": ctl.delay_ticks, "ext_ticks": ctl.ext_ticks,
            "flight_mode": _FLIGHT_MODES[p.flight_muscle]}
    return [values[k] for k in _CONSTS], [ints[k] for k in _INTS]


def simulate_fast(trial: Trial) -> TrialSeries:
    """``simulate(trial)`` (the default scheme, software muscle), by the kernel."""
    consts, ints = cell_constants(trial)
    ticks, n_buf = ints[0], ints[1]
    rec = np.zeros((len(_FLOAT_COLUMNS), ticks))
    codes = np.zeros((2, ticks), dtype=np.int8)
    if COMPILED:
        n = _run_cell(np.array(consts), np.array(ints, dtype=np.int64), np.zeros(max(1, n_buf)),
                      rec, codes)
    else:  # interpreted, plain floats and lists avoid numpy-scalar arithmetic (5× faster)
        n = _run_cell(consts, ints, [0.0] * n_buf, rec, codes)
    columns = {"tick": np.arange(n, dtype=np.int64)}
    columns["time_s"] = columns["tick"] * trial.params.dt_s  # k·dt, as simulate computes it
    columns.update({name: rec[i, :n] for i, name in enumerate(_FLOAT_COLUMNS)})
    columns["phase"] = codes[0, :n]
    events = [(int(k), _EVENT_NAMES[int(codes[1, k])]) for k in np.flatnonzero(codes[1, :n])]
    collapsed = bool(n and codes[0, n - 1] == _COLLAPSED)
    return TrialSeries(trial.params, columns, collapsed, events)


def load_kernel() -> None:
    """Compile the kernel, or load it from the cache (0.2-0.3 s in a new process), now rather
    than inside the first trial timed or run after a fork.

    numba's CPU target, started by the first call, looks for BLAS by importing
    ``scipy.linalg``: 0.2 s of every ``hilctl simulate`` and sweep start (issue 17), for a
    kernel that does no linear algebra. It is kept out while the target starts, unless this
    process already has it; ``scipy.linalg`` imports normally afterwards, and only numba code
    calling BLAS (there is none in hilctl) would miss it.
    """
    keep_out = COMPILED and "scipy.linalg" not in sys.modules
    if keep_out:
        sys.modules["scipy.linalg"] = None  # type: ignore[assignment]  # import → ImportError
    try:
        simulate_fast(Trial(duration_s=0.001))
    finally:
        if keep_out and sys.modules.get("scipy.linalg", 0) is None:
            del sys.modules["scipy.linalg"]


def simulate_batch(trials: Sequence[Trial]) -> list[TrialSeries]:
    """:func:`simulate_fast` of every trial."""
    return [simulate_fast(t) for t in trials]


def batch_metrics(trials: Sequence[Trial]) -> list[dict]:
    """``trial_metrics`` of every trial, as ``run_offline`` computes them (no ``wall_s``); one
    trial's columns in memory at a time."""
    metrics = []
    for trial in trials:
        series = simulate_fast(trial)
        metrics.append(trial_metrics(series.columns, trial.params, series.collapsed))
    return metrics
