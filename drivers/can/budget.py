"""Bus-load budget of classic CAN: what the DBC's per-tick frames cost at the loop rate.

At 1 Mbit/s a 0.5 ms tick has room for 500 bit times; an 8-byte frame needs up to 135 of them.
The budget uses the worst case of bit stuffing so that a figure under the limit holds for any
payload, and it is checked when the rig configuration is loaded, not discovered on the bench.
"""

from __future__ import annotations

from collections.abc import Iterable

from hilctl.drivers.can.codec import MessageCodec

#: Bus load above which a configuration is refused.
MAX_BUS_LOAD = 0.70
#: Bits of a classic base-format (11-bit id) data frame outside the data field, including the
#: 3-bit interframe space: SOF 1, id 11, RTR 1, IDE 1, r0 1, DLC 4, CRC 15, CRC delim 1,
#: ACK 2, EOF 7, IFS 3.
_FIXED_BITS = 47
#: Bits exposed to stuffing (SOF to CRC) outside the data field.
_STUFFED_FIXED_BITS = 34


def frame_bits_worst_case(dlc: int) -> int:
    """Bus bit times of one base frame with ``dlc`` data bytes under worst-case stuffing."""
    stuffed = _STUFFED_FIXED_BITS + 8 * dlc
    return _FIXED_BITS + 8 * dlc + (stuffed - 1) // 4


def bus_load(codecs: Iterable[MessageCodec], loop_hz: float, bitrate: int) -> float:
    """Fraction of the bus used by every message sent ``frames_per_tick`` times per tick."""
    bits_per_tick = sum(c.frames_per_tick * frame_bits_worst_case(c.length) for c in codecs)
    return bits_per_tick * loop_hz / bitrate
