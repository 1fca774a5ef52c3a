"""The compiled engine of offline trials: ``simulate``'s default scheme, bit for bit, fast.

The physics is not written here: the kernel, :func:`_run_cell`, is the loop of
:func:`hilctl.virtual_env.simulation.simulate` — read the software muscle's force, run the
controller's tick, record the row, write the muscle (or freeze or rest it, per
``flight_muscle``) — and every piece of physics in it is a call to the model's own functions:
:func:`~hilctl.virtual_env.controller.hopper_tick` (phase machine, delay line, reflex, ode5 leg
step, clock) and :func:`~hilctl.virtual_env.muscle.se_force` and
:func:`~hilctl.virtual_env.muscle.step` (activation, backward-Euler CE by Illinois regula falsi),
the functions ``HopperController.update`` and ``HillMuscle`` run in the tick. numba compiles
those functions from their own code objects (:func:`~hilctl.virtual_env.jit.compile_with_callees`),
so a model change is one edit and reaches both. numba performs the same float operations in
the same order, and its ``math.exp``/``math.asin``/``math.sqrt`` are the C library's, exactly
as CPython's, so a trial's columns and events are bit for bit the ones ``simulate`` returns
(tested). It runs ``hilctl simulate``, offline protocol trials and sweeps.

Why not numpy vectorised across cells: numpy's SIMD ``exp`` and ``arcsin`` differ from libm in
the last bit for 4.6 % and 8.4 % of arguments on this machine (measured on 10⁶ samples), which
would break bit-equality; and a tick needs ~300 small-array operations once the Illinois
iteration is counted, at ~0.8 µs each here, so ~250 µs per tick whatever the number of cells.

numba is a default dependency. The kernel is compiled ahead of time the first time it runs on
a machine, and later processes load that module without importing numba at all
(:mod:`hilctl.offline.kernel_cache`); where it cannot be built, numba's JIT compiles it (cached
on disk), and where numba cannot be installed (or with ``NUMBA_DISABLE_JIT=1``) the same
functions run interpreted: the same numbers, at about the speed of ``simulate``. Nothing in the
real-time loop calls the kernel, so no trial on the rig ever waits for a compile. numba's JIT
cache checks only the kernel's own file, not the model files its code came from, so both the
cached JIT kernel and the built module are named by a fingerprint of everything compiled into
it (:func:`fingerprint`): a model edit compiles afresh. ``HILCTL_KERNEL=jit`` skips the
ahead-of-time module (to compare the two, or where building it misbehaves).
"""

from __future__ import annotations

import enum
import logging
import sys
import types
from collections.abc import Callable, Sequence
from typing import cast

import numpy as np

from hilctl.offline import kernel_cache
from hilctl.virtual_env.controller import (
    COLLAPSED,
    FLIGHT,
    STANCE,
    TAKEOFF,
    TOUCHDOWN,
    Event,
    HopperController,
    hopper_tick,
)
from hilctl.virtual_env.jit import (
    compile_with_callees,
    fingerprint,
    numba_disabled,
    numba_installed,
)
from hilctl.virtual_env.metrics import trial_metrics
from hilctl.virtual_env.muscle import HillMuscle, se_force, step
from hilctl.virtual_env.params import FlightMuscle, Trial
from hilctl.virtual_env.simulation import TrialSeries

log = logging.getLogger(__name__)

_EVENT_NAMES = {int(e): e.name.lower() for e in Event if e != Event.NONE}
#: The float columns the kernel records, in its ``rec`` rows.
_FLOAT_COLUMNS = ("model_time_s", "y_m", "ydot_m_per_s", "force_n", "l_mtc_m", "l_ce_m",
                  "activation", "stim")
_RELAX, _RESET, _FREEZE = 0, 1, 2
_FLIGHT_MODES = {FlightMuscle.RELAX: _RELAX, FlightMuscle.RESET: _RESET,
                 FlightMuscle.FREEZE: _FREEZE}


def _run_cell(ticks, flight_mode, y0, l_mtc0, tau_decay, tick_constants, contract_constants,
              delay_buf, rec, codes):
    """One trial of ``simulate``'s loop, recording every column of its rows; returns the ticks.

    ``tick_constants`` and ``contract_constants`` are the controller's and the muscle's
    (``HopperController.tick_constants``, ``HillMuscle.contract_constants``). ``rec`` rows are
    the float columns of :data:`_FLOAT_COLUMNS`, ``codes`` rows the phase and the event of each
    tick (0: none).
    """
    l_slack, k_se = contract_constants[1], contract_constants[2]
    phase, y, ydot, saved_ydot, ext_left, model_time = FLIGHT, y0, 0.0, 0.0, 0, 0.0
    l_frozen = l_mtc0
    l_mtc = l_mtc0  # the plant's MTC length
    l_ce, act = l_mtc - l_slack, 0.0
    for tick in range(ticks):
        force = se_force(l_mtc - l_ce, l_slack, k_se)
        (phase, event, y_now, ydot_now, stim, _, l_mtc_now, l_cmd,
         y, ydot, saved_ydot, ext_left, l_frozen, model_time_next) = hopper_tick(
            phase, y, ydot, saved_ydot, ext_left, l_frozen, model_time, tick, delay_buf, force,
            *tick_constants)
        rec[0, tick] = model_time
        rec[1, tick] = y_now
        rec[2, tick] = ydot_now
        rec[3, tick] = force
        rec[4, tick] = l_mtc_now
        rec[5, tick] = l_ce
        rec[6, tick] = act
        rec[7, tick] = stim
        codes[0, tick] = phase
        codes[1, tick] = event
        if phase == COLLAPSED:
            return tick + 1
        model_time = model_time_next
        # the software muscle (SoftwareMuscle.write, or frozen / rested per flight_muscle)
        if not (flight_mode == _FREEZE and phase != STANCE):
            l_ce, act = step(l_ce, act, l_cmd, stim, tau_decay, *contract_constants)
        l_mtc = l_cmd
        if flight_mode == _RESET and event in (TOUCHDOWN, TAKEOFF):
            l_ce, act = l_mtc - l_slack, 0.0
    return ticks


class KernelKind(enum.StrEnum):
    """What runs a cell: how the one kernel, :func:`_run_cell`, is executed."""

    AHEAD_OF_TIME = "ahead-of-time"  # the module kernel_cache built (it releases the GIL)
    JIT = "jit"  # numba's dispatcher (nogil), compiled or loaded from numba's cache
    INTERPRETED = "interpreted"  # the Python functions themselves


#: The built module's name: the code compiled into it, the numpy it is built against.
KERNEL_NAME = kernel_cache.module_name(fingerprint(cast(types.FunctionType, _run_cell)))
_AHEAD_OF_TIME = kernel_cache.load(KERNEL_NAME) \
    if kernel_cache.wanted() and not numba_disabled() else None
#: True when cells run compiled: the module is built and loaded, or numba can compile it.
COMPILED = _AHEAD_OF_TIME is not None or (numba_installed() and not numba_disabled())
#: The kernel :func:`simulate_fast` runs, and how; :func:`load_kernel` settles both.
_KERNEL: Callable = _AHEAD_OF_TIME or _run_cell
_KERNEL_KIND: KernelKind | None = KernelKind.AHEAD_OF_TIME if _AHEAD_OF_TIME is not None \
    else None if COMPILED else KernelKind.INTERPRETED
_JIT: tuple[Callable, dict[types.FunctionType, Callable]] | None = None


def jit_compiled() -> tuple[Callable, dict[types.FunctionType, Callable]]:
    """The kernel as numba's dispatcher, and each function of ours it calls compiled, by the
    function (numba imported, nothing compiled until the first call)."""
    global _JIT
    if _JIT is None:
        _JIT = compile_with_callees(cast(types.FunctionType, _run_cell))
    return _JIT


def cell_constants(trial: Trial) -> tuple:
    """A trial's kernel arguments before the buffers, read from the model's own objects so
    nothing is re-derived."""
    p = trial.params
    ctl = HopperController(p)
    mus = HillMuscle(p)
    return (trial.ticks, _FLIGHT_MODES[p.flight_muscle], trial.initial_height_m,
            ctl.leg.mtc_length(ctl.y_land_m), mus.tau_decay, ctl.tick_constants,
            mus.contract_constants)


def _buffers(trial: Trial) -> tuple:
    """The kernel's delay line and its two record arrays, for ``trial``."""
    ticks, delay_ticks = trial.ticks, trial.params.delay_ticks
    # interpreted, plain floats and lists avoid numpy-scalar arithmetic (5× faster)
    delay_buf = np.zeros(delay_ticks) if COMPILED else [0.0] * delay_ticks
    return (delay_buf, np.zeros((len(_FLOAT_COLUMNS), ticks)),
            np.zeros((2, ticks), dtype=np.int8))


def simulate_fast(trial: Trial) -> TrialSeries:
    """``simulate(trial)`` (the default scheme, software muscle), by the kernel."""
    if _KERNEL_KIND is None:
        load_kernel()
    delay_buf, rec, codes = _buffers(trial)
    n = _KERNEL(*cell_constants(trial), delay_buf, rec, codes)
    columns = {"tick": np.arange(n, dtype=np.int64)}
    columns["time_s"] = columns["tick"] * trial.params.dt_s  # k·dt, as simulate computes it
    columns.update({name: rec[i, :n] for i, name in enumerate(_FLOAT_COLUMNS)})
    columns["phase"] = codes[0, :n]
    events = [(int(k), _EVENT_NAMES[int(codes[1, k])]) for k in np.flatnonzero(codes[1, :n])]
    collapsed = bool(n and codes[0, n - 1] == COLLAPSED)
    return TrialSeries(trial.params, columns, collapsed, events)


def load_kernel() -> KernelKind:
    """Settle what runs the cells, now rather than inside the first trial timed or run after a
    fork: the built module if it loads, else build it (once per machine), else numba's JIT
    kernel compiled or loaded from its cache (0.7 s in a new process), else interpreted.

    numba's CPU target, started by the JIT's first call, looks for BLAS by importing
    ``scipy.linalg``: 0.2 s of every start (issue 17), for a kernel that does no linear algebra.
    It is kept out while the target starts, unless this process already has it;
    ``scipy.linalg`` imports normally afterwards, and only numba code calling BLAS (there is
    none in hilctl) would miss it.
    """
    global _KERNEL, _KERNEL_KIND
    if _KERNEL_KIND is not None:
        return _KERNEL_KIND
    jit, _ = jit_compiled()
    trial = Trial(duration_s=0.001)  # its arguments type the module and start the JIT
    args = (*cell_constants(trial), *_buffers(trial))
    if kernel_cache.wanted():
        built = _build_ahead_of_time(jit, args)
        if built is not None:
            _KERNEL, _KERNEL_KIND = built, KernelKind.AHEAD_OF_TIME
            return _KERNEL_KIND
    keep_out = "scipy.linalg" not in sys.modules
    if keep_out:
        sys.modules["scipy.linalg"] = None  # type: ignore[assignment]  # import → ImportError
    try:
        jit(*args)
        _KERNEL = jit
    finally:
        if keep_out and sys.modules.get("scipy.linalg", 0) is None:
            del sys.modules["scipy.linalg"]
    _KERNEL_KIND = KernelKind.JIT
    return _KERNEL_KIND


def _build_ahead_of_time(jit: Callable, args: tuple) -> Callable | None:
    """Build the module from the JIT kernel's Python function (which calls the compiled model
    functions), typed by a trial's own arguments ``args``; load it. None, and why said, if it
    fails."""
    if kernel_cache.failure_path(KERNEL_NAME).exists():  # said when it failed
        return None
    import numba

    signature = numba.types.int64(*(numba.typeof(a) for a in args))
    try:
        kernel_cache.build(KERNEL_NAME, jit.py_func, signature)  # type: ignore[attr-defined]
    except kernel_cache.BuildError as exc:
        log.warning("could not compile the engine's kernel ahead of time (%s); numba's JIT "
                    "runs it instead, with the same results (0.7 s more per process); "
                    "remove %s to try again", exc, kernel_cache.failure_path(KERNEL_NAME))
        return None
    return kernel_cache.load(KERNEL_NAME)


def kernel_holds_gil() -> bool:
    """Whether cells running in threads would take turns (so jobs need processes)."""
    return load_kernel() == KernelKind.INTERPRETED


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
