"""Reading a tty without waiting for bytes that are still on their way.

When a tty's line discipline holds nothing yet, both ``poll`` and a non-blocking ``read`` wait
for the kernel's flush worker to finish moving the writer's newest bytes (``n_tty_poll`` and
``n_tty_read`` call ``tty_buffer_flush_work``). That worker runs at normal priority on a busy
CPU, so the wait is tens to hundreds of µs: on this VM it was the whole p99.9 of a tick's I/O.
``FIONREAD`` counts what has already arrived without waiting for anything, so a read sized by
it never stalls; bytes in flight are read on the next call.
"""

from __future__ import annotations

import array
import fcntl
import os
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
