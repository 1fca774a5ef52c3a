"""Offline trials end to end: run the model, score it, and write the same MCAP the rig writes."""

from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass
from pathlib import Path

from hilctl import __version__
from hilctl.offline.rig_check import rig_outcome
from hilctl.offline.sweep_engine import load_kernel, simulate_fast
from hilctl.recording.trial_log import EVENTS_TOPIC, TICK_FIELDS, TrialLogWriter
from hilctl.runtime.safety import SafetyLimits
from hilctl.runtime.status import TrialStatus
from hilctl.virtual_env.hil import CouplingParams
from hilctl.virtual_env.metrics import trial_metrics
from hilctl.virtual_env.params import Trial
from hilctl.virtual_env.preparation import PreparationParams
from hilctl.virtual_env.simulation import TrialSeries, simulate, simulate_reference
from hilctl.virtual_env.stimulation import StimulationMap


@dataclass(frozen=True)
class OfflineResult:
    series: TrialSeries
    metrics: dict
    wall_s: float
    #: How the trial ended, in ``hilctl run``'s words: a prediction held to the rig's limits
    #: may end ``failed``, with its ``faults`` (:mod:`hilctl.offline.rig_check`).
    status: TrialStatus = TrialStatus.DONE
    faults: tuple[dict, ...] = ()

    def summary(self) -> dict:
        """The metrics with the trial's ``status`` and ``faults``, as ``run --json`` has them."""
        return {"status": self.status.value, "faults": list(self.faults), **self.metrics}


def run_offline(trial: Trial, n_sub: int | None = None,
                prediction: tuple[PreparationParams, StimulationMap] | None = None,
                coupling: CouplingParams | None = None, limits: SafetyLimits | None = None
                ) -> OfflineResult:
    """Simulate ``trial`` (the default scheme, or the ode5 reference with ``n_sub`` sub-steps);
    with ``prediction``, on that fitted preparation through that stimulation map, held to the
    limits of a rig with ``coupling`` (default: the simulated rigs') and ``limits`` (default:
    the loop's), so that it ends as the HIL trial would.

    The default scheme runs on the compiled engine, which returns ``simulate``'s series bit for
    bit at 40× its speed; the preparation and the reference have only their model code. The
    kernel is loaded before the clock starts: ``wall_s`` times the trial, not numba's cache.
    """
    if prediction is None and n_sub is None:
        load_kernel()
    start = time.perf_counter()
    if prediction is not None:
        series = simulate(trial, *prediction)
    elif n_sub is not None:
        series = simulate_reference(trial, n_sub)
    else:
        series = simulate_fast(trial)
    wall_s = time.perf_counter() - start
    if prediction is not None:
        status, faults = rig_outcome(series, coupling or CouplingParams(), limits)
    else:
        status, faults = (TrialStatus.COLLAPSED if series.collapsed else TrialStatus.DONE), []
    return OfflineResult(series, trial_metrics(series.columns, trial.params, series.collapsed),
                         wall_s, status, tuple(faults))


def trial_metadata(trial: Trial, mode: str, trial_id: str | None = None, **extra: object
                   ) -> dict[str, dict]:
    """The metadata records every trial file carries, offline or real-time. ``trial_id``: the
    id the trial is known by (its registry row's, or one its writer makes up)."""
    return {
        "hilctl.params": trial.params.model_dump(mode="json"),
        "hilctl.trial": {"trial_id": trial_id,
                         "initial_height_m": trial.initial_height_m,
                         "duration_s": trial.duration_s, "mode": mode, **extra},
        "hilctl.software": {"version": __version__},
    }


def write_offline_log(path: str | Path, trial: Trial, series: TrialSeries, mode: str,
                      trial_id: str | None = None, start_time_ns: int | None = None,
                      **extra: object) -> None:
    """Write ``series`` as a trial MCAP: one ``/hil/tick`` message per tick, events, metadata
    (``start_time_ns``: where tick 0 sits on the time axis, by default now). A trial with no
    id of its own is named by its start and its inputs, so a file written with a given start
    is the same bytes every time."""
    with TrialLogWriter(path, trial.params.dt_s, start_time_ns) as log:
        if trial_id is None:
            key = f"{log.start_time_ns}:{mode}:{trial.model_dump_json()}".encode()
            trial_id = hashlib.sha256(key).hexdigest()[:32]
        for name, values in trial_metadata(trial, mode, trial_id, **extra).items():
            log.write_metadata(name, values)
        log.write_ticks({name: series.columns[name] for name in TICK_FIELDS})
        for tick, kind in series.events:
            log.write(EVENTS_TOPIC, tick, {"tick": tick, "kind": kind})
