"""The serial stimulator's binary protocol: framing, CRC-16, commands, and a parser that resyncs.

Frame (both directions)::

    0xA5 | len | seq | cmd | payload[len] | crc16 (little-endian)

``len`` counts payload bytes only (≤ MAX_PAYLOAD); the CRC is CRC-16/CCITT-FALSE (poly 0x1021,
init 0xFFFF) over ``len, seq, cmd, payload``. Every well-formed request is answered with ACK, NACK
(with a reason code) or STATUS_REPLY carrying the request's ``seq``. A frame whose CRC fails is
not answered: its ``seq`` cannot be trusted, so a reply could acknowledge the wrong request. The
stimulator counts it (STATUS_REPLY's ``crc_errors``) and the host's reply timeout retries or
reports it.

TRIGGER delivers a train at the configured amplitude; TRIGGER_AT carries the amplitude of its own
train, for a stimulation code that sets each pulse's charge (the recruitment code): 8 bytes and a
7-byte ACK per pulse, 150 bits at 8N1.

The parser must survive a noisy USB-serial link: it never raises, whatever bytes arrive. After
a bad length or a bad CRC it drops only the start byte it tried and scans again from the next
byte, so a real frame hidden just after garbage (or after a fake start byte) is still found.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from enum import IntEnum

START = 0xA5
MAX_PAYLOAD = 16
HEADER_LEN = 4  # start, len, seq, cmd
CRC_LEN = 2
#: Bits on the wire per byte with 8N1 framing.
BITS_PER_BYTE = 10


class StimCommand(IntEnum):
    CONFIGURE = 0x01  # payload: pulse_width_us u16, amplitude_mv u16, pulses_per_trigger u8
    TRIGGER = 0x02  # no payload: deliver one train of pulses_per_trigger pulses now
    STOP = 0x03  # no payload: abort the current train, disarm outputs
    STATUS = 0x04  # no payload
    TRIGGER_AT = 0x05  # payload: amplitude_mv u16: one train now, at this amplitude
    ACK = 0x80  # payload: acknowledged command u8
    NACK = 0x81  # payload: refused command u8, reason u8
    STATUS_REPLY = 0x82  # payload: see STATUS_LAYOUT


class NackReason(IntEnum):
    BAD_CRC = 1  # reserved: a frame whose CRC fails gets no reply (its seq is not trusted)
    UNKNOWN_COMMAND = 2
    BAD_LENGTH = 3  # payload length does not match the command
    OUT_OF_RANGE = 4  # a configuration value outside the device's limits
    NOT_CONFIGURED = 5  # trigger before a train was configured
    BUSY = 6  # trigger while the previous train is still being delivered
    DEVICE_FAULT = 7  # the output stage refused (compliance, electrode open)


class StimState(IntEnum):
    UNCONFIGURED = 0
    ARMED = 1
    DELIVERING = 2
    STOPPED = 3


CONFIGURE_LAYOUT = struct.Struct("<HHB")
TRIGGER_AT_LAYOUT = struct.Struct("<H")
#: state u8, pulses_delivered u32, crc_errors u16, nacks_sent u16
STATUS_LAYOUT = struct.Struct("<BIHH")
#: Device limits checked by both ends.
PULSE_WIDTH_US_RANGE = (10, 2000)
AMPLITUDE_MV_RANGE = (0, 10000)
PULSES_PER_TRIGGER_RANGE = (1, 16)


@dataclass(frozen=True, slots=True)
class Frame:
    seq: int
    cmd: int
    payload: bytes


def _crc_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else crc << 1
        table.append(crc & 0xFFFF)
    return tuple(table)


_TABLE = _crc_table()


def crc16(data: bytes | bytearray | memoryview, crc: int = 0xFFFF) -> int:
    """CRC-16/CCITT-FALSE; ``crc16(b"123456789") == 0x29B1``."""
    table = _TABLE
    for b in data:
        crc = ((crc << 8) & 0xFFFF) ^ table[(crc >> 8) ^ b]
    return crc


def encode_frame(seq: int, cmd: int, payload: bytes = b"") -> bytes:
    if len(payload) > MAX_PAYLOAD:
        raise ValueError(f"payload length = {len(payload)}: at most {MAX_PAYLOAD} bytes")
    body = bytes((len(payload), seq & 0xFF, cmd)) + payload
    return bytes((START,)) + body + crc16(body).to_bytes(2, "little")


def frame_len(payload_len: int) -> int:
    return HEADER_LEN + payload_len + CRC_LEN


class FrameParser:
    """Byte stream in, frames out; counts what it had to throw away.

    ``crc_errors``: candidate frames whose CRC failed; ``length_errors``: start bytes followed by
    an impossible length; ``discarded_bytes``: bytes skipped while hunting for a start byte.
    """

    __slots__ = ("_buf", "crc_errors", "discarded_bytes", "frames", "length_errors")

    def __init__(self) -> None:
        self._buf = bytearray()
        self.crc_errors = 0
        self.length_errors = 0
        self.discarded_bytes = 0
        self.frames = 0

    def feed(self, data: bytes | bytearray) -> list[Frame]:
        buf = self._buf
        buf += data
        out: list[Frame] = []
        while True:
            start = buf.find(START)
            if start < 0:
                self.discarded_bytes += len(buf)
                buf.clear()
                return out
            if start:
                self.discarded_bytes += start
                del buf[:start]
            if len(buf) < 2:
                return out
            length = buf[1]
            if length > MAX_PAYLOAD:
                self.length_errors += 1
                self.discarded_bytes += 1
                del buf[:1]
                continue
            total = frame_len(length)
            if len(buf) < total:
                return out
            body_end = HEADER_LEN + length
            if crc16(memoryview(buf)[1:body_end]) != buf[body_end] | (buf[body_end + 1] << 8):
                self.crc_errors += 1
                self.discarded_bytes += 1
                del buf[:1]
                continue
            out.append(Frame(buf[2], buf[3], bytes(buf[HEADER_LEN:body_end])))
            self.frames += 1
            del buf[:total]


#: Serial rates a USB-serial stimulator link offers, slowest first.
STANDARD_BAUDRATES = (115_200, 230_400, 460_800, 921_600)
#: The share of the line pulses may use; the rest is room for status polls and retries.
LINK_UTILISATION = 0.5


def needed_baudrate(max_pulse_rate_pps: float) -> float:
    """Baud that carries one trigger (the larger TRIGGER_AT) and its ACK per pulse at the top
    rate, using only :data:`LINK_UTILISATION` of the line."""
    per_pulse_bits = (frame_len(TRIGGER_AT_LAYOUT.size) + frame_len(1)) * BITS_PER_BYTE
    return max_pulse_rate_pps * per_pulse_bits / LINK_UTILISATION


def slowest_baudrate(max_pulse_rate_pps: float) -> int:
    """The slowest standard rate that carries this pulse rate."""
    needed = needed_baudrate(max_pulse_rate_pps)
    for baudrate in STANDARD_BAUDRATES:
        if baudrate >= needed:
            return baudrate
    raise ValueError(f"{max_pulse_rate_pps:g} pulses/s need ≥ {needed:.0f} baud; the fastest "
                     f"standard rate is {STANDARD_BAUDRATES[-1]}")


def check_link_budget(baudrate: int, max_pulse_rate_pps: float) -> None:
    """Refuse a baud rate that cannot carry the top pulse rate (see :func:`needed_baudrate`)."""
    needed_bps = needed_baudrate(max_pulse_rate_pps)
    if baudrate < needed_bps:
        raise ValueError(
            f"stimulator.baudrate = {baudrate}: too slow for {max_pulse_rate_pps:g} pulses/s "
            f"(each needs a {frame_len(TRIGGER_AT_LAYOUT.size)}-byte trigger and a "
            f"{frame_len(1)}-byte ack); "
            f"need ≥ {needed_bps:.0f} baud at {LINK_UTILISATION:.0%} line use"
        )
