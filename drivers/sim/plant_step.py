"""The simulated rig's sub-step, compiled: the emulator's physics at the speed of the loop's tick.

A lock-step trial runs the loop and the emulator in one process, and the emulator's interpreted
sub-steps (the servo's 50 µs steps, the preparation's calcium and fatigue, the muscle's
backward-Euler step with its Illinois iteration) were the larger half of its time. The physics is
not written here: :func:`plant_substep` is the sequence of :class:`~hilctl.drivers.sim.plant.Plant`
's sub-step over the model's own functions (:func:`~hilctl.virtual_env.servo.servo_advance`,
:func:`~hilctl.virtual_env.preparation.mtc_step` and
:func:`~hilctl.virtual_env.preparation.fibre_step`), and numba compiles those functions from
their code objects as it does the engine's kernel
(:func:`hilctl.virtual_env.jit.compile_with_callees`: the same float operations in the same
order, libm's ``exp``), so the compiled sub-step is the interpreted one bit for bit (tested).
Only the pulses' delivery, a list of rare events, stays in Python
(:meth:`~hilctl.virtual_env.preparation.Preparation.deliver_pulses`): a rig tick's sub-steps run
in one compiled call (:func:`plant_substeps`) up to the sub-step a pulse arrives in.

``HILCTL_RIG_STEP=interpreted`` runs the same functions interpreted (the benchmark's baseline),
as does a machine without numba or with ``NUMBA_DISABLE_JIT=1``. The compiled sub-step is cached
on disk under a fingerprint of everything compiled into it, so a model edit compiles afresh
(the first process on a machine takes a few seconds, later ones load it).
"""

from __future__ import annotations

import logging
import os
import types
from collections.abc import Callable
from typing import cast

from hilctl.drivers.interfaces import ConfigurationError
from hilctl.virtual_env.jit import compile_with_callees, numba_disabled, numba_installed
from hilctl.virtual_env.preparation import fibre_step, mtc_step
from hilctl.virtual_env.servo import servo_advance

log = logging.getLogger(__name__)

#: ``HILCTL_RIG_STEP``: what runs the emulator's sub-step.
COMPILED, INTERPRETED = "compiled", "interpreted"


def plant_substep(enabled: bool, physical: bool, target_m: float, h: float, zero_m: float,
                  x: float, v: float, limited: bool, servo_constants: tuple, l_ce: float,
                  e: float, c: float, a: float, recruited: float, recruited_target: float,
                  fatigue_fast: float, fatigue_slow: float, excite_constants: tuple,
                  contract_constants: tuple) -> tuple:
    """One sub-step of ``h``: the drive toward ``target_m`` (or held, coil off), then the
    preparation at the length it sets. (x, v, limited, then ``mtc_step``'s results)."""
    if enabled:
        x, v, limited = servo_advance(x, v, target_m, h, *servo_constants)
    else:
        v = 0.0  # coil off: the model has no passive VCM dynamics, the drive stops there
    length = zero_m + x
    if physical:
        step = mtc_step(length, l_ce, e, c, a, recruited, recruited_target, fatigue_fast,
                        fatigue_slow, excite_constants, contract_constants)
    else:
        step = fibre_step(length, v, e, c, a, recruited, recruited_target, fatigue_fast,
                          fatigue_slow, excite_constants, contract_constants)
    return (x, v, limited, *step)


def plant_substeps(n: int, enabled: bool, physical: bool, target_m: float, h: float,
                   zero_m: float, x: float, v: float, limited: bool, servo_constants: tuple,
                   l_ce: float, e: float, c: float, a: float, recruited: float,
                   recruited_target: float, fatigue_fast: float, fatigue_slow: float,
                   excite_constants: tuple, contract_constants: tuple) -> tuple:
    """``n`` ≥ 1 sub-steps of :func:`plant_substep` in which no pulse arrives (one call per
    rig tick, not one per sub-step: a compiled call's arguments cost more than its physics);
    the last one's results."""
    force = act = 0.0
    for _ in range(n):
        (x, v, limited, l_ce, force, e, c, a, recruited, fatigue_fast, fatigue_slow,
         act) = plant_substep(enabled, physical, target_m, h, zero_m, x, v, limited,
                              servo_constants, l_ce, e, c, a, recruited, recruited_target,
                              fatigue_fast, fatigue_slow, excite_constants, contract_constants)
    return x, v, limited, l_ce, force, e, c, a, recruited, fatigue_fast, fatigue_slow, act


_SUBSTEP: Callable | None = None


def step_choice() -> str:
    """``HILCTL_RIG_STEP`` (default ``compiled``); a ConfigurationError, naming it, on another
    value."""
    choice = os.environ.get("HILCTL_RIG_STEP", "") or COMPILED
    if choice not in (COMPILED, INTERPRETED):
        raise ConfigurationError(f"HILCTL_RIG_STEP = {choice!r}: allowed {COMPILED!r} (the "
                                 f"default) or {INTERPRETED!r}")
    return choice


def substep_function() -> Callable:
    """What runs :func:`plant_substeps` in this process: compiled (loaded from numba's cache, or
    compiled once), or the function itself when asked for, or when numba cannot."""
    global _SUBSTEP
    if _SUBSTEP is None:
        _SUBSTEP = plant_substeps
        if step_choice() == COMPILED and numba_installed() and not numba_disabled():
            try:
                _SUBSTEP, _ = compile_with_callees(cast(types.FunctionType, plant_substeps))
            except ImportError as exc:  # numba is not importable after all
                log.warning("the rig emulator's sub-step runs interpreted (%s)", exc)
    return _SUBSTEP
