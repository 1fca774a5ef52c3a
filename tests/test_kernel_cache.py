"""The engine's kernel compiled ahead of time: built once into the cache, then loaded by the
next process without numba, the same numbers bit for bit; where it cannot be built or loaded,
the engine says so and runs numba's JIT kernel instead."""

from __future__ import annotations

import os
import pickle
import subprocess
import sys

import numpy as np
import pytest

from hilctl.offline import kernel_cache, sweep_engine
from hilctl.virtual_env.params import ModelParams, Trial
from hilctl.virtual_env.simulation import simulate

pytestmark = pytest.mark.skipif(not sweep_engine.COMPILED, reason="numba is not compiling here")

CASES = [({"gain": 2.0, "offset": 0.1}, 1.2), ({"gain": 4.0, "offset": 0.02, "delay_ms": 12.5},
                                               1.3)]
_CHILD = """
import pickle, sys
from hilctl import logs
logs.configure("child")
from hilctl.offline import sweep_engine as se
from hilctl.virtual_env.params import ModelParams, Trial
kind = se.load_kernel()
numba_loaded = "numba" in sys.modules
out = [se.simulate_fast(Trial(params=ModelParams(**c), initial_height_m=h, duration_s=2.0))
       for c, h in pickle.loads(sys.stdin.buffer.read())]
sys.stdout.buffer.write(pickle.dumps((kind.value, numba_loaded,
                                      [(s.columns, s.events, s.collapsed) for s in out])))
"""


def _run(cache, code: str = _CHILD) -> tuple[str, bool, list, str]:
    env = {**os.environ, "HILCTL_CACHE_DIR": str(cache)}
    env.pop("HILCTL_KERNEL", None)
    proc = subprocess.run([sys.executable, "-c", code], input=pickle.dumps(CASES), env=env,
                          capture_output=True, check=True)
    return (*pickle.loads(proc.stdout), proc.stderr.decode())


def _assert_the_models_bits(results: list) -> None:
    for (changes, height_m), (columns, events, collapsed) in zip(CASES, results, strict=True):
        model = simulate(Trial(params=ModelParams(**changes), initial_height_m=height_m,
                               duration_s=2.0))
        for name, column in model.columns.items():
            np.testing.assert_array_equal(columns[name], column, err_msg=name)
        assert (events, collapsed) == (model.events, model.collapsed)


def test_built_once_then_loaded_without_numba_with_the_models_bits(tmp_path):
    path = tmp_path / kernel_cache.module_path(sweep_engine.KERNEL_NAME).name
    kind, numba_loaded, results, stderr = _run(tmp_path)
    assert (kind, numba_loaded) == ("ahead-of-time", True), "built with numba"
    assert "compiling the engine's kernel for this machine, once" in stderr
    assert path.is_file() and [p.name for p in tmp_path.iterdir()] == [path.name]
    _assert_the_models_bits(results)
    kind, numba_loaded, results, stderr = _run(tmp_path)
    assert (kind, numba_loaded) == ("ahead-of-time", False), "loaded, numba never imported"
    assert "compiling" not in stderr
    _assert_the_models_bits(results)


def test_a_module_that_will_not_load_is_reported_and_built_again(tmp_path):
    path = tmp_path / kernel_cache.module_path(sweep_engine.KERNEL_NAME).name
    path.write_bytes(b"not an ELF file")
    kind, _, results, stderr = _run(tmp_path)
    assert "does not load" in stderr and "compiling the engine's kernel" in stderr
    assert kind == "ahead-of-time" and path.read_bytes()[:4] == b"\x7fELF"
    _assert_the_models_bits(results)


def test_where_it_cannot_be_built_numbas_jit_runs_the_same_numbers(tmp_path):
    """Said once; the next process does not try again (a failed compile costs seconds) until
    the failure's note is removed."""
    code = "import sys; sys.modules['numba.pycc'] = None\n" + _CHILD  # no ahead-of-time compiler
    failed = tmp_path / kernel_cache.failure_path(sweep_engine.KERNEL_NAME).name
    kind, _, results, stderr = _run(tmp_path, code)
    assert kind == "jit"
    assert "could not compile the engine's kernel ahead of time" in stderr
    assert f"remove {failed} to try again" in stderr
    assert list(tmp_path.iterdir()) == [failed], "nothing half-built is left"
    _assert_the_models_bits(results)
    kind, _, _, stderr = _run(tmp_path)  # a compiler now, but the note is there
    assert kind == "jit" and "compil" not in stderr
    failed.unlink()
    kind, _, _, stderr = _run(tmp_path)
    assert kind == "ahead-of-time" and "compiling the engine's kernel" in stderr


def test_the_cache_directory_is_the_users_unless_told(monkeypatch, tmp_path):
    monkeypatch.delenv("HILCTL_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert kernel_cache.cache_dir() == tmp_path / "hilctl"
    monkeypatch.setenv("HILCTL_CACHE_DIR", str(tmp_path / "mine"))
    assert kernel_cache.cache_dir() == tmp_path / "mine"


def test_an_unknown_kernel_choice_is_refused_naming_it(tmp_path):
    env = {**os.environ, "HILCTL_KERNEL": "fast", "HILCTL_CACHE_DIR": str(tmp_path)}
    proc = subprocess.run([sys.executable, "-m", "hilctl.cli", "simulate", "--duration-s", "0.1",
                           "--json"], env=env, capture_output=True, text=True, check=False)
    assert proc.returncode == 2 and proc.stdout == ""
    assert "HILCTL_KERNEL = 'fast': allowed 'jit'" in proc.stderr
    assert "Traceback" not in proc.stderr
