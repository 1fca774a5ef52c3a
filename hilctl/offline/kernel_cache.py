"""The engine's kernel compiled ahead of time: built once on a machine, then loaded without numba.

Why: numba's JIT, with its kernel cached on disk, still costs every new process about 0.7 s
before the first cell, its import (0.3 s) and its CPU target starting (0.4 s), which is three
times what the cells of a 5 × 5 sweep take on two cores (issue 17). numba's ahead-of-time
compiler (``numba.pycc``) turns the same compiled functions into a plain extension module. It
imports in a few milliseconds and needs no numba: only numpy, which every process here has
already imported.

The module is built the first time the engine runs on a machine, into :func:`cache_dir`. Its
name carries the fingerprint of the code compiled into it and the numpy version it was built
against, so a model edit or a numpy upgrade builds a new one. It is built for the generic CPU of
its architecture (``numba.pycc``'s default), so a cache directory shared between machines is
safe. Where it cannot be built (no C compiler, or no numba), the engine runs numba's JIT kernel
instead, or the interpreted one, with the same numbers either way.
"""

from __future__ import annotations

import contextlib
import importlib.machinery
import importlib.util
import logging
import os
import tempfile
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from hilctl.errors import UserError

log = logging.getLogger(__name__)

#: The name the module exports the kernel under.
EXPORTED = "run_cell"


class BuildError(RuntimeError):
    """The ahead-of-time module could not be built here; the reason says why."""


def wanted() -> bool:
    """Whether the module built ahead of time is to run: not with ``HILCTL_KERNEL=jit`` (numba's
    JIT kernel, to compare the two, or where building misbehaves). UserError on another value."""
    choice = os.environ.get("HILCTL_KERNEL", "")
    if choice not in ("", "jit"):
        raise UserError(f"HILCTL_KERNEL = {choice!r}: allowed 'jit' (numba's JIT kernel), or "
                        "unset (the kernel built ahead of time)")
    return choice != "jit"


def cache_dir() -> Path:
    """``$HILCTL_CACHE_DIR``, else ``$XDG_CACHE_HOME/hilctl``, else ``~/.cache/hilctl``."""
    explicit = os.environ.get("HILCTL_CACHE_DIR")
    if explicit:
        return Path(explicit)
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "hilctl"


def module_name(fingerprint: str) -> str:
    """The module's name (an identifier: it is also its init function's)."""
    numpy_version = "_".join(np.__version__.split(".")[:2])
    return f"{EXPORTED}_{fingerprint}_numpy{numpy_version}_nogil"


def module_path(name: str) -> Path:
    return cache_dir() / (name + importlib.machinery.EXTENSION_SUFFIXES[0])


def failure_path(name: str) -> Path:
    """Where a failed build leaves its reason, so that later processes do not build again (a
    failed compile costs seconds); removing it makes the next process try once more."""
    return cache_dir() / f"{name}.build-failed"


def load(name: str) -> Callable | None:
    """The kernel from the built module, or None when there is none (or it will not load)."""
    path = module_path(name)
    if not path.is_file():
        return None
    spec = importlib.util.spec_from_file_location(name, path)
    if spec is None or spec.loader is None:
        return None
    try:
        module = importlib.util.module_from_spec(spec)  # an extension is loaded here
        spec.loader.exec_module(module)
    except ImportError as exc:  # built against another numpy, or damaged: build it again
        log.warning("the engine's compiled kernel %s does not load (%s); building it again",
                    path, exc)
        return None
    kernel: Callable = getattr(module, EXPORTED)
    return kernel


def build(name: str, kernel: Callable, signature: object) -> Path:
    """Compile ``kernel`` (a Python function numba can compile, calling numba-compiled
    functions) with ``signature`` into the module ``name``; its path.

    The module's function releases the GIL while the kernel runs, as the JIT's ``nogil``
    dispatcher does, so a sweep's jobs run as threads sharing it. ``numba.pycc`` has no option
    for it; its compiler takes the same ``release_gil`` flag the JIT sets for ``nogil``, and
    the build fails (the JIT then runs) if a numba version no longer has it. Built in a
    temporary directory beside the cache and moved into place in one step, so a process
    loading it never finds half a file, and two processes building it at once are both right.
    """
    path = module_path(name)
    log.info("compiling the engine's kernel for this machine, once (about 10 s) into %s", path)
    try:
        with warnings.catch_warnings():  # numba.pycc's pending deprecation: it is still numba's
            warnings.simplefilter("ignore")  # one ahead-of-time compiler
            from numba.pycc import CC, compiler
        path.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=path.parent, prefix=".build-") as tmp, \
                _releasing_the_gil(compiler):
            cc = CC(name)
            cc.output_dir = tmp
            cc.export(EXPORTED, signature)(kernel)
            cc.compile()
            os.replace(Path(tmp) / path.name, path)
    except Exception as exc:  # a compiler's failures (and distutils') have no common type
        reason = f"{type(exc).__name__}: {exc}"
        with contextlib.suppress(OSError):  # no cache to write to: the next process tries again
            failure_path(name).write_text(reason + "\n")
        raise BuildError(reason) from exc
    return path


@contextlib.contextmanager
def _releasing_the_gil(pycc_compiler: Any) -> Iterator[None]:
    """``numba.pycc``'s compiler, for the duration, building wrappers that release the GIL."""
    plain = pycc_compiler.Flags

    def nogil_flags() -> object:
        flags = plain()
        if not hasattr(flags, "release_gil"):
            raise BuildError("this numba's compiler has no release_gil flag")
        flags.release_gil = True
        return flags

    pycc_compiler.Flags = nogil_flags
    try:
        yield
    finally:
        pycc_compiler.Flags = plain
