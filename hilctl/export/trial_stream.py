"""One trial file read for export: its tick columns in batches, then what the whole file says.

Every format writes the ticks as they are decoded, batch by batch
(:func:`~hilctl.recording.trial_log.stream_trial_log`, the one MCAP reader), so exporting a
10-minute trial holds one batch of it, not the trial. What a format needs of the whole trial
(the metadata, the events, the metrics of its trials table) is known once the batches are
spent; a file that is damaged, cut short or not a hilctl trial is refused then, before any
output is put in place.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hilctl.analysis.scoring import TrialAnalysis, analyze_log
from hilctl.recording.trial_log import (
    SUMMARY_METADATA,
    TIME_METADATA,
    TrialFileError,
    TrialLog,
    stream_trial_log,
)
from hilctl.virtual_env.tick_record import FIELDS

#: Ticks per batch: about 7 MB of decoded columns.
BATCH_TICKS = 32768
#: The columns the trials table's metrics are computed from (hilctl.analysis.scoring), kept
#: whole while the rest streams: 41 bytes a tick.
_METRIC_FIELDS = ("phase", "y_m", "ydot_m_per_s", "force_n", "stim", "model_time_s")


def record_dtype(name: str) -> np.dtype:
    """A tick field's type as the record defines it (the ring's int64 or float64)."""
    return np.dtype(np.int64 if FIELDS[name][0] is int else np.float64)


def as_record_types(batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """``batch``'s columns in record order and with the record's types."""
    return {n: batch[n].astype(record_dtype(n), copy=False) for n in FIELDS if n in batch}


@dataclass(frozen=True)
class StreamedTrial:
    """What a trial file holds besides its ticks, known once they have been streamed."""

    path: Path
    log: TrialLog  # metadata, events, parameter changes; columns: the metric fields
    analysis: TrialAnalysis
    tick_count: int
    pulses: list[tuple[int, float]]  # (tick, amplitude in V) of every stimulus pulse

    @property
    def trial_id(self) -> str:
        return trial_id(self.log.metadata, self.path)

    @property
    def start_time_ns(self) -> int:
        return int(self.log.metadata.get(TIME_METADATA, {}).get("start_time_ns", 0))

    @property
    def dt_s(self) -> float:
        return self.analysis.params.dt_s

    def description(self) -> dict[str, Any]:
        return trial_row(self.log.metadata, self.path, self.analysis, self.tick_count)


def trial_id(metadata: dict[str, dict[str, Any]], path: Path) -> str:
    """The service's trial id, else the protocol run's step, else the file's name."""
    trial = metadata.get("hilctl.trial", {})
    if trial.get("trial_id"):
        return str(trial["trial_id"])
    protocol = metadata.get("hilctl.protocol") or trial.get("protocol")
    if protocol:
        return f"{protocol['run_id']}-{int(protocol['step_index']):03d}"
    return path.stem


def trial_row(metadata: dict[str, dict[str, Any]], path: Path, analysis: TrialAnalysis,
              tick_count: int) -> dict[str, Any]:
    """A trial's row in a trials table (NWB's, ``open_run``'s): the parameters that vary
    between trials and the results."""
    p, m = analysis.params, analysis.metrics
    summary = metadata.get(SUMMARY_METADATA, {})
    return {"trial_id": trial_id(metadata, path), "gain": p.gain, "offset": p.offset,
            "delay_ms": p.delay_ms, "initial_height_m": analysis.initial_height_m,
            "status": str(summary.get("status", "done" if analysis.note is None else "partial")),
            "steady_apex_m": float(m["steady_apex_m"]),
            "hop_frequency_hz": float(m["hop_frequency_hz"]),
            "duration_s": tick_count * p.dt_s}


def stream_trial(path: Path, batch_ticks: int = BATCH_TICKS
                 ) -> tuple[Iterator[dict[str, np.ndarray]], Callable[[], StreamedTrial]]:
    """The trial's tick batches (record types), and what the rest of the file says once they
    are spent; TrialFileError (naming the file) for a file that is not a whole hilctl trial."""
    raw, rest = stream_trial_log(path, batch_ticks)
    kept: dict[str, list[np.ndarray]] = {n: [] for n in _METRIC_FIELDS}
    pulses: list[tuple[int, float]] = []

    def batches() -> Iterator[dict[str, np.ndarray]]:
        for batch in raw:
            for name, parts in kept.items():
                if name in batch:
                    parts.append(batch[name])
            if "pulse" in batch:
                at = np.flatnonzero(batch["pulse"])
                pulses.extend(zip(batch["tick"][at].tolist(),
                                  batch["pulse_amplitude_v"][at].tolist(), strict=True))
            yield as_record_types(batch)

    def finished() -> StreamedTrial:
        log = rest()
        if (problem := log.problem()) is not None:
            raise TrialFileError(f"{path}: {problem}")
        if "hilctl.params" not in log.metadata:
            raise TrialFileError(f"{path}: not a hilctl trial (no hilctl.params metadata: "
                                 f"an isometric step, or another program's MCAP file)")
        columns = {n: np.concatenate(parts) for n, parts in kept.items() if parts}
        scored = TrialLog(log.metadata, columns, log.param_changes, log.events,
                          closed=log.closed, damage=log.damage)
        return StreamedTrial(Path(path), log, analyze_log(scored), len(log.columns["tick"]),
                             pulses)

    return batches(), finished


def stream_all(paths: Sequence[Path], take: Callable[[int, dict[str, np.ndarray]], None],
               batch_ticks: int = BATCH_TICKS) -> list[StreamedTrial]:
    """Stream each trial in turn, handing ``take`` (the trial's index, a batch) every batch."""
    trials = []
    for i, path in enumerate(paths):
        batches, finished = stream_trial(path, batch_ticks)
        for batch in batches:
            take(i, batch)
        trials.append(finished())
    return trials
