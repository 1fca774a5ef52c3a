"""Fault injection for the rig emulator: the ``--faults`` SPEC and the per-link effects.

SPEC is comma-separated ``name=value`` pairs, e.g.
``drop=0.01,corrupt=0.001,latency_ms=2,stuck_loadcell_after_s=1,nack=0.05,disconnect_after_s=1.5``.
Each fault is one a real rig shows: lost CAN frames, line noise on the stimulator's serial link,
a congested USB adapter, an ADC that stops converting, a stimulator refusing, a cable pulled.
The CANopen rig's slaves add theirs (``emcy_after_s=1,emcy_code=0x2310``, ...): an EMCY, a
heartbeat that stops, a drive that faults without an EMCY, TPDOs that go missing for a while, an
encoder that slips past the following-error window.
All randomness comes from the emulator's seeded generator, so a faulted run is reproducible.
"""

from __future__ import annotations

import random
from collections import deque
from dataclasses import dataclass, fields

_RANGES = {
    "drop": (0.0, 1.0, "probability that a CAN frame from the rig is lost"),
    "corrupt": (0.0, 1.0, "probability that a stimulator reply byte is flipped"),
    "latency_ms": (0.0, 1000.0, "delay added to every CAN frame from the rig"),
    "stuck_loadcell_after_s": (0.0, 1e6, "the load cell repeats its last counts from then on"),
    "nack": (0.0, 1.0, "probability that the stimulator refuses a trigger"),
    "disconnect_after_s": (0.0, 1e6, "the rig falls silent on both links from then on"),
    "emcy_after_s": (0.0, 1e6, "the drive sends the EMCY emcy_code and faults"),
    "emcy_code": (0x1000, 0xFFFF, "the EMCY's error code (CiA 301), e.g. 0x2310"),
    "heartbeat_stop_after_s": (0.0, 1e6, "the drive's heartbeat stops"),
    "statusword_fault_after_s": (0.0, 1e6, "the drive faults, reporting it in its statusword "
                                           "alone (no EMCY)"),
    "tpdo_dropout_after_s": (0.0, 1e6, "the slaves send no TPDO for tpdo_dropout_ticks"),
    "tpdo_dropout_ticks": (1.0, 1e6, "how many ticks the TPDOs stay away"),
    "following_error_after_s": (0.0, 1e6, "the drive's encoder slips past its following-error "
                                          "window"),
}
#: Faults of the serial stimulator, which a CANopen rig does not have.
SERIAL_STIMULATOR_FAULTS = ("corrupt", "nack")
#: Faults of the CANopen slaves, which today's rig does not have.
CANOPEN_FAULTS = ("emcy_after_s", "emcy_code", "heartbeat_stop_after_s",
                  "statusword_fault_after_s", "tpdo_dropout_after_s", "tpdo_dropout_ticks",
                  "following_error_after_s")
_INTEGER_FAULTS = ("emcy_code", "tpdo_dropout_ticks")


@dataclass(frozen=True, slots=True)
class FaultSpec:
    """Faults to inject; times are rig time since the first enabled setpoint."""

    drop: float = 0.0
    corrupt: float = 0.0
    latency_ms: float = 0.0
    stuck_loadcell_after_s: float | None = None
    nack: float = 0.0
    disconnect_after_s: float | None = None
    emcy_after_s: float | None = None
    emcy_code: int = 0x2310
    heartbeat_stop_after_s: float | None = None
    statusword_fault_after_s: float | None = None
    tpdo_dropout_after_s: float | None = None
    tpdo_dropout_ticks: int = 20
    following_error_after_s: float | None = None

    @classmethod
    def parse(cls, spec: str) -> FaultSpec:
        """Parse SPEC; an unknown name or a value out of range raises ValueError naming it."""
        values: dict[str, float | int] = {}
        for item in filter(None, (part.strip() for part in spec.split(","))):
            name, sep, text = item.partition("=")
            name = name.strip()
            if name not in _RANGES:
                raise ValueError(f"--faults {name!r}: unknown fault; choose from "
                                 f"{', '.join(_RANGES)}")
            lo, hi, meaning = _RANGES[name]
            value: float | int
            try:
                value = (int(text, 0) if name in _INTEGER_FAULTS else float(text)) if sep \
                    else float("nan")
            except ValueError:
                value = float("nan")
            if not lo <= value <= hi:
                raise ValueError(f"--faults {name} = {text!r}: must be a number in "
                                 f"[{lo:g}, {hi:g}] ({meaning})")
            values[name] = value
        return cls(**values)  # type: ignore[arg-type]

    def check_protocol(self, protocol: str) -> None:
        """Raise ValueError naming each fault set here that a rig speaking ``protocol``
        (``hilrig`` or ``canopen``) cannot show."""
        names: tuple[str, ...]
        if protocol == "canopen":
            names, why = SERIAL_STIMULATOR_FAULTS, ("a fault of the serial stimulator; the "
                                                    "CANopen rig's is on its I/O module")
        else:
            names, why = CANOPEN_FAULTS, "a fault of the CANopen slaves (--protocol canopen)"
        defaults = FaultSpec()
        given = [name for name in names if getattr(self, name) != getattr(defaults, name)]
        if given:
            raise ValueError("; ".join(f"--faults {name}: {why}" for name in given))

    def __str__(self) -> str:
        defaults = FaultSpec()
        active = [f"{f.name}={_text(f.name, getattr(self, f.name))}" for f in fields(self)
                  if getattr(self, f.name) not in (None, 0.0, getattr(defaults, f.name))]
        return ",".join(active) or "none"


def _text(name: str, value: float) -> str:
    return f"0x{value:04X}" if name == "emcy_code" else f"{value:g}"


class FrameFaults:
    """What the rig's CAN link does to the frames it sends: ``drop`` loses some, ``latency_ms``
    delays them all; counted. One for each emulator, whatever protocol its frames carry."""

    def __init__(self, faults: FaultSpec, rng: random.Random) -> None:
        self._drop = faults.drop
        self._latency = faults.latency_ms > 0.0
        self._delay = DelayLine(faults.latency_ms * 1e-3)
        self._rng = rng
        self.sent = 0
        self.dropped = 0

    def apply(self, now_s: float, frames: list[tuple[int, bytes]]) -> list[tuple[int, bytes]]:
        if self._drop:
            rng = self._rng
            kept = [f for f in frames if rng.random() >= self._drop]
            self.dropped += len(frames) - len(kept)
            frames = kept
        if self._latency:
            for frame in frames:
                self._delay.push(now_s, frame)
            frames = self._delay.pop_due(now_s)  # type: ignore[assignment]
        self.sent += len(frames)
        return frames


class DelayLine:
    """Holds items until ``latency_s`` of rig time has passed; order is kept."""

    __slots__ = ("_latency_s", "_queue")

    def __init__(self, latency_s: float) -> None:
        self._latency_s = latency_s
        self._queue: deque[tuple[float, object]] = deque()

    def push(self, now_s: float, item: object) -> None:
        self._queue.append((now_s + self._latency_s, item))

    def pop_due(self, now_s: float) -> list[object]:
        queue, out = self._queue, []
        while queue and queue[0][0] <= now_s + 1e-12:
            out.append(queue.popleft()[1])
        return out


def corrupt_bytes(data: bytes, rate: float, rng: random.Random) -> bytes:
    """Flip one random bit in each byte with probability ``rate``."""
    if rate <= 0.0 or not data:
        return data
    out = bytearray(data)
    for i in range(len(out)):
        if rng.random() < rate:
            out[i] ^= 1 << rng.randrange(8)
    return bytes(out)
