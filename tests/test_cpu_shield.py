"""The CPU shield moves other tasks off the loop's CPU for a trial and gives every one its mask
back: those it moved, and those they started meanwhile, also when the loop is killed; a task
pinned there, or one that chose its own mask, is left alone."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from hilctl.runtime import cpu_shield
from hilctl.runtime.cpu_shield import CpuShield
from hilctl.runtime.rt import acquire_guarantees, release_guarantees

CPUS = frozenset(os.sched_getaffinity(0))
pytestmark = pytest.mark.skipif(len(CPUS) < 2, reason="a shield needs another CPU to move to")
LOOP_CPU = max(CPUS)

#: A child that, for each line on stdin, does what it says and answers with a task id:
#: "thread" starts a thread (its tid), "child" starts a process (its pid), "pin CPU" pins itself.
_CHILD = """
import os, subprocess, sys, threading
for line in sys.stdin:
    cmd, *arg = line.split()
    if cmd == "thread":
        t = threading.Thread(target=threading.Event().wait, daemon=True)
        t.start()
        print(t.native_id, flush=True)
    elif cmd == "child":
        p = subprocess.Popen([sys.executable, "-c", "import sys; sys.stdin.read()"],
                             stdin=subprocess.PIPE)
        print(p.pid, flush=True)
    elif cmd == "pin":
        os.sched_setaffinity(0, {int(arg[0])})
        print(os.getpid(), flush=True)
"""


@pytest.fixture
def child():
    proc = subprocess.Popen([sys.executable, "-c", _CHILD], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True)
    proc.ask = lambda line: (proc.stdin.write(line + "\n"), proc.stdin.flush(),
                             int(proc.stdout.readline()))[2]
    try:
        yield proc
    finally:
        proc.kill()
        proc.wait()


def _mask(tid: int) -> frozenset[int]:
    return frozenset(os.sched_getaffinity(tid))


def test_a_task_is_moved_off_the_cpu_for_the_trial_and_back_after(child):
    assert _mask(child.pid) == CPUS
    shield = CpuShield(LOOP_CPU)
    shield.engage()
    try:
        assert _mask(child.pid) == CPUS - {LOOP_CPU}
        assert shield.tasks_moved >= 1 and shield.tasks_refused == 0
    finally:
        shield.lift()
    assert _mask(child.pid) == CPUS
    assert not shield.engaged


def test_threads_and_processes_started_under_the_shield_get_the_full_mask_back(child):
    shield = CpuShield(LOOP_CPU)
    shield.engage()
    try:
        thread, grandchild = child.ask("thread"), child.ask("child")
        assert _mask(thread) == _mask(grandchild) == CPUS - {LOOP_CPU}, "they inherit it"
    finally:
        shield.lift()
    assert _mask(thread) == _mask(grandchild) == CPUS


def _until(condition, what: str, timeout_s: float = 60.0) -> None:
    """Wait for what another process brings about (bounded: a hang fails the test)."""
    end = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < end, f"timed out waiting for {what}"
        os.sched_yield()


def test_a_killed_loop_leaves_nothing_narrowed(child):
    loop = subprocess.Popen(
        [sys.executable, "-c", "import sys\nfrom hilctl.runtime.cpu_shield import CpuShield\n"
         f"CpuShield({LOOP_CPU}).engage()\nprint('engaged', flush=True)\nsys.stdin.read()"],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert loop.stdout.readline() == "engaged\n"
        assert _mask(child.pid) == CPUS - {LOOP_CPU}
    finally:
        loop.send_signal(signal.SIGKILL)
        loop.wait()
    _until(lambda: _mask(child.pid) == CPUS, "the guard to give the mask back")
    assert _mask(os.getpid()) == CPUS


def test_a_dead_guard_leaves_the_lifting_to_the_shield(child):
    shield = CpuShield(LOOP_CPU)
    shield.engage()
    try:
        assert _mask(child.pid) == CPUS - {LOOP_CPU}
        shield._guard.kill()  # the one process that would give the masks back
        shield._guard.wait()
    finally:
        shield.lift()
    assert _mask(child.pid) == CPUS


def test_a_task_pinned_to_the_cpu_alone_is_left_there(child):
    child.ask(f"pin {LOOP_CPU}")
    shield = CpuShield(LOOP_CPU)
    shield.engage()
    try:
        assert _mask(child.pid) == {LOOP_CPU}
    finally:
        shield.lift()
    assert _mask(child.pid) == {LOOP_CPU}


def test_a_task_that_chose_its_own_mask_under_the_shield_keeps_it(child):
    shield = CpuShield(LOOP_CPU)
    shield.engage()
    try:
        child.ask(f"pin {LOOP_CPU}")
    finally:
        shield.lift()
    assert _mask(child.pid) == {LOOP_CPU}


def test_a_task_that_may_not_be_moved_is_counted_not_moved(child, monkeypatch):
    real = os.sched_setaffinity

    def refuse_the_child(tid, mask):
        if tid == child.pid:
            raise PermissionError(1, "Operation not permitted")
        real(tid, mask)

    monkeypatch.setattr(cpu_shield.os, "sched_setaffinity", refuse_the_child)
    shield = CpuShield(LOOP_CPU)
    shield.engage()
    try:
        assert shield.tasks_refused >= 1
        assert _mask(child.pid) == CPUS
    finally:
        shield.lift()


def test_the_loops_own_process_is_not_moved():
    before = _mask(os.getpid())
    shield = CpuShield(min(before))
    shield.engage()
    try:
        assert _mask(os.getpid()) == before
    finally:
        shield.lift()


@pytest.mark.parametrize("requested", [True, False])
def test_the_guarantees_say_whether_the_cpu_is_shielded(requested):
    g = acquire_guarantees(shield_cpu=requested)
    try:
        assert g.as_dict()["cpu_shielded"] is (requested and g.cpu is not None)
        assert "shield" not in g.as_dict()
    finally:
        release_guarantees(g)
    assert not g.cpu_shielded
