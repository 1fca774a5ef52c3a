"""Pseudo-terminals that ``hilctl rig-sim`` serves its devices on.

The slave side is put in raw mode at creation (no echo, no CR→LF translation: SLCAN ends lines
with CR) and kept open by the emulator, so a client can close and reopen the port without the
master seeing a hang-up. Writes never block and never tear a frame: each ``write`` is one frame
(one SLCAN line, one tick's stimulator reply), taken whole or dropped whole and counted, as a USB
adapter drops frames when its host stops reading. When the pty takes only the head of a frame,
its tail is kept and goes out first on the next write or read, and new frames are dropped until
it has: a torn line would make the host's parser fail. Reads never wait for bytes still in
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
        self.frames_dropped = 0
        self._tail = b""  # the unwritten end of a frame the pty took only part of
        self._reader = TtyReader(self.master_fd)

    def read(self) -> bytes:
        self._write_tail()
        try:
            return self._reader.read()
        except OSError:
            return b""

    def write(self, frame: bytes) -> None:
        """Send one frame whole, or drop it whole (counted in ``frames_dropped``)."""
        if not frame:
            return
        if not self._write_tail():
            self.frames_dropped += 1
            return
        written = self._write_some(frame)
        if written:
            self._tail = frame[written:]
        else:
            self.frames_dropped += 1

    def _write_tail(self) -> bool:
        """Push out what is left of a partly written frame; True once nothing is left."""
        if self._tail:
            self._tail = self._tail[self._write_some(self._tail):]
        return not self._tail

    def _write_some(self, data: bytes) -> int:
        try:
            return os.write(self.master_fd, data)
        except OSError:  # full (BlockingIOError), or the port is going away
            return 0

    def close(self) -> None:
        os.close(self.master_fd)
        os.close(self._slave_fd)
