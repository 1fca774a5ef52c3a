"""How a sweep's jobs run: threads on a compiled kernel (built ahead of time or numba's JIT: it
runs without the GIL), forked processes on the interpreted one (it holds the GIL)."""

import concurrent.futures
import os
import subprocess
import sys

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


def test_jobs_on_a_kernel_that_releases_the_gil_run_as_threads(tmp_path, monkeypatch):
    """No worker process is started: starting one takes longer than a small grid does."""
    monkeypatch.setattr(sweep, "kernel_holds_gil", lambda: False)
    monkeypatch.setattr(concurrent.futures, "ProcessPoolExecutor", _refuse("process"))
    threaded = run_sweep(_spec(), tmp_path / "threads", jobs=2, progress=False)
    alone = run_sweep(_spec(), tmp_path / "one", jobs=1, progress=False)
    assert threaded.rows == alone.rows and len(alone.rows) == 4


def test_jobs_on_a_kernel_that_holds_the_gil_run_in_processes(tmp_path, monkeypatch):
    """Threads would run one at a time."""
    monkeypatch.setattr(sweep, "kernel_holds_gil", lambda: True)
    monkeypatch.setattr(sweep, "ThreadPoolExecutor", _refuse("thread"))
    result = run_sweep(_spec(), tmp_path / "processes", jobs=2, progress=False)
    alone = run_sweep(_spec(), tmp_path / "one", jobs=1, progress=False)
    assert result.rows == alone.rows and len(alone.rows) == 4


#: Runs a 60 s cell in a thread while this one asks, at each hand-over of the GIL, whether the
#: cell is still running: the switch interval is so long that the GIL changes hands only when a
#: thread gives it up, so the question is answered "yes" only if the kernel gave it up.
_BESIDE = """
import sys, threading, time
from hilctl.offline import sweep_engine as se
from hilctl.virtual_env.params import Trial
kind, trial = se.load_kernel(), Trial(duration_s=60.0)
args = (*se.cell_constants(trial), *se._buffers(trial))
sys.setswitchinterval(1000.0)
state = {"started": False, "done": False}
def run():
    state["started"] = True
    se._KERNEL(*args)  # nothing between the flags but the kernel's call
    state["done"] = True
cell = threading.Thread(target=run)
cell.start()
beside = 0
while not state["done"]:
    time.sleep(0)  # gives the GIL up
    beside += state["started"] and not state["done"]
cell.join()
print(kind.value, beside > 0, se.kernel_holds_gil())
"""


@pytest.mark.skipif(not sweep_engine.COMPILED, reason="numba is not compiling here")
@pytest.mark.parametrize(("env", "kind"),
                         [({}, "ahead-of-time"), ({"HILCTL_KERNEL": "jit"}, "jit")])
def test_a_compiled_kernel_lets_other_threads_run_and_says_so(env, kind):
    environ = {k: v for k, v in os.environ.items() if k != "HILCTL_KERNEL"}
    out = subprocess.run([sys.executable, "-c", _BESIDE], env={**environ, **env},
                         capture_output=True, text=True, check=True).stdout.split()
    assert out == [kind, "True", "False"]
