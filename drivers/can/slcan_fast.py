"""A python-can SLCAN (Lawicel) interface that reads whole chunks from the tty.

python-can's stock ``slcan`` bus reads one byte per ``read`` call: ≈ 260 µs per round trip and
about half the ticks of a 2 kHz loop stalled (docs/design/architecture.md). This bus speaks the
same ASCII protocol
but owns a non-blocking file descriptor: one ``os.read`` takes everything the adapter has sent,
every complete line in it is parsed at once, and ``recv(timeout=0)`` never waits. It works with any
Lawicel-compatible USB-CAN adapter (CANable, USBtin, ...) and with ``hilctl rig-sim``'s pty, or
its socket link when the channel is a ``socket://HOST:PORT`` or ``unix://PATH`` URL
(:mod:`hilctl.drivers.socket_url`).

Use it as ``FastSlcanBus(channel="/dev/ttyACM0", bitrate=1_000_000)`` or through
:func:`hilctl.drivers.can.devices.open_bus`, which picks it for ``interface = "slcan"``.
"""

from __future__ import annotations

import contextlib
import errno
import os
import select
import termios
import time
import tty
from binascii import unhexlify
from collections import deque
from collections.abc import Sequence
from typing import Any

from can import BusABC, CanInitializationError, CanOperationError, Message

from hilctl.drivers.socket_url import connect, is_socket_url
from hilctl.drivers.tty_read import reader_for

#: Lawicel bit-rate commands.
SLCAN_BITRATES = {10_000: b"S0", 20_000: b"S1", 50_000: b"S2", 100_000: b"S3", 125_000: b"S4",
                  250_000: b"S5", 500_000: b"S6", 800_000: b"S7", 1_000_000: b"S8"}
_OK, _BELL = 0x0D, 0x07


class FastSlcanBus(BusABC):
    """SLCAN over a tty (or TCP) with chunked, non-blocking reads. Classic 11- and 29-bit
    data frames."""

    def __init__(self, channel: str, bitrate: int = 1_000_000, tty_baudrate: int = 115_200,
                 open_timeout_s: float = 1.0, **kwargs: Any) -> None:
        if bitrate not in SLCAN_BITRATES:
            raise ValueError(f"bitrate = {bitrate}: an SLCAN adapter supports "
                             f"{', '.join(map(str, SLCAN_BITRATES))}")
        try:
            if is_socket_url(channel):
                self._fd = connect(channel, open_timeout_s).detach()
            else:
                self._fd = os.open(channel, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        except ValueError as exc:
            raise CanInitializationError(f"can.channel = {channel!r}: {exc}") from None
        except OSError as exc:
            raise CanInitializationError(
                f"can.channel = {channel!r}: {exc.strerror or exc}") from None
        self._reader = reader_for(self._fd)
        self._buf = bytearray()
        self._rx: deque[tuple[int, bytes, bool]] = deque()  # (id, data, extended)
        self.adapter_errors = 0  # BELL replies: the adapter refused a command or a frame
        self.channel_info = f"slcan {channel}"
        try:
            if not is_socket_url(channel):
                _setup_tty(self._fd, tty_baudrate)
            self._command(b"C", open_timeout_s, accept_bell=True)  # close if left open
            self._command(SLCAN_BITRATES[bitrate], open_timeout_s)
            self._command(b"O", open_timeout_s)
        except (OSError, termios.error) as exc:
            os.close(self._fd)
            raise CanInitializationError(f"can.channel = {channel!r}: {exc}") from None
        except CanInitializationError:
            os.close(self._fd)
            raise
        super().__init__(channel=channel, **kwargs)

    # -- adapter commands --------------------------------------------------------------------------

    def _command(self, cmd: bytes, timeout_s: float, accept_bell: bool = False) -> None:
        """Send a command and wait for its CR (ok) or BELL (refused) reply; frames are kept."""
        os.write(self._fd, cmd + b"\r")
        deadline = time.monotonic() + timeout_s
        while True:
            reply = self._take_reply()
            if reply == _OK or (reply == _BELL and accept_bell):
                return
            if reply == _BELL:
                raise CanInitializationError(f"{self.channel_info}: adapter refused {cmd!r}")
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([self._fd], [], [], left)[0]:
                raise CanInitializationError(
                    f"{self.channel_info}: no SLCAN adapter answered {cmd!r} within "
                    f"{timeout_s:g} s")
            self._fill()

    def _take_reply(self) -> int | None:
        """Pop the first bare CR/BELL reply from the buffer, parsing frames before it."""
        buf = self._buf
        while buf:
            end = _line_end(buf)
            if end < 0:
                return None
            line, term = bytes(buf[:end]), buf[end]
            del buf[:end + 1]
            if not line:
                return term
            self._parse(line, term)
        return None

    # -- receive -----------------------------------------------------------------------------------

    def _fill(self) -> bool:
        """Read what the tty has already received (never waits); False if nothing was there."""
        try:
            chunk = self._reader.read()
        except OSError as exc:
            if exc.errno == errno.EIO:
                raise CanOperationError(f"{self.channel_info}: adapter disconnected") from None
            raise CanOperationError(f"{self.channel_info}: {exc.strerror}") from None
        if not chunk:
            return False
        self._buf += chunk
        return True

    def _drain_lines(self) -> None:
        """Parse every complete line in the buffer; a partial last line waits for its end."""
        buf = self._buf
        if _BELL in buf:  # an adapter refusal (rare): line by line, to tell the terminators apart
            start, n = 0, len(buf)
            while start < n:
                end = _line_end(buf, start)
                if end < 0:
                    break
                if end > start:
                    self._parse(bytes(buf[start:end]), buf[end])
                elif buf[end] == _BELL:
                    self.adapter_errors += 1
                start = end + 1
            del buf[:start]
            return
        last = buf.rfind(b"\r")
        if last < 0:
            return
        lines = bytes(buf[:last]).split(b"\r")
        del buf[:last + 1]
        parse = self._parse
        for line in lines:
            if line:
                parse(line, _OK)

    def _parse(self, line: bytes, term: int) -> None:
        if term == _BELL:
            self.adapter_errors += 1
            return
        kind = line[0]
        try:
            if kind == 0x74:  # 't' base frame: 3 id digits and the DLC digit are two bytes
                raw = unhexlify(memoryview(line)[1:])
                can_id, dlc, extended = (raw[0] << 4) | (raw[1] >> 4), raw[1] & 0xF, False
                data = raw[2:2 + dlc]  # an adapter's optional timestamp follows the data
            elif kind == 0x54:  # 'T' extended frame: 8 id digits, then the DLC digit
                can_id, dlc, extended = int(line[1:9], 16), line[9] - 0x30, True
                data = unhexlify(memoryview(line)[10:10 + 2 * dlc])
            else:  # 'z'/'Z' (transmit ok), version and status replies carry nothing to read
                return
        except (ValueError, IndexError):  # binascii.Error is a ValueError
            self.adapter_errors += 1
            return
        if len(data) != dlc or dlc > 8:
            self.adapter_errors += 1
            return
        self._rx.append((can_id, data, extended))

    def _recv_internal(self, timeout: float | None) -> tuple[Message | None, bool]:
        rx = self._rx
        if not rx and self._fill():
            self._drain_lines()
        if not rx and timeout != 0:
            deadline = None if timeout is None else time.monotonic() + timeout
            while not rx:
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    break
                if select.select([self._fd], [], [], left)[0] and self._fill():
                    self._drain_lines()
        if not rx:
            return None, False
        can_id, data, extended = rx.popleft()
        return Message(timestamp=time.time(), arbitration_id=can_id, is_extended_id=extended,
                       dlc=len(data), data=data, channel=self.channel_info, check=False), False

    def recv_frames(self) -> list[tuple[int, bytes, bool]]:
        """Everything that has arrived as (id, data, extended), in order; never waits (bytes
        still in the kernel's hands come next tick: :mod:`hilctl.drivers.tty_read`). The hot path's
        alternative to ``recv``: no Message objects."""
        if self._fill():
            self._drain_lines()
        frames = list(self._rx)
        self._rx.clear()
        return frames

    # -- transmit ----------------------------------------------------------------------------------

    def send(self, msg: Message, timeout: float | None = None) -> None:
        data = bytes(msg.data[:msg.dlc])
        if msg.is_extended_id:
            hex_data = data.hex().upper().encode()
            self._write(b"T%08X%d%s\r" % (msg.arbitration_id, len(data), hex_data), timeout)
        else:
            self.send_frame(msg.arbitration_id, data, timeout)

    def send_frame(self, frame_id: int, data: bytes, timeout: float | None = None) -> None:
        """Send a base-format data frame without building a Message (the hot path)."""
        self._write(b"t%03X%d%s\r" % (frame_id, len(data), data.hex().upper().encode()), timeout)

    def send_frames(self, frames: Sequence[tuple[int, bytes]]) -> None:
        """Send base-format data frames in order, all in one write: a tick's frames (the
        CANopen rig's RPDOs and SYNC) cost one syscall, not one each."""
        self._write(b"".join(b"t%03X%d%s\r" % (frame_id, len(data), data.hex().upper().encode())
                             for frame_id, data in frames), None)

    def _write(self, line: bytes, timeout: float | None) -> None:
        """Write one complete SLCAN line; never waits when ``timeout`` is 0 or None."""
        view = memoryview(line)
        deadline = time.monotonic() + (timeout or 0.0)
        while view:
            try:
                view = view[os.write(self._fd, view):]
            except BlockingIOError:
                left = deadline - time.monotonic()
                if left <= 0 or not select.select([], [self._fd], [], left)[1]:
                    raise CanOperationError(f"{self.channel_info}: transmit buffer full"
                                            ) from None
            except OSError as exc:
                if exc.errno == errno.EIO:  # the same words as a read that finds it gone
                    raise CanOperationError(f"{self.channel_info}: adapter disconnected"
                                            ) from None
                raise CanOperationError(f"{self.channel_info}: {exc.strerror}") from None

    def fileno(self) -> int:
        return self._fd

    def shutdown(self) -> None:
        if self._is_shutdown:
            return
        super().shutdown()
        with contextlib.suppress(OSError):  # an adapter already gone needs no close command
            os.write(self._fd, b"C\r")
        os.close(self._fd)


def _setup_tty(fd: int, baudrate: int) -> None:
    """Raw mode at ``baudrate`` (if the tty knows it), with what arrived before us discarded."""
    tty.setraw(fd)
    speed = getattr(termios, f"B{baudrate}", None)
    if speed is not None:
        attrs = termios.tcgetattr(fd)
        attrs[4] = attrs[5] = speed
        termios.tcsetattr(fd, termios.TCSANOW, attrs)
    termios.tcflush(fd, termios.TCIFLUSH)


def _line_end(buf: bytearray, start: int = 0) -> int:
    """Index of the first CR or BELL at or after ``start``, or -1."""
    cr = buf.find(b"\r", start)
    bell = buf.find(b"\a", start, cr if cr >= 0 else len(buf))
    return bell if bell >= 0 else cr
