"""Real-time guarantees are not leaked: children start normal, release gives all back."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from hilctl.rt import acquire_guarantees, release_guarantees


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
