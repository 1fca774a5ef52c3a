"""Every other task off the loop's CPU while a trial runs, and back after: ``tuna --isolate``,
for the length of one trial.

Why: on a machine whose other CPU-bound work may also run on the loop's CPU, the loop is late
in bursts. Measured on the 2-vCPU VM under the soak's load (two CPU-bound processes, one forking,
one writing to disk: ``bench/soak_load.py``): with that load free to run on both vCPUs, the host
took 13 % of the loop's vCPU away (its steal time) and a bare SCHED_FIFO waiter woke more than
400 µs late on 4,000 of 30,000 ticks; with the same load kept on the other vCPU, on 2–40, and a
whole trial's overruns fell from 370–570 to 44–67 (docs/reliability.md). The kernel here also
runs in the ``none`` preemption mode, so a task's system call on the loop's CPU runs to its end
before the loop does. ``isolcpus=`` on a bench's kernel command line does this for good; the
shield does it without a reboot, only while a trial runs.

What is moved: every task allowed on the loop's CPU and on others, its CPU taken from its mask.
What stays: kernel threads, the loop's own process, and tasks pinned to the loop's CPU alone
(a :class:`~hilctl.runtime.rt.CpuAwake` spinner). A task the system will not let this process
move (another user's, without ``CAP_SYS_NICE``) is counted and reported. Lifting the shield
gives each moved task its mask back, and so the tasks they started meanwhile, which inherited
the narrowed one.

Nothing stays narrowed when the loop dies: before each move the shield tells a guard process
(``python -m hilctl.runtime.cpu_shield``, in a session of its own, deaf to the terminal's
signals) what it is about to do, and the guard gives the masks back when its pipe from the loop
closes, whether the loop lifted the shield or was killed. Lifting is always the guard's work, so
the one way back is the one that is tested.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from typing import IO

from hilctl.children import python_argv
from hilctl.procfs import PROC, processes, stat_fields

log = logging.getLogger(__name__)
#: A guard gives a few hundred masks back in milliseconds; one that takes this long is stuck.
_GUARD_TIMEOUT_S = 10.0
_PF_KTHREAD = 0x00200000  # the task flag of a kernel thread (include/linux/sched.h)
_CLOCK_TICKS = os.sysconf("SC_CLK_TCK")


@dataclass(frozen=True)
class _Task:
    tid: int
    creator: int  # the task that started it: its process's leader for a thread, else its parent
    started_ticks: int  # since boot; with the tid, tells a task from a later one reusing its id
    kernel_thread: bool


@dataclass(frozen=True)
class _Move:
    started_ticks: int
    before: frozenset[int]
    after: frozenset[int]


class CpuShield:
    """Keeps other tasks off ``cpu`` between :meth:`engage` and :meth:`lift`."""

    def __init__(self, cpu: int) -> None:
        self.cpu = cpu
        self.tasks_refused = 0
        self._guard: subprocess.Popen | None = None
        self._engaged_ticks = 0
        self._moves: dict[int, _Move] = {}  # what the guard was told, for a guard that died

    @property
    def engaged(self) -> bool:
        return self._guard is not None

    @property
    def tasks_moved(self) -> int:
        return len(self._moves)

    def as_dict(self) -> dict:
        return {"cpu": self.cpu, "tasks_moved": self.tasks_moved,
                "tasks_refused": self.tasks_refused}

    def engage(self) -> None:
        """Move every movable task off the CPU; what was refused is in ``tasks_refused``.
        Without a guard (it cannot start, or it died) nothing is moved, or all is moved back."""
        self.lift()
        self._moves, self.tasks_refused = {}, 0
        self._engaged_ticks = _boot_ticks()
        try:
            guard = subprocess.Popen(
                python_argv(__name__), stdin=subprocess.PIPE, stdout=subprocess.DEVNULL,
                start_new_session=True)
        except OSError as exc:
            log.warning("CPU %d not shielded: its guard did not start (%s)", self.cpu, exc)
            return
        self._guard = guard
        assert guard.stdin is not None
        try:
            guard.stdin.write(f"{self._engaged_ticks}\n".encode())
            self._move_all(guard.stdin)
        except BrokenPipeError:
            log.warning("CPU %d not shielded: its guard died", self.cpu)
            self.lift()

    def _move_all(self, tell: IO[bytes]) -> None:
        for task in _tasks(exclude_process=os.getpid()):
            if task.kernel_thread:
                continue
            before = _affinity(task.tid)
            if before is None or self.cpu not in before or len(before) == 1:
                continue
            move = _Move(task.started_ticks, before, before - {self.cpu})
            # said before it is done: a loop killed between the two leaves nothing narrowed
            tell.write(f"{task.tid} {move.started_ticks} {_cpus(move.before)} "
                       f"{_cpus(move.after)}\n".encode())
            tell.flush()
            try:
                os.sched_setaffinity(task.tid, move.after)
            except PermissionError:
                self.tasks_refused += 1
            except OSError:  # gone meanwhile, or a mask the system keeps for itself
                continue
            else:
                self._moves[task.tid] = move

    def lift(self) -> None:
        """Have the guard give every mask back, and wait until it has; if it cannot (it died,
        or hangs), give them back here."""
        guard, self._guard = self._guard, None
        if guard is None:
            return
        assert guard.stdin is not None
        with contextlib.suppress(BrokenPipeError):
            guard.stdin.close()
        try:
            returncode = guard.wait(_GUARD_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            guard.kill()
            returncode = guard.wait()
        if returncode != 0:
            give_back(self._engaged_ticks, self._moves)


def give_back(engaged_ticks: int, moves: dict[int, _Move]) -> None:
    """Give each moved task its mask back, and its own to each task one of them started since
    (in the order they started, so a grandchild finds its parent's); a task that changed its
    mask itself keeps it."""
    restore: dict[int, tuple[frozenset[int], frozenset[int]]] = {}  # tid: (narrowed, before)
    tasks = sorted(_tasks(exclude_process=os.getpid()), key=lambda t: (t.started_ticks, t.tid))
    for task in tasks:
        now = _affinity(task.tid)
        move = moves.get(task.tid)
        if move is not None and move.started_ticks == task.started_ticks:
            if now == move.after:
                restore[task.tid] = (move.after, move.before)
        elif task.started_ticks >= engaged_ticks and task.creator in restore:
            narrowed, before = restore[task.creator]
            if now == narrowed:
                restore[task.tid] = (narrowed, before)
    for tid, (_, before) in restore.items():
        with contextlib.suppress(OSError):
            os.sched_setaffinity(tid, before)


def _run_guard() -> None:
    """The guard: read what the shield moves until the pipe closes, then give it all back."""
    for signum in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(signum, signal.SIG_IGN)
    lines = sys.stdin.buffer.read().decode().splitlines()
    if not lines:
        return
    moves = {}
    for line in lines[1:]:
        tid, started, before, after = line.split()
        moves[int(tid)] = _Move(int(started), _parse_cpus(before), _parse_cpus(after))
    give_back(int(lines[0]), moves)


def _cpus(mask: frozenset[int]) -> str:
    return ",".join(map(str, sorted(mask)))


def _parse_cpus(text: str) -> frozenset[int]:
    return frozenset(int(c) for c in text.split(","))


def _boot_ticks() -> int:
    """Now, in the clock ticks since boot that a task's start time is given in."""
    return int(time.clock_gettime(time.CLOCK_BOOTTIME) * _CLOCK_TICKS)


def _affinity(tid: int) -> frozenset[int] | None:
    try:
        return frozenset(os.sched_getaffinity(tid))
    except OSError:
        return None


def _tasks(exclude_process: int) -> list[_Task]:
    """Every thread of every process but ``exclude_process``'s, as ``/proc`` lists them now."""
    found = []
    for leader, _ in processes():
        if leader == exclude_process:
            continue
        try:
            tids = [int(t.name) for t in (PROC / str(leader) / "task").iterdir()]
        except OSError:  # exited meanwhile
            continue
        for tid in tids:
            fields = stat_fields(PROC / str(leader) / "task" / str(tid) / "stat")
            if fields is None:
                continue
            parent, flags, started = int(fields[1]), int(fields[6]), int(fields[19])
            found.append(_Task(tid, leader if tid != leader else parent, started,
                               bool(flags & _PF_KTHREAD)))
    return found


if __name__ == "__main__":
    _run_guard()
