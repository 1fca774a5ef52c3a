"""Fault injection for the rig emulator: the ``--faults`` SPEC and the per-link effects.

SPEC is comma-separated ``name=value`` pairs, e.g.
``drop=0.01,corrupt=0.001,latency_ms=2,stuck_loadcell_after_s=1,nack=0.05,disconnect_after_s=1.5``.
Each fault is one a real rig shows: lost CAN frames, line noise on the stimulator's serial link,
a congested USB adapter, an ADC that stops converting, a stimulator refusing, a cable pulled.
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
}


@dataclass(frozen=True, slots=True)
class FaultSpec:
    """Faults to inject; times are rig time since the first enabled setpoint."""

    drop: float = 0.0
    corrupt: float = 0.0
    latency_ms: float = 0.0
    stuck_loadcell_after_s: float | None = None
    nack: float = 0.0
    disconnect_after_s: float | None = None

    @classmethod
    def parse(cls, spec: str) -> FaultSpec:
        """Parse SPEC; an unknown name or a value out of range raises ValueError naming it."""
        values: dict[str, float] = {}
        for item in filter(None, (part.strip() for part in spec.split(","))):
            name, sep, text = item.partition("=")
            name = name.strip()
            if name not in _RANGES:
                raise ValueError(f"--faults {name!r}: unknown fault; choose from "
                                 f"{', '.join(_RANGES)}")
            lo, hi, meaning = _RANGES[name]
            try:
                value = float(text) if sep else float("nan")
            except ValueError:
                value = float("nan")
            if not lo <= value <= hi:
                raise ValueError(f"--faults {name} = {text!r}: must be a number in "
                                 f"[{lo:g}, {hi:g}] ({meaning})")
            values[name] = value
        return cls(**values)

    def __str__(self) -> str:
        active = [f"{f.name}={getattr(self, f.name):g}" for f in fields(self)
                  if getattr(self, f.name) not in (None, 0.0)]
        return ",".join(active) or "none"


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
