"""Parquet (Apache Arrow): the tick table as the record names and types it, a row group per
batch as it is decoded, and the trial's metadata, events and parameter changes as the file's
key-value metadata (JSON text), so ``pandas.read_parquet`` or R's ``arrow`` open one trial
whole."""

from __future__ import annotations

from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from hilctl.export.session import Session, trial_json
from hilctl.export.trial_stream import StreamedTrial, record_dtype, stream_trial
from hilctl.virtual_env.tick_record import FIELDS

SUFFIX = MEMBER_SUFFIX = ".parquet"


def schema(names: list[str]) -> pa.Schema:
    """The tick record's fields among ``names``, each with its description."""
    return pa.schema([pa.field(n, pa.from_numpy_dtype(record_dtype(n)), nullable=False,
                               metadata={"description": FIELDS[n][1].description})
                      for n in names])


def write_trial(path: Path, out: Path, session: Session) -> StreamedTrial:
    batches, finished = stream_trial(path)
    writer: pq.ParquetWriter | None = None
    try:
        for batch in batches:
            if writer is None:
                writer = pq.ParquetWriter(out, schema(list(batch)), compression="zstd")
            writer.write_table(pa.table(batch, schema=writer.schema))
        trial = finished()
        assert writer is not None  # the stream yields at least one batch
        writer.add_key_value_metadata(trial_json(trial, session))
    finally:
        if writer is not None:
            writer.close()
    return trial
