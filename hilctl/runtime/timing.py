"""Per-tick timing statistics: exact arrays for the trial summary, a histogram for live status.

The live histogram costs one list increment per tick and answers percentiles in constant time,
so ``GET /status`` never makes the loop sort anything between ticks.
"""

from __future__ import annotations

from array import array

import numpy as np

_BUCKET_US = 1.0
_BUCKETS = 5000  # 0–5 ms in 1 µs buckets; later lands in the last one


class LiveHistogram:
    __slots__ = ("count", "counts", "max_us")

    def __init__(self) -> None:
        self.counts = [0] * _BUCKETS
        self.count = 0
        self.max_us = 0.0

    def add(self, us: float) -> None:
        i = int(us)
        self.counts[i if 0 <= i < _BUCKETS else (_BUCKETS - 1 if i > 0 else 0)] += 1
        self.count += 1
        if us > self.max_us:
            self.max_us = us

    def percentile(self, q: float) -> float:
        """Upper edge of the bucket holding quantile ``q`` (0–1); 0 when empty."""
        if not self.count:
            return 0.0
        rank, seen = q * self.count, 0
        for i, n in enumerate(self.counts):
            seen += n
            if seen >= rank:
                return min((i + 1) * _BUCKET_US, self.max_us)
        return self.max_us

    def summary(self) -> dict[str, float]:
        """The same quantiles as a trial's summary (:func:`_quantiles`), to the bucket."""
        return {"p50": self.percentile(0.5), "p99": self.percentile(0.99),
                "p999": self.percentile(0.999), "max": self.max_us}


class TickTimes:
    """Lateness and TET of every tick of one trial, preallocated."""

    def __init__(self, capacity: int) -> None:
        self.lateness_us = array("d", bytes(8 * capacity))
        self.tet_us = array("d", bytes(8 * capacity))
        self.n = 0

    def summary(self) -> dict:
        return {"lateness_us": _quantiles(np.frombuffer(self.lateness_us, count=self.n)),
                "tet_us": _quantiles(np.frombuffer(self.tet_us, count=self.n))}


def _quantiles(values: np.ndarray) -> dict[str, float]:
    """The median, p99, p99.9 and maximum of a trial's per-tick times (zeros for none)."""
    if not len(values):
        return {"p50": 0.0, "p99": 0.0, "p999": 0.0, "max": 0.0}
    q = np.percentile(values, [50, 99, 99.9])
    return {"p50": float(q[0]), "p99": float(q[1]), "p999": float(q[2]),
            "max": float(values.max())}
