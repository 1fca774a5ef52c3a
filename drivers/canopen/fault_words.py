"""Fault words: EMCY error codes in the words of CiA 301's error-code classes and CiA 402's
drive codes, so that a fault reads "EMCY 0x2310 from node 1 (drive): continuous over-current"
instead of a number to look up on the bench.

A code is named by its own entry when there is one, else by its class: the table is searched
from the exact code through its sub-class and class (0x2312 → 0x2310 → 0x2300 → 0x2000).
"""

from __future__ import annotations

#: CiA 301's classes and sub-classes, and CiA 402's drive-specific codes.
ERROR_CODES: dict[int, str] = {
    0x0000: "error reset or no error",
    0x1000: "generic error",
    0x2000: "current",
    0x2100: "current, device input side",
    0x2200: "current inside the device",
    0x2300: "current, device output side",
    0x2310: "continuous over-current",
    0x2320: "short circuit or earth leakage",
    0x2330: "earth leakage",
    0x2340: "short circuit",
    0x3000: "voltage",
    0x3100: "mains voltage",
    0x3110: "mains over-voltage",
    0x3120: "mains under-voltage",
    0x3200: "voltage inside the device",
    0x3210: "DC link over-voltage",
    0x3220: "DC link under-voltage",
    0x3300: "output voltage",
    0x4000: "temperature",
    0x4100: "ambient temperature",
    0x4200: "device temperature",
    0x4210: "excess device temperature",
    0x4300: "drive temperature",
    0x4310: "excess drive temperature",
    0x5000: "device hardware",
    0x5100: "supply voltage of the electronics",
    0x5500: "data storage",
    0x6000: "device software",
    0x6100: "internal software",
    0x6200: "user software",
    0x6300: "data set",
    0x6320: "parameter error",
    0x7000: "additional modules",
    0x7100: "power (motor)",
    0x7121: "motor blocked",
    0x7300: "sensor",
    0x7305: "incremental sensor 1 fault",
    0x8000: "monitoring",
    0x8100: "communication",
    0x8110: "CAN overrun (objects lost)",
    0x8120: "CAN in error passive mode",
    0x8130: "life guard or heartbeat error",
    0x8140: "recovered from bus off",
    0x8150: "CAN-ID collision",
    0x8200: "protocol error",
    0x8210: "PDO not processed: length error",
    0x8220: "PDO length exceeded",
    0x8240: "unexpected SYNC data length",
    0x8250: "RPDO timeout",
    0x8400: "velocity speed controller",
    0x8500: "position controller",
    0x8600: "positioning controller",
    0x8611: "following error",
    0x8612: "reference limit",
    0x9000: "external error",
    0xF000: "additional functions",
    0xFF00: "device specific",
}


def error_words(code: int) -> str:
    """The words of ``code``: its own entry, else its sub-class's or class's."""
    for mask in (0xFFFF, 0xFFF0, 0xFF00, 0xF000):
        words = ERROR_CODES.get(code & mask)
        if words is not None:
            return words
    return "unknown error code"


def emcy_words(code: int, node_id: int, node: str) -> str:
    """``EMCY 0x2310 from node 1 (drive): continuous over-current``."""
    return f"EMCY 0x{code:04X} from node {node_id} ({node}): {error_words(code)}"
