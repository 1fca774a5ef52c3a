"""The offline executor: a protocol's steps run on the pure simulation, as fast as the CPU allows.

Trials go through :func:`hilctl.virtual_env.simulation.simulate`, run by the compiled engine
(:func:`hilctl.offline.sweep_engine.simulate_fast`, its series bit for bit), and are logged with the
same ``/hil/tick`` MCAP the rig writes (:mod:`hilctl.offline.trials`). Isometric contractions drive
the simulated rig's physics (:class:`hilctl.drivers.sim.plant.Plant`, VCM held, tendon in the
plant) with the pulse train the stimulator would deliver, read through its noisy load cell. One
preparation (drawn from ``seed``) serves the whole run, so it fatigues from step to step and
recovers during the rests, which pass for it in model time while the runner waits them out in
wall-clock time (it has already applied ``--time-scale``).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
from mcap.writer import CompressionType, Writer

from hilctl import __version__
from hilctl.drivers.sim.plant import Plant, PlantConfig
from hilctl.offline.sweep_engine import simulate_fast
from hilctl.offline.trials import write_offline_log
from hilctl.protocols.isometric import PRE_STIMULUS_S, isometric_results, pulse_times
from hilctl.protocols.plan import PlannedIsometric, PlannedTrial
from hilctl.protocols.runner import Provenance, StepOutcome, TrialOutcome
from hilctl.runs.timeline import RunTimeline
from hilctl.virtual_env.calibration_data import default_calibration
from hilctl.virtual_env.leg import Leg
from hilctl.virtual_env.metrics import trial_metrics
from hilctl.virtual_env.params import ModelParams
from hilctl.virtual_env.simulation import TrialSeries

ISOMETRIC_TOPIC = "/hil/isometric"
ISOMETRIC_SCHEMA: dict[str, Any] = {
    "title": "hilctl.IsometricSample",
    "type": "object",
    "properties": {
        "tick": {"type": "integer", "description": "tick index k"},
        "time_s": {"type": "number", "description": "k·dt since the recording started"},
        "force_n": {"type": "number", "description": "calibrated load-cell force"},
        "pulses": {"type": "integer", "description": "stimulus pulses triggered this tick"},
    },
    "required": ["tick", "time_s", "force_n", "pulses"],
}

class OfflineExecutor:
    """:class:`hilctl.protocols.runner.TrialExecutor` on the pure model; deterministic given
    ``seed``."""

    simulated = True

    def __init__(self, seed: int = 0, plant: PlantConfig | None = None,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        self.seed = seed
        self.plant_config = plant or PlantConfig()
        self.sleep = sleep
        self.timeline = RunTimeline()
        self.plant = Plant(self.plant_config, seed=seed)
        # the VCM holds the muscle at the leg's landing length, as the loop's contractions do
        params = ModelParams()
        landing_m = Leg(params).mtc_length(params.landing_height_m)
        if self.plant_config.series_elastic == "virtual":
            landing_m -= params.l_slack_m
        self.plant.command(landing_m - self.plant_config.zero_m, True)
        self.plant.advance(0.1)  # ... reached before the first contraction

    def run_trial(self, step: PlannedTrial, out_path: Path, provenance: Provenance
                  ) -> TrialOutcome:
        trial = step.trial
        series = simulate_fast(trial)
        if step.n_hops is not None:
            series = first_hops(series, step.n_hops)
        metrics = trial_metrics(series.columns, trial.params, series.collapsed)
        metrics["peak_force_n"] = float(series["force_n"].max()) if len(series) else 0.0
        write_offline_log(out_path, trial, series, "protocol-offline", provenance.trial_id,
                          self.timeline.start(trial.duration_s), n_hops=step.n_hops,
                          **{"protocol": provenance.model_dump(mode="json")})
        return TrialOutcome(status=StepOutcome.COLLAPSED if series.collapsed
                            else StepOutcome.COMPLETED,
                            metrics=metrics, mcap_path=out_path)

    def run_isometric(self, step: PlannedIsometric, out_path: Path, provenance: Provenance
                      ) -> TrialOutcome:
        dt = ModelParams().dt_s
        plant = self.plant
        # a step that names no amplitude or width pulses as the loop does: at the calibration's
        default = default_calibration()
        amplitude_v = step.amplitude_v if step.amplitude_v is not None else default.amplitude_v
        width_s = (step.pulse_width_ms * 1e-3 if step.pulse_width_ms is not None
                   else default.pulse_width_us * 1e-6)
        n_ticks = round((PRE_STIMULUS_S + step.duration_s) / dt)
        pulses = np.zeros(n_ticks, dtype=np.int64)
        times = pulse_times(step.rate_pps, step.train_s)
        for t in times:
            pulses[min(n_ticks - 1, round((PRE_STIMULUS_S + t) / dt))] += 1
        cfg = self.plant_config
        force = np.empty(n_ticks)
        for k in range(n_ticks):
            counts, _ = plant.loadcell_counts()
            force[k] = (counts - cfg.loadcell_offset_counts) * cfg.loadcell_n_per_count
            if pulses[k]:
                plant.pulse(amplitude_v, width_s, int(pulses[k]))
            plant.advance(dt)
        metrics = isometric_results(np.arange(n_ticks) * dt, force, PRE_STIMULUS_S + times[-1],
                                    step.rate_pps)
        metadata = {
            "hilctl.trial": {"trial_id": provenance.trial_id, "mode": "protocol-offline"},
            "hilctl.isometric": {**step.model_dump(mode="json", exclude={"field_sources"}),
                                 "mode": "protocol-offline", "pre_stimulus_s": PRE_STIMULUS_S},
            "hilctl.protocol": provenance.model_dump(mode="json"),
        }
        write_isometric_log(out_path, dt, force, pulses, metadata,
                            self.timeline.start(n_ticks * dt))
        return TrialOutcome(status=StepOutcome.COMPLETED, metrics=metrics, mcap_path=out_path)

    def rest(self, duration_s: float, wait_s: float) -> None:
        self.plant.rest(duration_s)
        self.timeline.rest(duration_s)
        self.sleep(wait_s)


def first_hops(series: TrialSeries, n_hops: int) -> TrialSeries:
    """``series`` cut at the touchdown that would start hop ``n_hops + 1``."""
    touchdowns = [k for k, kind in series.events if kind == "touchdown"]
    if len(touchdowns) <= n_hops:
        return series
    cut = touchdowns[n_hops]
    return TrialSeries(series.params, {k: v[:cut] for k, v in series.columns.items()},
                       collapsed=False, events=[(k, e) for k, e in series.events if k < cut])


def write_isometric_log(path: str | Path, dt_s: float, force_n: np.ndarray, pulses: np.ndarray,
                        metadata: Mapping[str, Mapping[str, Any]], start_time_ns: int = 0
                        ) -> None:
    """One message per tick on ``/hil/isometric`` (tick k at ``start_time_ns + k·dt``), and
    metadata records stored as JSON text."""
    with Path(path).open("wb") as f:
        writer = Writer(f, chunk_size=64 * 1024, compression=CompressionType.ZSTD,
                        enable_data_crcs=True)
        writer.start(profile="", library=f"hilctl {__version__}")
        schema = writer.register_schema(name=ISOMETRIC_SCHEMA["title"], encoding="jsonschema",
                                        data=json.dumps(ISOMETRIC_SCHEMA).encode())
        channel = writer.register_channel(topic=ISOMETRIC_TOPIC, message_encoding="json",
                                          schema_id=schema)
        for name, values in metadata.items():
            writer.add_metadata(name, {k: json.dumps(v) for k, v in values.items()})
        dt_ns = round(dt_s * 1e9)
        for k, (force, count) in enumerate(zip(force_n.tolist(), pulses.tolist(), strict=True)):
            record = {"tick": k, "time_s": k * dt_s, "force_n": force, "pulses": int(count)}
            t = start_time_ns + k * dt_ns
            writer.add_message(channel, log_time=t, publish_time=t, sequence=k,
                               data=json.dumps(record, allow_nan=False).encode())
        writer.finish()
