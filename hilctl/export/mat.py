"""MATLAB ``.mat`` (scipy.io.savemat, level 5): ``trials``, a cell array with one struct per
trial whose fields are the tick record's columns (as named there), ``trial_id``, ``params``
(the model's parameters), ``row`` (the trials table's row) and the metadata, events and
parameter changes as JSON text (``jsondecode`` in MATLAB).

A ``.mat`` file is written whole, so the trial is held decoded while it is: unlike NWB and
Parquet this export does not stream.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import scipy.io

from hilctl.export.session import Session, trial_json
from hilctl.export.trial_stream import StreamedTrial, stream_trial

SUFFIX = ".mat"


def _struct(path: Path, session: Session) -> tuple[dict[str, Any], StreamedTrial]:
    batches, finished = stream_trial(path)
    parts: dict[str, list[np.ndarray]] = {}
    for batch in batches:
        for name, values in batch.items():
            parts.setdefault(name, []).append(values)
    trial = finished()
    texts = trial_json(trial, session)
    struct: dict[str, Any] = {n: np.concatenate(p).reshape(-1, 1) for n, p in parts.items()}
    struct.update(trial_id=trial.trial_id,
                  params={k: v for k, v in trial.log.metadata["hilctl.params"].items()
                          if v is not None},
                  row={k: v for k, v in json.loads(texts["hilctl.trial_row"]).items()
                       if v is not None},
                  metadata_json=texts["hilctl.metadata"], events_json=texts["hilctl.events"],
                  param_changes_json=texts["hilctl.param_changes"],
                  session_json=texts["hilctl.session"])
    return struct, trial


def write(paths: Sequence[Path], out: Path, session: Session) -> list[StreamedTrial]:
    structs, trials = zip(*(_struct(p, session) for p in paths), strict=True)
    cells = np.empty((len(structs), 1), dtype=object)
    for i, s in enumerate(structs):
        cells[i, 0] = s
    scipy.io.savemat(str(out), {"trials": cells}, appendmat=False, do_compression=True,
                     oned_as="column")
    return list(trials)
