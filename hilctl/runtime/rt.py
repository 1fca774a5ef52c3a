"""Real-time primitives for the loop process: absolute-deadline waits and process guarantees.

The wait sleeps with ``clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)`` until shortly before the
deadline, then spins on the same clock: a plain sleep is ≈ 63 µs late with millisecond tails here,
sleep-then-spin under SCHED_FIFO is late by well under 20 µs at p99.9
(docs/design/architecture.md). Spinning only
the last ``spin_ns`` keeps the loop far below the kernel's 95 % real-time throttle.

Guarantees (SCHED_FIFO, CPU affinity, ``mlockall``, a frozen and disabled garbage collector) are
requested, never assumed: each one that the system refuses is reported, so a trial's metadata says
what it actually ran with. The processes the loop starts (a recorder per trial) must not share
them: real-time priority is reset on fork, and :func:`leave_cpu` moves a child off the loop's CPU.
While a trial runs, :class:`~hilctl.runtime.cpu_shield.CpuShield` keeps every other task off the
loop's CPU, and :class:`CpuAwake` (opt-in) keeps that CPU from going idle (a VM guest's idle vCPU
wakes late).
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import gc
import os
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field, replace

from hilctl.runtime.cpu_shield import CpuShield

CLOCK_MONOTONIC = 1
TIMER_ABSTIME = 1
MCL_CURRENT, MCL_FUTURE = 1, 2
_NS = 1_000_000_000
#: The spin's idle work stops this long before the deadline, so that one more round of it (a
#: read that found bytes: ≈ 10 µs) does not make the tick start late.
IDLE_MARGIN_NS = 15_000


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


_libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
_clock_nanosleep = getattr(_libc, "clock_nanosleep", None)


def monotonic_ns() -> int:
    """CLOCK_MONOTONIC, the clock every deadline is on."""
    return time.monotonic_ns()


class DeadlineWaiter:
    """Waits for absolute CLOCK_MONOTONIC deadlines: sleep, then spin the last ``spin_ns``."""

    __slots__ = ("_ts", "spin_ns")

    def __init__(self, spin_ns: int = 100_000) -> None:
        self.spin_ns = spin_ns
        self._ts = _Timespec()

    def __call__(self) -> int:
        """Now, on the deadlines' clock."""
        return time.monotonic_ns()

    def wait_until(self, deadline_ns: int, idle: Callable[[], None] | None = None) -> int:
        """Return the wake time (ns); it is never before ``deadline_ns``.

        ``idle`` is called over and over while the waiter spins, until ``IDLE_MARGIN_NS``
        before the deadline: work the next tick would otherwise start with (taking in what the
        rig has sent), done in time the loop spends waiting anyway.
        """
        sleep_until = deadline_ns - self.spin_ns
        now = time.monotonic_ns()
        if now < sleep_until:
            if _clock_nanosleep is not None:
                self._ts.tv_sec, self._ts.tv_nsec = divmod(sleep_until, _NS)
                _clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, ctypes.byref(self._ts), None)
            else:  # pragma: no cover - non-Linux fallback
                time.sleep((sleep_until - now) / _NS)
        now = time.monotonic_ns()
        if idle is not None:
            idle_until = deadline_ns - IDLE_MARGIN_NS
            while now < idle_until:
                idle()
                now = time.monotonic_ns()
        while now < deadline_ns:
            now = time.monotonic_ns()
        return now


class VirtualClock:
    """A clock that jumps to each deadline instead of waiting for it.

    For a lock-step plant (the in-process rig emulator, advanced one tick per read) the loop
    needs no wall clock: with this clock a trial runs as fast as the CPU allows, every tick
    exactly on time, and the results are deterministic.
    """

    __slots__ = ("now_ns",)

    def __init__(self) -> None:
        self.now_ns = 0

    def __call__(self) -> int:
        return self.now_ns

    def wait_until(self, deadline_ns: int, idle: Callable[[], None] | None = None) -> int:
        """Jump to the deadline; ``idle`` is not called (a lock-step rig moves only when read)."""
        self.now_ns = max(self.now_ns, deadline_ns)
        return self.now_ns


@dataclass
class Guarantees:
    """What the loop process actually got; recorded in every trial's metadata."""

    sched_fifo: bool = False
    priority: int = 0
    cpu: int | None = None
    mlockall: bool = False
    gc_frozen: bool = False
    warnings: list[str] = field(default_factory=list)
    previous_cpus: list[int] | None = field(default=None, repr=False)  # restored on release
    awake: CpuAwake | None = field(default=None, repr=False)
    shield: CpuShield | None = field(default=None, repr=False)

    @property
    def full(self) -> bool:
        return self.sched_fifo and self.mlockall and self.gc_frozen and self.cpu is not None

    @property
    def cpu_awake(self) -> bool:
        """The loop's CPU is kept from idling while a trial runs (:class:`CpuAwake`)."""
        return self.awake is not None

    @property
    def cpu_shielded(self) -> bool:
        """Other tasks are moved off the loop's CPU while a trial runs (:class:`CpuShield`)."""
        return self.shield is not None

    def as_dict(self) -> dict:
        d = asdict(replace(self, awake=None, shield=None))
        del d["previous_cpus"], d["awake"], d["shield"]
        return {**d, "cpu_awake": self.cpu_awake, "cpu_shielded": self.cpu_shielded,
                "full": self.full}


def acquire_guarantees(priority: int = 80, cpu: int | None = None, realtime: bool = True,
                       keep_cpu_awake: bool = False, shield_cpu: bool = True) -> Guarantees:
    """Ask for real-time scheduling, a pinned CPU and locked memory; report what was refused.

    ``cpu`` defaults to the last CPU this process may run on (the first is busiest with
    interrupts). ``realtime=False`` asks for nothing (tests, replay) and says so.
    ``keep_cpu_awake`` readies a :class:`CpuAwake` for the pinned CPU (opt-in: see there);
    ``shield_cpu`` a :class:`CpuShield`, when there is another CPU for the other tasks.
    """
    g = Guarantees()
    if realtime:
        try:
            allowed = sorted(os.sched_getaffinity(0))
            target = allowed[-1] if cpu is None else cpu
            os.sched_setaffinity(0, {target})
            g.cpu, g.previous_cpus = target, allowed
        except (OSError, AttributeError) as exc:
            g.warnings.append(f"CPU affinity refused: {exc}")
        try:  # children start at normal priority, not as a second FIFO task beside the loop
            os.sched_setscheduler(0, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK,
                                  os.sched_param(priority))
            g.sched_fifo, g.priority = True, priority
        except (OSError, AttributeError) as exc:
            g.warnings.append(f"SCHED_FIFO priority {priority} refused: {exc}")
        if _libc.mlockall(MCL_CURRENT | MCL_FUTURE) == 0:
            g.mlockall = True
        else:
            g.warnings.append(f"mlockall refused: {os.strerror(ctypes.get_errno())}")
        if keep_cpu_awake and g.cpu is not None:
            try:
                g.awake = CpuAwake(g.cpu)
            except OSError as exc:
                g.warnings.append(f"cannot keep CPU {g.cpu} awake: {exc}")
        if shield_cpu and g.cpu is not None and g.previous_cpus and len(g.previous_cpus) > 1:
            g.shield = CpuShield(g.cpu)
    else:
        g.warnings.append("real-time scheduling not requested")
    return g


def pinned_cpu() -> int | None:
    """The one CPU this process is pinned to (the loop's, after :func:`acquire_guarantees`), or
    None when it may run on several."""
    allowed = os.sched_getaffinity(0)
    return next(iter(allowed)) if len(allowed) == 1 else None


def leave_cpu(cpu: int) -> None:
    """Run on every CPU but ``cpu``, if there is another: a child of the loop inherits its
    pinning, and a recorder's writes on the loop's CPU delay the loop's wake-ups."""
    others = set(range(os.cpu_count() or 1)) - {cpu}
    with contextlib.suppress(OSError):  # none of the others is in our cpuset: stay
        os.sched_setaffinity(0, others)


def release_guarantees(g: Guarantees) -> None:
    """Back to normal scheduling and the CPUs it had, when the process stops being real-time."""
    if g.shield is not None:
        g.shield.lift()
        g.shield = None
    if g.awake is not None:
        g.awake.close()
        g.awake = None
    if g.previous_cpus is not None:
        with contextlib.suppress(OSError):
            os.sched_setaffinity(0, g.previous_cpus)
        g.cpu = g.previous_cpus = None
    if g.sched_fifo:
        with contextlib.suppress(OSError):
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        g.sched_fifo = False
    if g.mlockall:
        _libc.munlockall()
        g.mlockall = False


@contextlib.contextmanager
def collector_paused(g: Guarantees) -> Iterator[None]:
    """No garbage collection during a trial: everything alive now is frozen out of its reach."""
    gc.collect()
    gc.freeze()
    gc.disable()
    g.gc_frozen = True
    try:
        yield
    finally:
        gc.enable()
        gc.unfreeze()
        g.gc_frozen = False


#: The spinner's program: wait for a byte on stdin; b"1" spins until the next byte, b"0" waits
#: again, b"q" or end of file (the parent closed the pipe, or died) exits.
_SPINNER = """
import os, select
while (cmd := os.read(0, 1)) and cmd != b"q":
    if cmd == b"1":
        while not select.select([0], [], [], 0)[0]:
            pass
"""


class CpuAwake:
    """Keeps one CPU from going idle while resumed: a SCHED_IDLE process spinning on it.

    An idle vCPU of a VM guest halts and goes back to the host, and the timer that ends the
    loop's sleep then reaches it late. This guest polls no time before halting
    (``haltpoll.guest_halt_poll_ns=0``): a bare sleep-and-spin waiter at SCHED_FIFO woke with
    p99.9 0.7–7.2 ms here; with a SCHED_IDLE task spinning on its CPU, 5–189 µs. Such a task
    takes time from nothing (every other task pre-empts it); it only keeps the vCPU running:
    ``idle=poll`` for one CPU, from user space. It costs that CPU's idle time, so it spins only
    between :meth:`resume` and :meth:`pause` (a trial), and exits with its parent.

    Opt-in (``--keep-cpu-awake``): under heavy load (a browser beside the service, a test
    suite) the tty's flush worker then waited more than the 50 ms a setpoint may be late,
    faulting the trial; likely because a CPU that never idles never pulls waiting tasks from
    the other one.
    """

    def __init__(self, cpu: int) -> None:
        self.cpu = cpu
        self.returncode: int | None = None
        read_end, self._commands = os.pipe()  # both close-on-exec; the child's stdin is a dup
        try:  # a FIFO parent's child would start at FIFO (posix_spawn cannot ask for IDLE)
            self.pid = os.posix_spawn(
                sys.executable, [sys.executable, "-S", "-c", _SPINNER], os.environ,
                file_actions=[(os.POSIX_SPAWN_DUP2, read_end, 0)],
                scheduler=(os.SCHED_OTHER, os.sched_param(0)))
        except OSError:
            os.close(self._commands)
            raise
        finally:
            os.close(read_end)
        try:
            os.sched_setscheduler(self.pid, os.SCHED_IDLE, os.sched_param(0))
            os.sched_setaffinity(self.pid, {cpu})
        except OSError:
            self.close()
            raise

    def resume(self) -> None:
        os.write(self._commands, b"1")

    def pause(self) -> None:
        os.write(self._commands, b"0")

    def close(self) -> None:
        if self.returncode is not None:
            return
        with contextlib.suppress(OSError):
            os.write(self._commands, b"q")
        os.close(self._commands)
        self.returncode = os.waitstatus_to_exitcode(os.waitpid(self.pid, 0)[1])


@contextlib.contextmanager
def cpu_kept_awake(g: Guarantees) -> Iterator[None]:
    """The loop's CPU spun at idle priority for the duration (when :class:`CpuAwake` runs)."""
    if g.awake is None:
        yield
        return
    g.awake.resume()
    try:
        yield
    finally:
        g.awake.pause()


@contextlib.contextmanager
def cpu_shielded(g: Guarantees) -> Iterator[CpuShield | None]:
    """The other tasks kept off the loop's CPU for the duration (when :class:`CpuShield` is
    ready); yields the shield, which counts what it moved and what it was refused."""
    if g.shield is None:
        yield None
        return
    g.shield.engage()
    try:
        yield g.shield
    finally:
        g.shield.lift()
