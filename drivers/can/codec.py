"""Hot-path CAN codecs: plain ``struct`` layouts compiled from the DBC at start-up.

cantools is the reference (and reads the DBC), but it walks signal lists and dictionaries for
every frame, ~20–40 µs; the 2 kHz tick has no time for that. So each message of the DBC is
turned, once, into a ``struct.Struct`` over its bytes plus a generated pair of functions that
take and return the signals as positional integers, in DBC order. Tests check the generated codecs
byte for byte against cantools over random values; a DBC the compiler cannot lay out (big-endian,
scaled or straddling signals) is refused at start-up, never silently mis-encoded.

Conventions of the compiled codecs: values are raw integers (the DBC's signals here are all scale
1, offset 0); unsigned fields are masked, so sequence counters wrap mod 2^n for free; signed
whole-byte fields are range-checked by ``struct`` (``struct.error`` on overflow).
"""

from __future__ import annotations

import functools
import struct
from collections.abc import Callable
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import cantools

#: The one DBC of the rig, shipped as package data.
DEFAULT_DBC = Path(str(resources.files("hilctl.drivers.can") / "hilrig.dbc"))

#: A frame's payload: bytes on the fast SLCAN path, a bytearray in a python-can Message.
FrameData = bytes | bytearray

_WORD_FORMATS = {(8, False): "B", (8, True): "b", (16, False): "H", (16, True): "h",
                 (32, False): "I", (32, True): "i", (24, False): "HB", (24, True): "Hb"}


class DbcLayoutError(ValueError):
    """The DBC has a signal the struct compiler cannot lay out exactly."""


@dataclass(frozen=True, slots=True)
class MessageCodec:
    """One message: its id, length, signal names (in argument order) and compiled codecs."""

    name: str
    frame_id: int
    length: int
    signal_names: tuple[str, ...]
    frames_per_tick: int
    encode: Callable[..., bytes]
    decode: Callable[[FrameData], tuple[int, ...]]


def load_codecs(dbc_path: Path = DEFAULT_DBC) -> dict[str, MessageCodec]:
    """Compile every message of ``dbc_path``; keyed by message name."""
    db = cantools.database.load_file(str(dbc_path))
    if not isinstance(db, cantools.database.can.Database):
        raise DbcLayoutError(f"{dbc_path}: a diagnostics database, not a CAN one")
    return {m.name: compile_message(m) for m in db.messages}


@functools.cache
def default_codecs() -> dict[str, MessageCodec]:
    """The shipped DBC, compiled once per process."""
    return load_codecs(DEFAULT_DBC)


def compile_message(message: cantools.database.Message) -> MessageCodec:
    """Compile one cantools message into a struct layout and generated encode/decode."""
    signals = list(message.signals)
    for sig in signals:
        if sig.byte_order != "little_endian" or sig.scale != 1 or sig.offset != 0:
            raise DbcLayoutError(
                f"{message.name}.{sig.name}: only little-endian raw integer signals "
                f"(scale 1, offset 0) are supported, got {sig.byte_order}, "
                f"scale {sig.scale}, offset {sig.offset}"
            )
        if sig.is_multiplexer or sig.multiplexer_ids:
            raise DbcLayoutError(f"{message.name}.{sig.name}: multiplexed signals unsupported")
    args = [sig.name for sig in signals]
    # generated code names the values v0, v1, ... so no DBC name can shadow or inject anything
    var = {name: f"v{i}" for i, name in enumerate(args)}
    fmt = "<"
    pack_args: list[str] = []
    unpack_names: list[str] = []
    decode_exprs: dict[str, str] = {}
    byte = 0
    while byte < message.length:
        whole = [s for s in signals
                 if s.start == 8 * byte and (s.length, s.is_signed) in _WORD_FORMATS]
        inside = [s for s in signals if s.start // 8 == byte and
                  (s.start + s.length - 1) // 8 == byte and s.length < 8]
        slot = f"s{len(unpack_names)}"
        if whole:
            sig = whole[0]
            v = var[sig.name]
            word = _WORD_FORMATS[(sig.length, sig.is_signed)]
            fmt += word
            mask = (1 << sig.length) - 1
            if sig.length == 24:
                lo, hi = f"{slot}a", f"{slot}b"
                high = f"{v} >> 16" if sig.is_signed else f"({v} >> 16) & 0xFF"
                pack_args += [f"{v} & 0xFFFF", high]
                unpack_names += [lo, hi]
                decode_exprs[sig.name] = f"{lo} | ({hi} << 16)"
            else:
                pack_args.append(v if sig.is_signed else f"{v} & {mask}")
                unpack_names.append(slot)
                decode_exprs[sig.name] = slot
            byte += sig.length // 8
        elif inside:
            fmt += "B"
            parts = []
            for sig in inside:
                shift, mask = sig.start - 8 * byte, (1 << sig.length) - 1
                parts.append(f"(({var[sig.name]} & {mask}) << {shift})")
                field = f"(({slot} >> {shift}) & {mask})"
                if sig.is_signed:
                    sign = 1 << (sig.length - 1)
                    field = f"({field} ^ {sign}) - {sign}"
                decode_exprs[sig.name] = field
            pack_args.append(" | ".join(parts))
            unpack_names.append(slot)
            byte += 1
        elif not any(s.start // 8 <= byte <= (s.start + s.length - 1) // 8 for s in signals):
            fmt += "x"
            byte += 1
        else:
            raise DbcLayoutError(
                f"{message.name}: byte {byte} holds a signal that is neither byte-aligned "
                "8/16/24/32 bits nor inside one byte"
            )
    missing = set(args) - set(decode_exprs)
    if missing:
        raise DbcLayoutError(f"{message.name}: signals {sorted(missing)} could not be laid out")
    layout = struct.Struct(fmt)
    if layout.size != message.length:
        raise DbcLayoutError(f"{message.name}: layout {fmt!r} is {layout.size} bytes, "
                             f"DLC is {message.length}")
    unpacked = ", ".join(unpack_names) + ("," if len(unpack_names) == 1 else "")
    source = (
        f"def encode({', '.join(var[a] for a in args)}):\n"
        f"    return _pack({', '.join(pack_args)})\n"
        f"def decode(data):\n"
        f"    {unpacked} = _unpack(data)\n"
        f"    return ({', '.join(decode_exprs[a] for a in args)},)\n"
    )
    namespace: dict[str, object] = {"_pack": layout.pack, "_unpack": layout.unpack}
    exec(compile(source, f"<codec {message.name}>", "exec"), namespace)
    attr = message.dbc.attributes.get("FramesPerTick") if message.dbc else None
    return MessageCodec(
        name=message.name,
        frame_id=message.frame_id,
        length=message.length,
        signal_names=tuple(args),
        frames_per_tick=int(attr.value) if attr is not None else 0,
        encode=namespace["encode"],  # type: ignore[arg-type]
        decode=namespace["decode"],  # type: ignore[arg-type]
    )
