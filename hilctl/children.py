"""How hilctl starts its own processes (the loop, rig-sim, a recorder) and how they end with it.

Three rules, each learnt from a process left behind or a wrong module imported:

- a child runs ``python -P -m …``: ``-P`` keeps the current directory off ``sys.path``, so a
  folder named ``hilctl/``, ``drivers/`` or ``protocols/`` where the operator stands cannot
  shadow the installed package;
- a child calls :func:`die_with_parent` first thing: the kernel then signals it when the process
  that started it dies, even by SIGKILL, which no handler of the parent can do;
- one loop per data directory, and one service: :func:`lock_data_dir`, held for the loop's
  whole life. A service takes it before it starts anything and hands it to the loop it starts
  (an inherited descriptor of the same lock): two services started together on one directory
  cannot both pass a check and both start a loop; the second is refused at once.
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


def lock_data_dir(data_dir: Path, held_fd: int | None = None) -> int:
    """Take the data directory's lock (an exclusive ``flock``); the fd to keep open.

    The kernel drops the lock when the last process holding it ends, however it ends: a stale
    lock file never blocks the next loop. UserError (naming the holder) if another process
    holds it. ``held_fd``: the lock as the service that started this loop took it (inherited,
    the same open file), checked to be that lock and kept, not taken anew.
    """
    path = data_dir / LOCK_NAME
    if held_fd is not None:
        return _inherited_lock(path, held_fd)
    fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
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


def _inherited_lock(path: Path, fd: int) -> int:
    """``fd`` if it is the lock file at ``path`` and holds its lock (a second ``flock`` on the
    open file that holds it succeeds; on any other it would block)."""
    try:
        mine, theirs = os.fstat(fd), os.stat(path)
        same = (mine.st_dev, mine.st_ino) == (theirs.st_dev, theirs.st_ino)
        if same:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as exc:
        raise UserError(f"lock fd {fd}: not the held lock of {path} ({exc})") from None
    if not same:
        raise UserError(f"lock fd {fd}: not the lock file {path}")
    return fd


def _lock_holder(fd: int) -> str:
    os.lseek(fd, 0, os.SEEK_SET)
    pid = os.read(fd, 32).decode(errors="replace").strip()
    return f"pid {pid}" if pid.isdigit() else "another process"


def _held_message(data_dir: Path, holder: str) -> str:
    return (f"--data-dir {data_dir}: a service or loop ({holder}) is already running on it; "
            f"stop it first, or use another data directory")
