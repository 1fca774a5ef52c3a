"""CSV for R (``read.csv``, workloopR) and spreadsheets: the ticks as plain columns whose
header is the record's names, units in them (``force_n``, ``time_s``, ``encoder_um``); the
events beside them; the metadata as JSON. Floats are written as Python's ``repr`` (the
shortest text that reads back to the same double), a missing value as ``NA``."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

from hilctl.export.session import Session, trial_json
from hilctl.export.trial_stream import StreamedTrial, stream_trial

SUFFIX = ""  # a directory: STEM.csv, STEM.events.csv and STEM.json per trial file STEM.mcap
MEMBER_SUFFIX = ".csv"


def _lines(batch: dict[str, np.ndarray]) -> str:
    texts = []
    for values in batch.values():
        strings = list(map(repr, values.tolist()))
        if values.dtype.kind == "f":
            for i in np.flatnonzero(~np.isfinite(values)).tolist():
                strings[i] = "NA"
        texts.append(strings)
    return "".join(",".join(row) + "\n" for row in zip(*texts, strict=True))


def write_trial(path: Path, out: Path, session: Session) -> StreamedTrial:
    batches, finished = stream_trial(path)
    with out.open("w") as f:
        for i, batch in enumerate(batches):
            if i == 0:
                f.write(",".join(batch) + "\n")
            f.write(_lines(batch))
    trial = finished()
    dt_s = trial.dt_s
    with out.with_suffix(".events.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["tick", "time_s", "kind", "detail"])
        for e in trial.log.events:
            w.writerow([e["tick"], repr(e["tick"] * dt_s), e["kind"],
                        json.dumps(e.get("detail", {}))])
    out.with_suffix(".json").write_text(json.dumps(
        {k: json.loads(v) for k, v in trial_json(trial, session).items()}, indent=1) + "\n")
    return trial
