"""How a sweep's jobs run: threads on the loaded kernel when it is compiled, processes when not."""

import pytest

from hilctl.offline import sweep, sweep_engine
from hilctl.offline.sweep import SweepSpec, run_sweep


def _spec() -> SweepSpec:
    return SweepSpec({"gain": [1.0, 4.0], "offset": [0.01, 0.1], "delay_ms": [0.0],
                      "initial_height_m": [1.3]}, 2.0, {})


def _refuse(kind: str):
    def refuse(*args, **kwargs):
        raise AssertionError(f"a {kind} pool was started")
    return refuse


@pytest.mark.skipif(not sweep_engine.COMPILED, reason="the compiled engine's threads")
def test_a_compiled_sweep_runs_its_jobs_as_threads_on_the_loaded_kernel(tmp_path, monkeypatch):
    """The kernel runs without the GIL: no worker process is started (each would import numba
    and load the kernel again, which takes longer than a small grid does)."""
    monkeypatch.setattr(sweep, "ProcessPoolExecutor", _refuse("process"))
    threaded = run_sweep(_spec(), tmp_path / "threads", jobs=2, progress=False)
    alone = run_sweep(_spec(), tmp_path / "one", jobs=1, progress=False)
    assert threaded.rows == alone.rows and len(alone.rows) == 4


def test_an_interpreted_sweep_runs_its_jobs_in_processes(tmp_path, monkeypatch):
    """Interpreted, the kernel holds the GIL: threads would run one at a time."""
    monkeypatch.setattr(sweep, "COMPILED", False)
    monkeypatch.setattr(sweep, "ThreadPoolExecutor", _refuse("thread"))
    result = run_sweep(_spec(), tmp_path, jobs=2, progress=False)
    assert len(result.rows) == 4
