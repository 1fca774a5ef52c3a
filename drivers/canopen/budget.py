"""Bus budget of a CANopen rig: the bits each tick's SYNC, PDOs and heartbeats take.

PDOs carry data that changes, so they are counted at the worst case of bit stuffing
(:func:`hilctl.drivers.can.budget.frame_bits_worst_case`, as for the DBC's frames). A SYNC and a
heartbeat carry none that changes: every bit of theirs is known, so their stuffing is counted
exactly. At 1 Mbit/s and 2 kHz a tick has 500 bit times, and the 70 % limit leaves 350 of them.
"""

from __future__ import annotations

from dataclasses import dataclass

#: CRC-15 of classic CAN (ISO 11898-1): x^15 + x^14 + x^10 + x^8 + x^7 + x^4 + x^3 + 1.
_CRC15_POLY = 0x4599
#: Bits after the CRC, never stuffed: CRC delimiter 1, ACK 2, EOF 7, interframe space 3.
_UNSTUFFED_TAIL_BITS = 13


def _crc15(bits: list[int]) -> int:
    crc = 0
    for bit in bits:
        feedback = bit ^ (crc >> 14) & 1
        crc = (crc << 1) & 0x7FFF
        if feedback:
            crc ^= _CRC15_POLY
    return crc


def frame_bits_exact(frame_id: int, data: bytes) -> int:
    """Bus bit times of one base frame with these exact contents, stuff bits included."""
    bits = [0, *((frame_id >> (10 - i)) & 1 for i in range(11)), 0, 0, 0,
            *((len(data) >> (3 - i)) & 1 for i in range(4))]
    for byte in data:
        bits += [(byte >> (7 - i)) & 1 for i in range(8)]
    crc = _crc15(bits)
    bits += [(crc >> (14 - i)) & 1 for i in range(15)]
    stuffed, run, last = 0, 0, -1
    for bit in bits:
        run = run + 1 if bit == last else 1
        last = bit
        if run == 5:  # a stuff bit of the other level follows, and starts the next run
            stuffed, run, last = stuffed + 1, 1, 1 - bit
    return len(bits) + stuffed + _UNSTUFFED_TAIL_BITS


@dataclass(frozen=True, slots=True)
class BudgetLine:
    """One kind of frame: what it is, its bits, how many of it go per tick."""

    what: str
    bits: int
    per_tick: float

    @property
    def bits_per_tick(self) -> float:
        return self.bits * self.per_tick


@dataclass(frozen=True, slots=True)
class Budget:
    lines: tuple[BudgetLine, ...]
    loop_hz: float
    bitrate: int

    @property
    def bits_per_tick(self) -> float:
        return sum(line.bits_per_tick for line in self.lines)

    @property
    def load(self) -> float:
        return self.bits_per_tick * self.loop_hz / self.bitrate

    def describe(self) -> str:
        """``SYNC 51 + drive RPDO 1 95 + ...`` with the per-tick share of the rarer frames."""
        return " + ".join(
            f"{line.what} {line.bits}" + ("" if line.per_tick == 1 else f"×{line.per_tick:.3g}")
            for line in self.lines if line.per_tick)
