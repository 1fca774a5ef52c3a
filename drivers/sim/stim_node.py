"""The simulated nerve stimulator: the device end of the serial protocol, pulsing the plant."""

from __future__ import annotations

import random

from hilctl.drivers.sim.plant import Plant
from hilctl.drivers.stimulator.frames import (
    AMPLITUDE_MV_RANGE,
    CONFIGURE_LAYOUT,
    PULSE_WIDTH_US_RANGE,
    PULSES_PER_TRIGGER_RANGE,
    STATUS_LAYOUT,
    TRIGGER_AT_LAYOUT,
    Frame,
    FrameParser,
    NackReason,
    StimCommand,
    StimState,
    encode_frame,
)

_PAYLOAD_LEN = {StimCommand.CONFIGURE: CONFIGURE_LAYOUT.size, StimCommand.TRIGGER: 0,
                StimCommand.STOP: 0, StimCommand.STATUS: 0,
                StimCommand.TRIGGER_AT: TRIGGER_AT_LAYOUT.size}


class StimNode:
    """Bytes in, reply bytes out. A trigger delivers its pulses to the plant at once, at the
    configured width and amplitude (TRIGGER_AT: its own amplitude); a train of a few pulses of
    ≤ 2 ms is instantaneous next to the preparation's calcium transient."""

    def __init__(self, plant: Plant, rng: random.Random, nack_rate: float = 0.0) -> None:
        self.plant = plant
        self.parser = FrameParser()
        self.state = StimState.UNCONFIGURED
        self.pulses_per_trigger = 1
        self.pulse_width_s = 0.0
        self.amplitude_v = 0.0
        self.pulses_delivered = 0
        self.nacks_sent = 0
        self._rng = rng
        self._nack_rate = nack_rate

    def receive(self, data: bytes) -> bytes:
        return b"".join(self._handle(f) for f in self.parser.feed(data))

    def _handle(self, frame: Frame) -> bytes:
        try:
            cmd = StimCommand(frame.cmd)
        except ValueError:
            return self._nack(frame, NackReason.UNKNOWN_COMMAND)
        if _PAYLOAD_LEN.get(cmd) != len(frame.payload):
            return self._nack(frame, NackReason.UNKNOWN_COMMAND if cmd not in _PAYLOAD_LEN
                              else NackReason.BAD_LENGTH)
        if cmd is StimCommand.CONFIGURE:
            width_us, amplitude_mv, pulses = CONFIGURE_LAYOUT.unpack(frame.payload)
            if not (PULSE_WIDTH_US_RANGE[0] <= width_us <= PULSE_WIDTH_US_RANGE[1]
                    and AMPLITUDE_MV_RANGE[0] <= amplitude_mv <= AMPLITUDE_MV_RANGE[1]
                    and PULSES_PER_TRIGGER_RANGE[0] <= pulses <= PULSES_PER_TRIGGER_RANGE[1]):
                return self._nack(frame, NackReason.OUT_OF_RANGE)
            self.pulses_per_trigger, self.state = pulses, StimState.ARMED
            self.pulse_width_s, self.amplitude_v = width_us * 1e-6, amplitude_mv * 1e-3
        elif cmd in (StimCommand.TRIGGER, StimCommand.TRIGGER_AT):
            amplitude_v = self.amplitude_v
            if cmd is StimCommand.TRIGGER_AT:
                (amplitude_mv,) = TRIGGER_AT_LAYOUT.unpack(frame.payload)
                if not AMPLITUDE_MV_RANGE[0] <= amplitude_mv <= AMPLITUDE_MV_RANGE[1]:
                    return self._nack(frame, NackReason.OUT_OF_RANGE)
                amplitude_v = amplitude_mv * 1e-3
            if self.state is not StimState.ARMED:
                return self._nack(frame, NackReason.NOT_CONFIGURED)
            if self._nack_rate and self._rng.random() < self._nack_rate:
                return self._nack(frame, NackReason.DEVICE_FAULT)
            self.plant.pulse(amplitude_v, self.pulse_width_s, self.pulses_per_trigger)
            self.pulses_delivered += self.pulses_per_trigger
        elif cmd is StimCommand.STOP:
            if self.state is not StimState.UNCONFIGURED:
                self.state = StimState.STOPPED
        else:
            payload = STATUS_LAYOUT.pack(self.state, self.pulses_delivered,
                                         min(self.parser.crc_errors, 0xFFFF),
                                         min(self.nacks_sent, 0xFFFF))
            return encode_frame(frame.seq, StimCommand.STATUS_REPLY, payload)
        return encode_frame(frame.seq, StimCommand.ACK, bytes((cmd,)))

    def _nack(self, frame: Frame, reason: NackReason) -> bytes:
        self.nacks_sent += 1
        return encode_frame(frame.seq, StimCommand.NACK, bytes((frame.cmd, reason)))
