"""Trials as a notebook wants them: ``hilctl.open_trial`` and ``hilctl.open_run``.

A trial's ticks are a pandas DataFrame indexed by time in s, with the tick record's names and
types (the same table ``hilctl export --to parquet`` writes); its events and pulses are tables
too; ``analyze()`` is ``hilctl analyze``'s own code, so a notebook and the command agree to
the bit. Files are refused as ``hilctl analyze`` refuses them: a damaged or cut-short file
would read as the trial.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Any

from hilctl.analysis.scoring import analyze_log
from hilctl.export import DEFAULT_DATA_DIR, trial_files
from hilctl.export.calibration import trial_calibration
from hilctl.export.trial_stream import as_record_types, trial_id, trial_row
from hilctl.recording.trial_log import SUMMARY_METADATA, TrialFileError, TrialLog, read_trial_log

if TYPE_CHECKING:
    import pandas as pd


@dataclass(frozen=True, eq=False)
class OpenedTrial:
    """One trial file, read whole."""

    path: Path
    log: TrialLog = field(repr=False)
    data_dir: Path = DEFAULT_DATA_DIR

    @property
    def trial_id(self) -> str:
        return trial_id(self.log.metadata, self.path)

    @property
    def metadata(self) -> dict[str, dict[str, Any]]:
        """Every metadata record of the file (docs/reference/mcap.md)."""
        return self.log.metadata

    @property
    def params(self) -> dict[str, Any]:
        """The model's parameters the trial started with (``hilctl.params``)."""
        return self.log.metadata["hilctl.params"]

    @property
    def param_changes(self) -> list[dict]:
        return self.log.param_changes

    @property
    def summary(self) -> dict[str, Any]:
        """How the trial was set up and how it ended: ``hilctl.trial`` and, for a real-time
        trial, ``hilctl.summary`` (ticks, status, overruns, faults, ring drops)."""
        return {**self.log.metadata.get("hilctl.trial", {}),
                **self.log.metadata.get(SUMMARY_METADATA, {})}

    @cached_property
    def calibration(self) -> dict[str, Any] | None:
        """The stimulation calibration the trial ran with (whole when found by its run id,
        else the map its file logged); None for an offline trial."""
        return trial_calibration(self.log.metadata, self.data_dir)

    @cached_property
    def ticks(self) -> pd.DataFrame:
        """Every tick, indexed by ``time_s``; the other fields as columns, in record order."""
        import pandas as pd

        frame = pd.DataFrame(as_record_types(self.log.columns))
        return frame.set_index("time_s", drop=True)

    @cached_property
    def events(self) -> pd.DataFrame:
        """The trial's events: ``tick``, ``time_s``, ``kind`` and ``detail`` (a dict)."""
        import pandas as pd

        dt_s = float(self.params["dt_s"])
        return pd.DataFrame([{"tick": e["tick"], "time_s": e["tick"] * dt_s, "kind": e["kind"],
                              "detail": e.get("detail", {})} for e in self.log.events],
                            columns=["tick", "time_s", "kind", "detail"])

    @cached_property
    def pulses(self) -> pd.DataFrame:
        """The stimulus pulses (ticks with ``pulse``), indexed by time: ``tick`` and
        ``amplitude_v``; empty for an offline trial."""
        ticks = self.ticks
        if "pulse" not in ticks:
            return ticks.iloc[:0][["tick"]].assign(amplitude_v=[])
        fired = ticks[ticks["pulse"] != 0]
        return fired[["tick", "pulse_amplitude_v"]].rename(
            columns={"pulse_amplitude_v": "amplitude_v"})

    def analyze(self) -> dict[str, Any]:
        """``hilctl analyze --json``'s numbers (NaN where it prints null), by the same code."""
        return analyze_log(self.log).summary()

    def row(self) -> dict[str, Any]:
        """The trial's row in its run's table (as in NWB's trials table)."""
        return trial_row(self.log.metadata, self.path, analyze_log(self.log),
                         len(self.log.columns["tick"]))


@dataclass(frozen=True, eq=False)
class OpenedRun:
    """A protocol run's hopping trials (its isometric steps left out), in step order."""

    target: str
    trials: list[OpenedTrial]

    @cached_property
    def table(self) -> pd.DataFrame:
        """One row per trial, indexed by trial id: gain, offset, delay, initial height,
        status, steady apex, hop frequency, duration."""
        import pandas as pd

        return pd.DataFrame([t.row() for t in self.trials]).set_index("trial_id")

    def __iter__(self):
        return iter(self.trials)

    def __len__(self) -> int:
        return len(self.trials)


def open_trial(path: str | Path, data_dir: str | Path = DEFAULT_DATA_DIR) -> OpenedTrial:
    """Read one trial file (TrialFileError if it is damaged, cut short or not a trial);
    ``data_dir`` is where its calibration is looked up."""
    log = read_trial_log(path)
    if (problem := log.problem()) is not None:
        raise TrialFileError(f"{path}: {problem}")
    if "hilctl.params" not in log.metadata:
        raise TrialFileError(f"{path}: not a hilctl trial (no hilctl.params metadata)")
    return OpenedTrial(Path(path), log, Path(data_dir))


def open_run(target: str | Path, data_dir: str | Path = DEFAULT_DATA_DIR) -> OpenedRun:
    """A run's trials: its directory, or its run id under ``data_dir``/protocol_runs."""
    paths, _ = trial_files(target, Path(data_dir))
    return OpenedRun(str(target), [open_trial(p, data_dir) for p in paths])
