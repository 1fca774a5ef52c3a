"""How hilctl starts its own processes (the loop, rig-sim, a recorder) and how they end with it.

Three rules, each learnt from a process left behind or a wrong module imported:

- a child runs ``python -P -m …``: ``-P`` keeps the current directory off ``sys.path``, so a
  folder named ``hilctl/``, ``drivers/`` or ``protocols/`` where the operator stands cannot
  shadow the installed package;
- a child calls :func:`die_with_parent` first thing: the kernel then signals it when the process
  that started it dies, even by SIGKILL, which no handler of the parent can do;
- one loop per data directory: :func:`lock_data_dir`, held for the loop's whole life, and
  :func:`check_data_dir_free` for a service before it starts one.
"""

from __future__ import annotations

import ctypes
import errno
import fcntl
import os
import signal
import sys
from collections.abc import Callable
from pathlib import Path

from hilctl.errors import UserError

#: The pid of the process that started this one, as it said (``os.getppid()`` cannot tell a
#: parent that died before the child looked from a living one).
PARENT_PID_ENV = "HILCTL_PARENT_PID"
_PR_SET_PDEATHSIG = 1
LOCK_NAME = "loop.lock"


def python_argv(module: str, *args: str) -> list[str]:
    """The command line that runs ``module`` in this interpreter, immune to the cwd."""
    return [sys.executable, "-P", "-m", module, *args]


def child_env() -> dict[str, str]:
    """The environment for a child: ours, plus our pid for its :func:`die_with_parent`."""
    return {**os.environ, PARENT_PID_ENV: str(os.getpid())}


def die_with_parent(on_death: Callable[[int, object], None] | None = None) -> None:
    """Have the kernel send SIGHUP to this process when its parent dies (Linux only).

    ``on_death`` handles it; by default the first SIGHUP stops the process like Ctrl-C (a
    KeyboardInterrupt: the rig made safe, the trial's file finished). The kernel signals once
    per thread of a dying parent, so the default handler ignores the later ones: they would
    break off that finishing. If the parent named in :data:`PARENT_PID_ENV` is already gone,
    the signal is sent at once. Elsewhere than Linux this does nothing: the children's own
    checks of their parent remain.
    """
    if not sys.platform.startswith("linux"):
        return
    signal.signal(signal.SIGHUP, on_death or _interrupt_once)
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGHUP), 0, 0, 0) != 0:
        raise OSError(ctypes.get_errno(), "prctl(PR_SET_PDEATHSIG)")
    expected = os.environ.get(PARENT_PID_ENV)
    if expected is not None and os.getppid() != int(expected):
        os.kill(os.getpid(), signal.SIGHUP)


def _interrupt_once(_signum: int, _frame: object) -> None:
    signal.signal(signal.SIGHUP, signal.SIG_IGN)
    raise KeyboardInterrupt


def lock_data_dir(data_dir: Path) -> int:
    """Take the data directory's loop lock (an exclusive ``flock``); the fd to keep open.

    The kernel drops the lock when the process ends, however it ends: a stale lock file never
    blocks the next loop. UserError (naming the holder) if another loop holds it.
    """
    fd = os.open(data_dir / LOCK_NAME, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as exc:
        holder = _lock_holder(fd)
        os.close(fd)
        if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN):
            raise
        raise UserError(_held_message(data_dir, holder)) from None
    os.ftruncate(fd, 0)
    os.write(fd, f"{os.getpid()}\n".encode())
    return fd


def check_data_dir_free(data_dir: Path) -> None:
    """UserError if a loop holds ``data_dir`` (a service must not start a second one there)."""
    path = data_dir / LOCK_NAME
    if not path.exists():
        return
    fd = os.open(path, os.O_RDONLY | os.O_CLOEXEC)
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        raise UserError(_held_message(data_dir, _lock_holder(fd))) from None
    finally:
        os.close(fd)


def _lock_holder(fd: int) -> str:
    os.lseek(fd, 0, os.SEEK_SET)
    pid = os.read(fd, 32).decode(errors="replace").strip()
    return f"pid {pid}" if pid.isdigit() else "another process"


def _held_message(data_dir: Path, holder: str) -> str:
    return (f"--data-dir {data_dir}: a loop ({holder}) is already running on it; stop that "
            f"service first, or use another data directory")
