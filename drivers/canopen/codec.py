"""PDO codecs: one ``struct.Struct`` per PDO, compiled once from the configured mapping.

The ``canopen`` library packs a PDO variable by variable through its object dictionary, which is
right for bring-up and far too slow for a 0.5 ms tick; here a PDO's whole payload is one
``pack``/``unpack`` of positional integers in mapping order. Tests check them byte for byte
against the library's own PDO encoding over random values.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from dataclasses import dataclass

from hilctl.drivers.canopen.plan import Pdo


@dataclass(frozen=True, slots=True)
class PdoCodec:
    """One PDO's COB-ID, length and compiled codecs (values in mapping order)."""

    cob_id: int
    length: int
    encode: Callable[..., bytes]
    decode: Callable[[bytes | bytearray], tuple[int, ...]]
    #: (lowest, highest) raw value of each entry: what ``encode`` accepts.
    ranges: tuple[tuple[int, int], ...]


def _range(fmt: str) -> tuple[int, int]:
    bits = 8 * struct.calcsize(fmt)
    return (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if fmt.islower() else (0, (1 << bits) - 1)


def pdo_codec(pdo: Pdo) -> PdoCodec:
    layout = struct.Struct(pdo.struct_format)
    return PdoCodec(pdo.cob_id, layout.size, layout.pack, layout.unpack,
                    tuple(_range(e.fmt) for e in pdo.entries))
