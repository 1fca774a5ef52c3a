"""The HIL coupling studied in lock-step: the real-time tick against the simulated rig's physics.

The loop's :class:`~virtual_env.hil.HilController` drives :class:`drivers.sim.plant.Plant` (servo,
muscle, load cell with noise and 24-bit quantisation, encoder) tick by tick, without a clock or
wires, so a 15 s trial takes seconds and the thesis's split (virtual series elastic element) can
be mapped over gains and offsets (MODEL.md §8). ``hilctl run --rig sim`` runs the same tick over
the real transports; this module answers "is the coupling stable?" quickly and deterministically.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drivers.sim.plant import Plant, PlantConfig
from virtual_env.controller import Phase
from virtual_env.hil import CouplingParams, HilController, SeriesElastic
from virtual_env.metrics import trial_metrics
from virtual_env.params import Trial

#: A force burst this far above the local trend, at the Nyquist rate, marks an unstable coupling.
_CHATTER_N = 0.05


@dataclass(frozen=True)
class LockstepResult:
    metrics: dict
    chatter_n: float  # largest tick-to-tick alternating force component
    collapsed: bool
    pulses: int

    @property
    def stable(self) -> bool:
        return not self.collapsed and self.chatter_n < _CHATTER_N


def run_lockstep(trial: Trial, coupling: CouplingParams, seed: int = 0) -> LockstepResult:
    """One trial of the HIL tick against the rig plant, sampled once per tick."""
    p = trial.params
    plant_config = PlantConfig(series_elastic=coupling.series_elastic.value,
                               vcm_zero_m=coupling.zero_m, f_max_pps=coupling.f_max_pps)
    plant = Plant(plant_config, seed, p)
    n_per_count, offset = plant_config.loadcell_n_per_count, plant_config.loadcell_offset_counts
    hil = HilController(p, coupling)
    hs = hil.initial_state(trial)
    first = hs.controller.l_mtc_frozen_m - (
        hil.muscle.se_length(0.0) if coupling.series_elastic == SeriesElastic.VIRTUAL else 0.0)
    plant.command(first - coupling.zero_m, True)
    plant.advance(0.2)  # the approach: settle at the first length
    rows = []
    for k in range(trial.ticks):
        counts, _ = plant.loadcell_counts()
        force = (counts - offset) * n_per_count
        model_time = hs.controller.model_time_s
        hs, out = hil.update(hs, force)
        t = out.tick
        rows.append((k, t.phase, t.y_m, t.ydot_m_per_s, force, model_time))
        if t.phase == Phase.COLLAPSED:
            break
        plant.command(out.setpoint_um * 1e-6, True)
        if out.pulse:
            plant.pulse()
        plant.advance(p.dt_s)
    table = np.array(rows)
    columns = {"phase": table[:, 1].astype(np.int8), "y_m": table[:, 2],
               "ydot_m_per_s": table[:, 3], "force_n": table[:, 4],
               "model_time_s": table[:, 5]}
    collapsed = rows[-1][1] == Phase.COLLAPSED
    f = columns["force_n"]
    alternating = np.abs(f[2:] - 2.0 * f[1:-1] + f[:-2]) / 4.0 if f.size > 2 else np.zeros(1)
    return LockstepResult(trial_metrics(columns, p, collapsed), float(alternating.max()),
                          collapsed, plant.pulses_seen)
