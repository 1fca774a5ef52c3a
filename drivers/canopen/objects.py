"""Object addresses and the standard objects hilctl configures (CiA 301, 402, 401).

A rig file names objects as ``"0xIIII:SS"``; a vendor's EDS may put a signal anywhere, but the
communication objects and the drive's power state machine are at the indices the profiles fix,
so those are named here once.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from canopen.objectdictionary import datatypes

_ADDRESS = re.compile(r"0x([0-9A-Fa-f]{4}):([0-9A-Fa-f]{2})")
#: How a rig file writes an object, for the message that refuses another spelling.
ADDRESS_FORM = "'0xIIII:SS' (hexadecimal index and sub-index)"


@dataclass(frozen=True, slots=True)
class Address:
    index: int
    subindex: int

    def __str__(self) -> str:
        return f"0x{self.index:04X}:{self.subindex:02X}"


def parse_address(text: str) -> Address:
    """``"0x6401:01"`` → Address(0x6401, 1); anything else is a ValueError."""
    match = _ADDRESS.fullmatch(text)
    if match is None:
        raise ValueError(f"not {ADDRESS_FORM}")
    return Address(int(match[1], 16), int(match[2], 16))


#: The integer types a PDO signal may have: CANopen data type → (struct format, bits).
PDO_TYPES: dict[int, tuple[str, int]] = {
    datatypes.BOOLEAN: ("B", 8), datatypes.UNSIGNED8: ("B", 8), datatypes.INTEGER8: ("b", 8),
    datatypes.UNSIGNED16: ("H", 16), datatypes.INTEGER16: ("h", 16),
    datatypes.UNSIGNED32: ("I", 32), datatypes.INTEGER32: ("i", 32),
}

# -- CiA 301 communication objects ----------------------------------------------------------------
DEVICE_TYPE = Address(0x1000, 0)
ERROR_REGISTER = Address(0x1001, 0)
SYNC_COB_ID = Address(0x1005, 0)
CONSUMER_HEARTBEAT = Address(0x1016, 1)
PRODUCER_HEARTBEAT = Address(0x1017, 0)
IDENTITY_INDEX = 0x1018
RPDO_COMM, RPDO_MAP, TPDO_COMM, TPDO_MAP = 0x1400, 0x1600, 0x1800, 0x1A00
#: Base COB-IDs of the pre-defined connection set: PDO n of node k is base + 0x100·(n−1) + k.
RPDO_BASE, TPDO_BASE = 0x200, 0x180
SYNC_ID, EMCY_BASE, HEARTBEAT_BASE = 0x080, 0x080, 0x700
#: PDO communication parameter: the COB-ID's bit 31 switches the PDO off while it is remapped.
PDO_INVALID = 1 << 31
#: Transmission type 1: a TPDO is sent at every SYNC, an RPDO applied at the next SYNC.
SYNCHRONOUS = 1

# -- CiA 402 drive objects -----------------------------------------------------------------------
CONTROLWORD = Address(0x6040, 0)
STATUSWORD = Address(0x6041, 0)
MODES_OF_OPERATION = Address(0x6060, 0)
MODES_OF_OPERATION_DISPLAY = Address(0x6061, 0)
FOLLOWING_ERROR_WINDOW = Address(0x6065, 0)
INTERPOLATION_PERIOD_VALUE = Address(0x60C2, 1)
INTERPOLATION_PERIOD_INDEX = Address(0x60C2, 2)
SUPPORTED_DRIVE_MODES = Address(0x6502, 0)
#: Mode of operation 8, cyclic synchronous position, and its bit in 0x6502.
CSP_MODE = 8
CSP_SUPPORTED_BIT = 1 << 7
POSITION_ACTUAL = Address(0x6064, 0)
TARGET_POSITION = Address(0x607A, 0)
