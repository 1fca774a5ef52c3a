"""Reading a tty, or a TCP link, without waiting for bytes that are still on their way.

When a tty's line discipline holds nothing yet, both ``poll`` and a non-blocking ``read`` wait
for the kernel's flush worker to finish moving the writer's newest bytes (``n_tty_poll`` and
``n_tty_read`` call ``tty_buffer_flush_work``). That worker runs at normal priority on a busy
CPU, so the wait is tens to hundreds of µs: on this VM it was the whole p99.9 of a tick's I/O.
``FIONREAD`` counts what has already arrived without waiting for anything, so a read sized by
it never stalls; bytes in flight are read on the next call.

A TCP socket on loopback has no such worker: the writer's ``send`` puts the bytes in the
reader's queue itself, so one non-blocking ``read`` is the whole cost. :func:`reader_for` picks
the reader the descriptor needs.
"""

from __future__ import annotations

import array
import errno
import fcntl
import os
import stat
import termios


class TtyReader:
    """Non-waiting reads of one tty descriptor (an SLCAN adapter, a stimulator, a pty master)."""

    __slots__ = ("_fd", "_waiting")

    def __init__(self, fd: int) -> None:
        self._fd = fd
        self._waiting = array.array("i", [0])

    def read(self, limit: int = 65536) -> bytes:
        """The bytes that have arrived, at most ``limit``; ``b""`` at once if none have.

        A hung-up tty (the device unplugged, the pty's other end closed) raises ``OSError``
        (EIO): the caller decides what a lost link means.
        """
        fcntl.ioctl(self._fd, termios.FIONREAD, self._waiting)
        if not self._waiting[0]:
            return b""
        try:
            return os.read(self._fd, min(self._waiting[0], limit))
        except BlockingIOError:
            return b""


class SocketReader:
    """Non-waiting reads of one non-blocking stream socket, with a tty's hang-up semantics."""

    __slots__ = ("_fd",)

    def __init__(self, fd: int) -> None:
        self._fd = fd

    def read(self, limit: int = 65536) -> bytes:
        """The bytes that have arrived, at most ``limit``; ``b""`` at once if none have.

        The peer's close raises ``OSError`` (EIO), as a hung-up tty does, so that callers tell
        a lost link from a quiet one the same way on both.
        """
        try:
            data = os.read(self._fd, limit)
        except BlockingIOError:
            return b""
        if not data:
            raise OSError(errno.EIO, "connection closed by the peer")
        return data


def reader_for(fd: int) -> TtyReader | SocketReader:
    """The non-waiting reader for ``fd``: a socket's, or a tty's (anything else)."""
    return SocketReader(fd) if stat.S_ISSOCK(os.fstat(fd).st_mode) else TtyReader(fd)
