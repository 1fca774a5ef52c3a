"""The device side of an SLCAN (Lawicel) USB-CAN adapter, as ``hilctl rig-sim`` presents it.

ASCII commands terminated by CR; replies CR (ok) or BELL (error). Implemented: ``S0``–``S8``
bit rate, ``O`` open, ``L`` listen-only, ``C`` close, ``V``/``v``/``N`` versions and serial,
``F`` status flags, ``Z`` timestamps (accepted, off), ``t``/``T`` transmit (reply ``z``/``Z``);
received frames go out as ``tIIILDD..`` lines. Pure protocol: bytes in, frames and bytes out.
"""

from __future__ import annotations

_BITRATE_CODES = {b"S0": 10_000, b"S1": 20_000, b"S2": 50_000, b"S3": 100_000, b"S4": 125_000,
                  b"S5": 250_000, b"S6": 500_000, b"S7": 800_000, b"S8": 1_000_000}
OK, BELL = b"\r", b"\a"


class SlcanAdapter:
    def __init__(self) -> None:
        self.is_open = False
        self.listen_only = False
        self.bitrate: int | None = None
        self.errors = 0  # commands answered with BELL
        self._buf = bytearray()

    def receive(self, data: bytes) -> tuple[list[tuple[int, bytes]], bytes]:
        """(frames the host transmitted, reply bytes) for ``data`` from the host."""
        buf = self._buf
        buf += data
        frames: list[tuple[int, bytes]] = []
        replies = bytearray()
        while (end := buf.find(b"\r")) >= 0:
            line = bytes(buf[:end])
            del buf[:end + 1]
            replies += self._command(line, frames)
        if len(buf) > 64:  # no command is this long: garbage, drop it
            buf.clear()
            self.errors += 1
        return frames, bytes(replies)

    def _command(self, line: bytes, frames: list[tuple[int, bytes]]) -> bytes:
        if not line:
            return OK
        kind = line[:1]
        if kind in (b"t", b"T"):
            frame = _parse_frame(line)
            if frame is None or not self.is_open or self.listen_only:
                return self._error()
            frames.append(frame)
            return b"z\r" if kind == b"t" else b"Z\r"
        if line in _BITRATE_CODES:
            if self.is_open:
                return self._error()
            self.bitrate = _BITRATE_CODES[line]
            return OK
        if line in (b"O", b"L"):
            if self.is_open or self.bitrate is None:
                return self._error()
            self.is_open, self.listen_only = True, line == b"L"
            return OK
        if line == b"C":
            self.is_open = False
            return OK
        if line in (b"V", b"v"):
            return line + b"1013\r"
        if line == b"N":
            return b"NHIL1\r"
        if line == b"F":
            return b"F00\r"
        if line in (b"Z0", b"Z1"):
            return OK
        return self._error()

    def _error(self) -> bytes:
        self.errors += 1
        return BELL

    def encode(self, frame_id: int, data: bytes) -> bytes:
        """A received frame as the adapter sends it to the host (nothing while closed)."""
        if not self.is_open:
            return b""
        return b"t%03X%d%s\r" % (frame_id, len(data), data.hex().upper().encode())


def _parse_frame(line: bytes) -> tuple[int, bytes] | None:
    id_len = 3 if line[:1] == b"t" else 8
    try:
        frame_id = int(line[1:1 + id_len], 16)
        dlc = int(line[1 + id_len:2 + id_len])
        data = bytes.fromhex(line[2 + id_len:].decode())
    except (ValueError, UnicodeDecodeError):
        return None
    if not 0 <= dlc <= 8 or len(data) != dlc:
        return None
    return frame_id, data
