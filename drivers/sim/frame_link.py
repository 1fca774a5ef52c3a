"""Whole-frame writes, whatever carries them: rig-sim's pty and its TCP link share this.

Writes never block and never tear a frame: each ``write`` is one frame (one SLCAN line, one
tick's stimulator reply), taken whole or dropped whole and counted, as a USB adapter drops frames
when its host stops reading. When the link takes only the head of a frame, its tail is kept and
goes out first on the next write or read, and new frames are dropped until it has: a torn line
would make the host's parser fail.
"""

from __future__ import annotations


class FrameLink:
    """One end of a byte link, written a whole frame at a time. A transport supplies
    ``_write_some`` (non-blocking, bytes taken, 0 when full or gone) and ``_read_some``
    (non-blocking, ``b""`` when nothing came or the other end is gone), and ``path``, the
    address a host opens (a device path, a ``socket://`` URL)."""

    path: str

    def __init__(self) -> None:
        self.frames_dropped = 0
        self._tail = b""  # the unwritten end of a frame the link took only part of

    def read(self) -> bytes:
        self._write_tail()
        return self._read_some()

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
            written = self._write_some(self._tail)  # may drop the tail (a hang-up): read after
            self._tail = self._tail[written:]
        return not self._tail

    def _write_some(self, data: bytes) -> int:
        raise NotImplementedError

    def _read_some(self) -> bytes:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError
