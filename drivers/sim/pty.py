"""Pseudo-terminals that ``hilctl rig-sim --transport pty`` serves its devices on.

The slave side is put in raw mode at creation (no echo, no CR→LF translation: SLCAN ends lines
with CR) and kept open by the emulator, so a client can close and reopen the port without the
master seeing a hang-up. Frames are written whole or dropped whole
(:mod:`hilctl.drivers.sim.frame_link`). Reads never wait for bytes still in flight
(:mod:`hilctl.drivers.tty_read`): the writer here is the loop, and the kernel worker moving its
bytes gets the loop's CPU only when the loop sleeps.
"""

from __future__ import annotations

import os
import tty

from hilctl.drivers.sim.frame_link import FrameLink
from hilctl.drivers.tty_read import TtyReader


class Pty(FrameLink):
    def __init__(self) -> None:
        super().__init__()
        self.master_fd, self._slave_fd = os.openpty()
        tty.setraw(self._slave_fd)
        os.set_blocking(self.master_fd, False)
        self.path = os.ttyname(self._slave_fd)
        self._reader = TtyReader(self.master_fd)

    def _read_some(self) -> bytes:
        try:
            return self._reader.read()
        except OSError:
            return b""

    def _write_some(self, data: bytes) -> int:
        try:
            return os.write(self.master_fd, data)
        except OSError:  # full (BlockingIOError), or the port is going away
            return 0

    def close(self) -> None:
        os.close(self.master_fd)
        os.close(self._slave_fd)
