"""The serial stimulator driver: write and go in the tick, replies matched up later by sequence.

pyserial on a pty has ≈ 5 ms tails (docs/design/architecture.md), so the tick never waits for the
stimulator: a
trigger is written and remembered by sequence number; :meth:`SerialStimulator.poll` (called every
tick) reads the port every ``reply_read_ticks`` ticks, matches the replies that arrived, and expires
those unanswered for too many ticks. Reading replies in batches keeps the tick to one system call on
this link: a pty read on a trigger tick costs ≈ 10 µs at p50 and 50–100 µs at p99 here.
Only the lifecycle calls (configure, activate) wait for an answer, because a stimulator that does
not answer must stop the trial before it starts.
"""

from __future__ import annotations

import errno
import os
import select
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from hilctl.drivers.config import StimulatorConfig
from hilctl.drivers.interfaces import (
    LifecycleError,
    LifecycleState,
    PulseTrain,
    StimulatorNack,
    StimulatorTimeout,
)
from hilctl.drivers.lifecycle import Lifecycle
from hilctl.drivers.stimulator.frames import (
    CONFIGURE_LAYOUT,
    STATUS_LAYOUT,
    TRIGGER_AT_LAYOUT,
    FrameParser,
    NackReason,
    StimCommand,
    StimState,
    encode_frame,
)
from hilctl.drivers.tty_read import reader_for

#: How long configure/activate wait for each answer, and how often they ask.
REPLY_TIMEOUT_S = 0.5
REQUEST_ATTEMPTS = 3
IDLE_READ_TICKS = 64


@dataclass(frozen=True, slots=True)
class StimulatorStatus:
    state: StimState
    pulses_delivered: int
    crc_errors: int
    nacks_sent: int


class SerialStimulator(Lifecycle):
    """Implements :class:`hilctl.drivers.interfaces.Stimulator` over the binary serial protocol.

    ``port`` is an open pyserial port (timeout 0, write_timeout 0) or anything with the same
    ``read``/``write``/``close``; ``pump`` is called while waiting for a reply, for in-process rigs
    that only run when stepped.
    """

    def __init__(self, port: Any, config: StimulatorConfig, ack_timeout_ticks: int,
                 reply_read_ticks: int, pump: Callable[[], None] | None = None) -> None:
        self._port = port
        self._read, self._write = _byte_io(port)
        self.config = config
        self._ack_timeout_ticks = ack_timeout_ticks
        self._reply_read_ticks = reply_read_ticks
        self._pump = pump
        self.parser = FrameParser()
        self._seq = 0
        self._pending: dict[int, tuple[int, int]] = {}  # seq -> (command, tick sent)
        self._tick = 0
        self.status: StimulatorStatus | None = None
        self.triggers_sent = 0
        self.acks = 0
        self.nacks = 0
        self.last_nack_reason: NackReason | None = None
        self.ack_timeouts = 0
        self.write_shortfalls = 0  # bytes the OS would not take: a stuck or unplugged port

    # -- lifecycle ---------------------------------------------------------------------------------

    def _on_configure(self) -> None:
        self._request(StimCommand.STATUS)

    def _on_activate(self) -> None:
        c = self.config
        self._request(StimCommand.CONFIGURE, CONFIGURE_LAYOUT.pack(
            c.pulse_width_us, c.amplitude_mv, c.pulses_per_trigger))

    def _on_deactivate(self) -> None:
        self.stop()

    def _on_close(self) -> None:
        self._port.close()

    # -- the Stimulator protocol -------------------------------------------------------------------

    def configure_train(self, train: PulseTrain) -> None:
        """Change the train; takes effect at the next activate (outputs are re-armed then)."""
        self.config = self.config.model_copy(update={
            "pulse_width_us": train.pulse_width_us, "amplitude_mv": train.amplitude_mv,
            "pulses_per_trigger": train.pulses_per_trigger})

    def trigger(self, amplitude_mv: int | None = None) -> None:
        if self._state is not LifecycleState.ACTIVE:
            raise LifecycleError(f"SerialStimulator.trigger() in state {self._state.value}")
        if amplitude_mv is None:
            self._send(StimCommand.TRIGGER)
        else:
            self._send(StimCommand.TRIGGER_AT, TRIGGER_AT_LAYOUT.pack(amplitude_mv))
        self.triggers_sent += 1

    def stop(self) -> None:
        self._send(StimCommand.STOP)

    def request_status(self) -> None:
        self._send(StimCommand.STATUS)

    # -- tick path ---------------------------------------------------------------------------------

    def fileno(self) -> int:
        """The port's descriptor, for callers that wait on replies with select."""
        return self._port.fileno()

    @property
    def pending(self) -> int:
        return len(self._pending)

    def drain(self) -> None:
        """Take in the replies that have arrived, between ticks, while some are awaited (the
        tick's :meth:`poll` then finds them taken); never blocks."""
        if self._pending:
            self._receive()

    def poll(self, tick: int) -> None:
        """Take in replies, every ``reply_read_ticks`` while some are awaited and every
        ``IDLE_READ_TICKS`` otherwise (late or unsolicited bytes); never blocks."""
        self._tick = tick
        if not tick % (self._reply_read_ticks if self._pending else IDLE_READ_TICKS):
            self._receive()

    # -- internals ---------------------------------------------------------------------------------

    def _receive(self) -> None:
        """Parse what arrived, match replies to what was sent, expire the unanswered."""
        try:
            data = self._read(4096)
        except OSError as exc:  # a hung-up tty or closed socket: say which link went
            if exc.errno != errno.EIO:
                raise
            raise OSError(errno.EIO, f"stimulator {self.config.port}: disconnected") from None
        if data:
            for frame in self.parser.feed(data):
                sent = self._pending.pop(frame.seq, None)
                if frame.cmd == StimCommand.ACK:
                    self.acks += 1
                elif frame.cmd == StimCommand.NACK and len(frame.payload) == 2:
                    self.nacks += 1
                    self.last_nack_reason = _reason(frame.payload[1])
                elif (frame.cmd == StimCommand.STATUS_REPLY
                      and len(frame.payload) == STATUS_LAYOUT.size):
                    state, pulses, crc, nacks = STATUS_LAYOUT.unpack(frame.payload)
                    self.status = StimulatorStatus(StimState(state), pulses, crc, nacks)
                elif sent is not None:
                    self._pending[frame.seq] = sent  # not a reply to it after all
        if self._pending:
            limit = self._tick - self._ack_timeout_ticks
            for seq in [s for s, (_, t) in self._pending.items() if t < limit]:
                del self._pending[seq]
                self.ack_timeouts += 1

    def _send(self, cmd: StimCommand, payload: bytes = b"") -> int:
        self._seq = seq = (self._seq + 1) & 0xFF
        frame = encode_frame(seq, cmd, payload)
        written = self._write(frame) or 0
        if written < len(frame):
            self.write_shortfalls += len(frame) - written
        self._pending[seq] = (cmd, self._tick)
        return seq

    def _request(self, cmd: StimCommand, payload: bytes = b"") -> None:
        """Send and block (lifecycle only) until answered; retried, as line noise can eat a
        reply. A NACK, or silence on every attempt, raises."""
        for _ in range(REQUEST_ATTEMPTS):
            seq, nacks = self._send(cmd, payload), self.nacks
            deadline = time.monotonic() + REPLY_TIMEOUT_S
            while seq in self._pending and time.monotonic() < deadline:
                if self._pump is not None:
                    self._pump()
                else:
                    select.select([self._port.fileno()], [], [], 0.01)
                self._receive()
            if self.nacks != nacks:
                raise StimulatorNack(f"stimulator refused {cmd.name}: {self.last_nack_reason!r}")
            if seq not in self._pending:
                return
            del self._pending[seq]
        raise StimulatorTimeout(f"stimulator.port = {self.config.port!r}: no reply to {cmd.name} "
                                f"in {REQUEST_ATTEMPTS} attempts of {REPLY_TIMEOUT_S:g} s")


def _byte_io(port: Any) -> tuple[Callable[[int], bytes], Callable[[bytes], int]]:
    """Read/write for the tick: straight ``os.read``/``os.write`` on a tty's descriptor
    (pyserial still set it up; its own ``read`` adds a select and a timeout object per call)
    or a TCP socket's, the port's own methods for anything without one (the in-memory pair).
    The read never waits for bytes still in flight, as the CAN link's
    (:mod:`hilctl.drivers.tty_read`).
    """
    try:
        fd = port.fileno()
    except (AttributeError, OSError, ValueError):
        return port.read, port.write
    os.set_blocking(fd, False)
    read = reader_for(fd).read

    def write(data: bytes) -> int:
        try:
            return os.write(fd, data)
        except BlockingIOError:
            return 0

    return read, write


def _reason(code: int) -> NackReason | None:
    try:
        return NackReason(code)
    except ValueError:
        return None
