"""Real-time guarantees are not leaked: children start normal, release gives all back; the CPU
kept awake spins only when asked, at idle priority, and never outlives the loop."""

from __future__ import annotations

import os
import select
import subprocess
import sys
import time

import pytest

from hilctl.runtime.rt import CpuAwake, acquire_guarantees, release_guarantees


def test_release_gives_back_the_cpus_and_the_scheduler():
    before = os.sched_getaffinity(0)
    g = acquire_guarantees()
    try:
        if g.cpu is not None:
            assert os.sched_getaffinity(0) == {g.cpu}
    finally:
        release_guarantees(g)
    assert os.sched_getaffinity(0) == before
    assert os.sched_getscheduler(0) == os.SCHED_OTHER


def test_processes_the_loop_starts_are_not_real_time():
    g = acquire_guarantees()
    try:
        if not g.sched_fifo:
            pytest.skip(f"SCHED_FIFO refused here: {g.warnings}")
        child = subprocess.run([sys.executable, "-c", "import os; print(os.sched_getscheduler(0))"],
                               capture_output=True, text=True, check=True)
    finally:
        release_guarantees(g)
    assert int(child.stdout) == os.SCHED_OTHER


def _state(pid: int) -> str:
    """The process's scheduler state letter from /proc (R running, S sleeping, ...)."""
    with open(f"/proc/{pid}/stat") as f:
        return f.read().rsplit(")", 1)[1].split()[0]


def _until(condition, what: str, timeout_s: float = 60.0) -> None:
    """Wait for a condition another process brings about (bounded: a hang fails the test; the
    spinner runs at SCHED_IDLE, so on a loaded machine it may take seconds to be scheduled)."""
    end = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < end, f"timed out waiting for {what}"
        os.sched_yield()


def test_the_cpu_is_kept_awake_only_while_resumed_and_never_at_anyones_expense():
    cpu = max(os.sched_getaffinity(0))
    awake = CpuAwake(cpu)
    pid = awake.pid
    try:
        assert os.sched_getscheduler(pid) == os.SCHED_IDLE, "every other task pre-empts it"
        assert os.sched_getaffinity(pid) == {cpu}
        _until(lambda: _state(pid) == "S", "the spinner to wait, paused, for its first command")
        awake.resume()
        _until(lambda: _state(pid) == "R", "the spinner to spin")
        awake.pause()
        _until(lambda: _state(pid) == "S", "the spinner to stop spinning")
    finally:
        awake.close()
    assert awake.returncode == 0


def test_the_spinner_exits_with_the_process_that_started_it():
    parent = subprocess.run(
        [sys.executable, "-c", "import os; from hilctl.runtime.rt import CpuAwake\n"
         "a = CpuAwake(min(os.sched_getaffinity(0))); a.resume(); print(a.pid)\n"
         "os._exit(0)"], capture_output=True, text=True, check=True)
    pidfd = os.pidfd_open(int(parent.stdout))
    try:
        exited, _, _ = select.select([pidfd], [], [], 10.0)
    finally:
        os.close(pidfd)
    assert exited, "an orphaned spinner must not spin on"


@pytest.mark.parametrize("keep", [False, True])
def test_the_guarantees_say_whether_the_cpu_is_kept_awake(keep):
    g = acquire_guarantees(keep_cpu_awake=keep)
    try:
        d = g.as_dict()
        assert d["cpu_awake"] is (g.awake is not None) and "awake" not in d
        assert d["cpu_awake"] is (keep and g.cpu is not None)
    finally:
        release_guarantees(g)
    assert g.awake is None and not g.cpu_awake
