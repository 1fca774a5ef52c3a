"""A trial's hop-by-hop trend: each hop's apex and stance peak force, and whether the
preparation fatigued.

A preparation that fatigues pushes less at every stance; the leg sinks lower hop after hop until
the VCM command leaves its travel and a safety limit ends the trial. That end is right, but the
limit alone would blame the VCM: the fault must say that the preparation fatigued, with the
trend that shows it. The loop keeps the trend as it runs (:class:`HopTracker`: O(1) work a tick,
two floats a hop) and ``hilctl analyze`` computes the same from the file's hop table, both
through :func:`hop_trend`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

from hilctl.virtual_env.controller import Phase
from hilctl.virtual_env.params import ModelParams

#: Hops averaged at each end of the trend (the first ones against the last ones).
TREND_HOPS = 5
#: The last hops' mean peak force below this share of the first hops': the preparation fatigued.
FATIGUE_FORCE_RATIO = 0.7

_STANCE, _FLIGHT = int(Phase.STANCE), int(Phase.FLIGHT)


def _mean(values: Sequence[float]) -> float:
    return math.fsum(values) / len(values) if values else math.nan


def hop_trend(apexes_m: Sequence[float], peak_forces_n: Sequence[float]) -> dict | None:
    """The first :data:`TREND_HOPS` hops against the last: mean peak force (complete stances)
    and mean apex above landing; None with fewer than twice that many stances."""
    n = len(peak_forces_n)
    if n < 2 * TREND_HOPS:
        return None
    first_n, last_n = _mean(peak_forces_n[:TREND_HOPS]), _mean(peak_forces_n[-TREND_HOPS:])
    apexes = apexes_m if len(apexes_m) >= 2 * TREND_HOPS else ()
    return {"hops": n,
            "peak_force_n": [round(first_n, 4), round(last_n, 4)],
            "apex_m": [round(_mean(apexes[:TREND_HOPS]), 5), round(_mean(apexes[-TREND_HOPS:]), 5)]
            if apexes else None,
            "fatigued": bool(last_n < FATIGUE_FORCE_RATIO * first_n)}


def trend_words(trend: Mapping) -> str:
    """'peak force 1.78 → 0.47 N, apex 45.2 → 3.1 mm, the first 5 of 121 hops against the
    last 5'."""
    first_n, last_n = trend["peak_force_n"]
    words = f"peak force {first_n:.2f} → {last_n:.2f} N"
    if trend.get("apex_m"):
        first_m, last_m = trend["apex_m"]
        words += f", apex {first_m * 1e3:.1f} → {last_m * 1e3:.1f} mm"
    return f"{words}, the first {TREND_HOPS} of {trend['hops']} hops against the last {TREND_HOPS}"


class HopTracker:
    """Each hop's apex (y + ẏ²/2g where ẏ turns in flight, as the metrics find it) and stance
    peak force (closed at take-off, as the hop table's), kept tick by tick."""

    __slots__ = ("_peak", "_phase", "_two_g", "_y_land", "_ydot", "apexes_m", "peak_forces_n")

    def __init__(self, params: ModelParams) -> None:
        self._two_g = 2.0 * params.g_m_per_s2
        self._y_land = params.landing_height_m
        self._phase = -1
        self._ydot = 0.0
        self._peak = -math.inf
        self.apexes_m: list[float] = []
        self.peak_forces_n: list[float] = []

    def update(self, phase: int, y_m: float, ydot_m_per_s: float, force_n: float) -> None:
        if phase == _STANCE:
            if force_n > self._peak:
                self._peak = force_n
        elif phase == _FLIGHT:
            if self._phase == _STANCE:
                self.peak_forces_n.append(self._peak)
                self._peak = -math.inf
            elif self._phase == _FLIGHT and self._ydot > 0.0 >= ydot_m_per_s:
                self.apexes_m.append(y_m + ydot_m_per_s ** 2 / self._two_g - self._y_land)
        self._phase, self._ydot = phase, ydot_m_per_s

    def trend(self) -> dict | None:
        return hop_trend(self.apexes_m, self.peak_forces_n)
