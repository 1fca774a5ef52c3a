"""An in-memory serial pair: the pyserial subset the stimulator driver uses, for in-process rigs."""

from __future__ import annotations

import threading


class _Pipe:
    __slots__ = ("buf", "lock")

    def __init__(self) -> None:
        self.buf = bytearray()
        self.lock = threading.Lock()


class MemorySerial:
    """One end of the pair: ``write`` never blocks, ``read`` returns what is there (timeout 0)."""

    def __init__(self, rx: _Pipe, tx: _Pipe, name: str) -> None:
        self._rx, self._tx = rx, tx
        self.port = name
        self.is_open = True

    @property
    def in_waiting(self) -> int:
        return len(self._rx.buf)

    def write(self, data: bytes) -> int:
        with self._tx.lock:
            self._tx.buf += data
        return len(data)

    def read(self, size: int = 1) -> bytes:
        with self._rx.lock:
            out = bytes(self._rx.buf[:size])
            del self._rx.buf[:size]
        return out

    def reset_input_buffer(self) -> None:
        with self._rx.lock:
            self._rx.buf.clear()

    def close(self) -> None:
        self.is_open = False


def serial_pair(name: str = "memory") -> tuple[MemorySerial, MemorySerial]:
    """(host end, device end)."""
    a, b = _Pipe(), _Pipe()
    return MemorySerial(a, b, f"{name}:host"), MemorySerial(b, a, f"{name}:device")
