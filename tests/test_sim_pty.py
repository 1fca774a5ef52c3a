"""rig-sim's pty when its host stops reading: whole SLCAN frames are dropped and counted, as a USB
adapter drops them; no line is ever torn (python-can's slcan parser fails on a torn line)."""

from __future__ import annotations

import os
import re
import select
import time

from hilctl.drivers.sim.ports import SlcanPort
from hilctl.drivers.sim.pty import Pty

_FRAME = re.compile(rb"t[0-9A-F]{3}([0-8])([0-9A-F]*)")
CR = b"\r"
_FRAMES_SENT = 20_000  # ≈ 440 KB: far more than a pty holds


def _assert_whole_lines(data: bytes) -> int:
    """The number of complete SLCAN frame lines in ``data``; fails on any torn one."""
    lines = data.split(b"\r")
    assert lines[-1] == b"", f"a partial line at the end: {lines[-1][:40]!r}"
    for line in lines[:-1]:
        match = _FRAME.fullmatch(line)
        assert match and len(match[2]) == 2 * int(match[1]), f"torn line {line!r}"
    return len(lines) - 1


def _read_until(port: SlcanPort, slave_fd: int, lines: int, timeout_s: float = 30.0) -> bytes:
    """Read the host side until ``lines`` lines came (a deadline only guards against a hang)."""
    data = bytearray()
    deadline = time.monotonic() + timeout_s
    while data.count(CR) < lines:
        assert time.monotonic() < deadline, f"only {bytes(data).count(CR)} of {lines} lines"
        port.receive()  # a tick of rig-sim: pushes out a partly written frame's tail
        if select.select([slave_fd], [], [], 0.01)[0]:
            data += os.read(slave_fd, 65536)
    return bytes(data)


def _flood(port: SlcanPort, n_frames: int) -> None:
    """Four frames a tick, as the emulator sends a tick's replies."""
    frames = [(0x110 + k % 7, bytes([k % 256]) * (1 + k % 8)) for k in range(n_frames)]
    for k in range(0, n_frames, 4):
        port.send(frames[k:k + 4])


def test_a_full_pty_drops_whole_frames_and_counts_them():
    """Two floods with a read between them: the second one's frames follow the first one's last
    frame, which the full pty took only the head of."""
    port = SlcanPort(Pty())
    port.adapter.bitrate, port.adapter.is_open = 1_000_000, True
    slave_fd = os.open(port.link.path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    data = b""
    try:
        for flood in (1, 2):
            _flood(port, _FRAMES_SENT)
            assert port.link.frames_dropped > 0, "the host read nothing, so the pty filled"
            data += _read_until(port, slave_fd,
                                flood * _FRAMES_SENT - port.link.frames_dropped - data.count(CR))
        assert _assert_whole_lines(data) == 2 * _FRAMES_SENT - port.link.frames_dropped
    finally:
        os.close(slave_fd)
        port.close()
