"""Pseudo-terminals that ``hilctl rig-sim`` serves its devices on.

The slave side is put in raw mode at creation (no echo, no CR→LF translation: SLCAN ends lines
with CR) and kept open by the emulator, so a client can close and reopen the port without the
master seeing a hang-up. Writes never block: bytes the pty cannot take are dropped and counted,
as a USB adapter drops frames when its host stops reading. Reads ask ``poll`` first: a tty read
that finds nothing delivered yet waits for the kernel's flush worker of the writer's CPU, and the
writer here is the loop, whose CPU that worker gets only when the loop sleeps.
"""

from __future__ import annotations

import os
import select
import tty


class Pty:
    def __init__(self) -> None:
        self.master_fd, self._slave_fd = os.openpty()
        tty.setraw(self._slave_fd)
        os.set_blocking(self.master_fd, False)
        self.path = os.ttyname(self._slave_fd)
        self.overruns = 0
        self._ready = select.poll()
        self._ready.register(self.master_fd, select.POLLIN)

    def read(self) -> bytes:
        if not self._ready.poll(0):
            return b""
        try:
            return os.read(self.master_fd, 65536)
        except (BlockingIOError, OSError):
            return b""

    def write(self, data: bytes) -> None:
        if not data:
            return
        try:
            written = os.write(self.master_fd, data)
        except (BlockingIOError, OSError):
            written = 0
        self.overruns += len(data) - written

    def close(self) -> None:
        os.close(self.master_fd)
        os.close(self._slave_fd)
