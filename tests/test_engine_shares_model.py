"""The compiled engine runs the model's own functions: the physics is written once.

The engine (hilctl/offline/sweep_engine.py) may keep the loop glue only; every force law, the
leg step, the phase machine, the delay line and the reflex are the functions of
hilctl.virtual_env that the tick runs, compiled from their own code objects. These tests fail if
someone transcribes a piece of the model into the engine again.
"""

import ast
import inspect
import os
import subprocess
import sys

import pytest

from hilctl.offline import sweep_engine
from hilctl.virtual_env import controller, jit, leg, muscle

#: What the engine may define: the kernel's loop, compiling it, and its callers.
ENGINE_FUNCTIONS = {
    "_run_cell", "cell_constants", "simulate_fast", "load_kernel", "simulate_batch",
    "batch_metrics", "jit_compiled", "_build_ahead_of_time",
    "kernel_holds_gil", "_buffers",
}
#: The model's functions a trial needs; the kernel reaches them all.
MODEL_FUNCTIONS = {
    muscle.se_force, muscle.force_length, muscle.force_velocity, muscle.activate,
    muscle.residual, muscle.contract, muscle.step,
    leg.mtc_length, leg.leg_step, leg.ballistic_step,
    controller.switch_phase, controller.reflex, controller.advance_clock, controller.hopper_tick,
}


def test_the_engine_defines_no_physics_of_its_own():
    tree = ast.parse(inspect.getsource(sweep_engine))
    defined = {n.name for n in ast.walk(tree)
               if isinstance(n, ast.FunctionDef | ast.AsyncFunctionDef)}
    assert defined == ENGINE_FUNCTIONS
    names = {n.id for n in ast.walk(tree) if isinstance(n, ast.Name)}
    imported = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import | ast.ImportFrom)
                for a in n.names}
    assert "math" not in names | imported  # no exp, asin, sqrt: no force law, no leg


def test_the_kernel_loop_does_no_arithmetic_of_the_model():
    """A force law, a leg step or a reflex needs products or quotients; the glue has none."""
    tree = ast.parse(inspect.getsource(sweep_engine._run_cell))
    ops = {type(n.op).__name__ for n in ast.walk(tree) if isinstance(n, ast.BinOp | ast.AugAssign)}
    assert ops <= {"Add", "Sub"}, ops


def test_the_kernel_calls_the_models_functions():
    assert sweep_engine.se_force is muscle.se_force
    assert sweep_engine.step is muscle.step
    assert sweep_engine.hopper_tick is controller.hopper_tick
    reached, todo = set(), [sweep_engine._run_cell]
    while todo:
        f = todo.pop()
        if f not in reached:
            reached.add(f)
            todo.extend(jit.called_functions(f).values())
    assert reached - {sweep_engine._run_cell} >= MODEL_FUNCTIONS
    assert all(f.__module__.startswith("hilctl.virtual_env.") for f in reached
               if f is not sweep_engine._run_cell)


@pytest.mark.skipif(not sweep_engine.COMPILED, reason="numba is not compiling here")
def test_each_compiled_function_wraps_the_models_own_code_object():
    kernel, compiled = sweep_engine.jit_compiled()
    assert set(compiled) >= MODEL_FUNCTIONS | {sweep_engine._run_cell}
    assert {f for f in compiled if f.__module__ == sweep_engine.__name__} == {
        sweep_engine._run_cell}
    for f, dispatcher in compiled.items():
        assert dispatcher.py_func.__code__ is f.__code__, f.__qualname__
        # the copy calls compiled functions, never the interpreted ones
        for name, callee in jit.called_functions(f).items():
            assert dispatcher.py_func.__globals__[name] is compiled[callee]
    assert kernel is compiled[sweep_engine._run_cell]


def test_a_model_edit_renames_the_cached_kernel(monkeypatch):
    """numba's cache sees only the kernel's own file; the fingerprint sees the model's code and
    the constants numba freezes, deep in the call tree."""
    kernel = sweep_engine._run_cell
    base = jit.fingerprint(kernel)
    assert jit.fingerprint(kernel) == base
    monkeypatch.setattr(leg, "_A21", leg._A21 * (1 + 2**-52))  # the ode5 tableau, one ulp
    assert jit.fingerprint(kernel) != base
    monkeypatch.undo()
    edited: dict = {}  # f_l with a square for the cube: an edit of muscle.py
    exec(inspect.getsource(muscle.force_length).replace("x * x * x", "x * x"),
         dict(vars(muscle)), edited)
    monkeypatch.setattr(muscle.force_length, "__code__", edited["force_length"].__code__)
    assert jit.fingerprint(kernel) != base
    monkeypatch.undo()
    assert jit.fingerprint(kernel) == base


_LOAD = """
from hilctl.offline import sweep_engine as se
se.load_kernel()
print(sum(se._KERNEL.stats.cache_hits.values()), sum(se._KERNEL.stats.cache_misses.values()))
"""


@pytest.mark.skipif(not sweep_engine.COMPILED, reason="numba is not compiling here")
def test_the_kernel_made_of_copies_is_cached_on_disk(tmp_path):
    """Compiled once, then loaded from the cache by the next process (no 5 s compile a sweep):
    numba's JIT, which runs where the ahead-of-time module cannot be built."""
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path), "HILCTL_KERNEL": "jit"}

    def run() -> list[str]:
        return subprocess.run([sys.executable, "-c", _LOAD], env=env, capture_output=True,
                              text=True, check=True).stdout.split()

    assert run() == ["0", "1"]
    assert run() == ["1", "0"]
    name = f"sweep_engine._run_cell_{jit.fingerprint(sweep_engine._run_cell)}-"
    assert [p.name.startswith(name) for p in tmp_path.rglob("*.nbi")] == [True]
