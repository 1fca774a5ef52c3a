"""The model's functions compiled by numba from their own code objects, never transcribed.

The offline engine's kernel (:mod:`hilctl.offline.sweep_engine`) and the rig emulator's
sub-step (:mod:`hilctl.drivers.sim.plant_step`) are loops around the model's functions. Both are
compiled here the same way: each function of ours a kernel calls is compiled from a copy of its
code with its own globals, so the model's modules stay plain Python and the physics is written
once; the kernel's cache name carries a fingerprint of everything compiled into it.
"""

from __future__ import annotations

import hashlib
import os
import types
from collections.abc import Callable
from importlib.util import find_spec


def code_objects(f: types.FunctionType) -> list[types.CodeType]:
    """``f``'s code and the code nested in it (comprehensions, inner functions)."""
    found, todo = [], [f.__code__]
    while todo:
        code = todo.pop()
        found.append(code)
        todo.extend(c for c in code.co_consts if isinstance(c, types.CodeType))
    return found


def called_functions(f: types.FunctionType) -> dict[str, types.FunctionType]:
    """The functions of ours that ``f``'s code names as globals, by the names it uses."""
    names = sorted({name for code in code_objects(f) for name in code.co_names})
    return {name: v for name in names
            if isinstance(v := f.__globals__.get(name), types.FunctionType)
            and v.__module__.startswith("hilctl.")}


def fingerprint(f: types.FunctionType) -> str:
    """A hash of everything numba compiles into ``f``: its code (bytecode, constants, names),
    the values of the other globals it reads (numba freezes them: the tableau, the codes), and
    the same of every function it calls, directly or not."""
    digest = hashlib.sha256()
    seen: set[types.FunctionType] = set()
    todo = [f]
    while todo:
        g = todo.pop()
        if g in seen:
            continue
        seen.add(g)
        digest.update(f"{g.__module__}.{g.__qualname__}".encode())
        for code in code_objects(g):
            consts = [c for c in code.co_consts if not isinstance(c, types.CodeType)]
            digest.update(code.co_code + repr((consts, code.co_names, code.co_varnames)).encode())
            for name in code.co_names:  # functions are followed; None: a builtin or attribute
                value = g.__globals__.get(name)
                if not isinstance(value, types.FunctionType | types.ModuleType | None):
                    digest.update(f"{name}={value!r}".encode())
        todo.extend(called_functions(g).values())
    return digest.hexdigest()[:16]


def compile_with_callees(kernel: types.FunctionType
                         ) -> tuple[Callable, dict[types.FunctionType, Callable]]:
    """numba-compile ``kernel`` and every function of ours it calls, directly or not.

    Each is compiled from a copy of the function made with its own code object and a copy of its
    module's globals in which the functions it calls are their compiled versions, so numba sees
    calls between compiled functions and the model's modules are left as they are. Only the
    kernel is cached, under a name carrying :func:`fingerprint`: a callee cached by numba would
    be checked against its own file alone, and one calling into another file (the controller
    into the leg) could load stale. The callees compile only when the kernel does.
    """
    import numba

    compiled: dict[types.FunctionType, Callable] = {}

    def compile_one(f: types.FunctionType, cache: bool, qualname: str) -> Callable:
        namespace = dict(f.__globals__)
        copy = types.FunctionType(f.__code__, namespace, f.__name__, f.__defaults__,
                                  f.__closure__)
        copy.__qualname__ = qualname
        compiled[f] = dispatcher = numba.njit(cache=cache, nogil=True)(copy)
        for name, callee in called_functions(f).items():
            if callee not in compiled:
                compile_one(callee, False, callee.__qualname__)
            namespace[name] = compiled[callee]
        return dispatcher

    name = f"{kernel.__qualname__}_{fingerprint(kernel)}"
    return compile_one(kernel, True, name), compiled


def numba_disabled() -> bool:
    """numba's own switch, read as numba reads it, without importing numba."""
    try:
        return int(os.environ.get("NUMBA_DISABLE_JIT") or 0) != 0
    except ValueError:
        return False


def numba_installed() -> bool:
    try:
        return find_spec("numba") is not None
    except ValueError:  # sys.modules["numba"] is None: imports of it are refused
        return False
