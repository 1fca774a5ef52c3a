"""Pseudo-terminals that ``hilctl rig-sim`` serves its devices on.

The slave side is put in raw mode at creation (no echo, no CR→LF translation: SLCAN ends lines
with CR) and kept open by the emulator, so a client can close and reopen the port without the
master seeing a hang-up. Writes never block: bytes the pty cannot take are dropped and counted,
as a USB adapter drops frames when its host stops reading. Reads never wait for bytes still in
flight (:mod:`drivers.tty_read`): the writer here is the loop, and the kernel worker moving its
bytes gets the loop's CPU only when the loop sleeps.
"""

from __future__ import annotations

import os
import tty

from drivers.tty_read import TtyReader


class Pty:
    def __init__(self) -> None:
        self.master_fd, self._slave_fd = os.openpty()
        tty.setraw(self._slave_fd)
        os.set_blocking(self.master_fd, False)
        self.path = os.ttyname(self._slave_fd)
        self.overruns = 0
        self._reader = TtyReader(self.master_fd)

    def read(self) -> bytes:
        try:
            return self._reader.read()
        except OSError:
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
