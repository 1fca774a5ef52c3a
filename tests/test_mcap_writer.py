"""The trial writer against the ``mcap`` library's own writer: the same calls, the same bytes.

hilctl writes MCAP with its own chunk builder (hilctl/recording/mcap_writer.py) for speed; these
tests hold it, tick by tick (the recorder) and in bulk (``simulate --out``), to the file the library
writes for the same messages, so every MCAP tool that opens the library's files opens ours.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from library_mcap import LibraryLog
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader

from hilctl.json_values import json_safe
from hilctl.offline.trials import run_offline, trial_metadata
from hilctl.recording.trial_log import (
    _CHUNK_BYTES,
    EVENTS_TOPIC,
    PARAMS_TOPIC,
    TICK_FIELDS,
    TICK_TOPIC,
    TrialLogWriter,
    read_trial_log,
    tick_messages,
)
from hilctl.virtual_env.params import ModelParams, Trial

START_TIME_NS = 1_800_000_000_000_000_000
TRIAL = Trial(params=ModelParams(gain=1.0, offset=0.05), duration_s=3.0)


def _rows(columns: dict[str, np.ndarray]) -> list[dict]:
    names = [n for n in TICK_FIELDS if n in columns]
    return [dict(zip(names, row, strict=True))
            for row in zip(*(columns[n].tolist() for n in names), strict=True)]


@pytest.fixture(scope="module")
def series():
    return run_offline(TRIAL).series


def _offline_by_library(path, series) -> None:
    log = LibraryLog(path, TRIAL.params.dt_s, START_TIME_NS)
    for name, values in trial_metadata(TRIAL, "simulate").items():
        log.write_metadata(name, values)
    for record in _rows(series.columns):
        log.write(TICK_TOPIC, record["tick"], record)
    for tick, kind in series.events:
        log.write(EVENTS_TOPIC, tick, {"tick": tick, "kind": kind})
    log.close()


def test_bulk_ticks_write_the_librarys_bytes(tmp_path, series):
    _offline_by_library(tmp_path / "library.mcap", series)
    with TrialLogWriter(tmp_path / "ours.mcap", TRIAL.params.dt_s, START_TIME_NS) as log:
        for name, values in trial_metadata(TRIAL, "simulate").items():
            log.write_metadata(name, values)
        log.write_ticks({n: series.columns[n] for n in TICK_FIELDS})
        for tick, kind in series.events:
            log.write(EVENTS_TOPIC, tick, {"tick": tick, "kind": kind})
    ours = (tmp_path / "ours.mcap").read_bytes()
    assert ours == (tmp_path / "library.mcap").read_bytes()
    assert len(ours) > 4 * _CHUNK_BYTES  # several chunks, or the cuts were not tested


def test_tick_by_tick_with_flushes_and_events_writes_the_librarys_bytes(tmp_path, series):
    """The recorder's pattern: metadata, a flush before any tick, ticks with events and
    parameter changes between them, flushes mid-chunk, a summary at the end."""
    def record(log) -> None:
        log.write_metadata("hilctl.loop", {"rig": "sim"})
        log.flush()
        for record in _rows(series.columns):
            tick = record["tick"]
            log.write(TICK_TOPIC, tick, record)
            if tick % 997 == 0:
                log.write(EVENTS_TOPIC, tick, {"tick": tick, "kind": "overrun",
                                               "detail": {"tet_us": 612.5}})
            if tick == 1500:
                log.write(PARAMS_TOPIC, tick, {"tick": tick, "changes": {"gain": 2.0}})
            if tick % 500 == 499:
                log.flush()
        log.write_metadata("hilctl.summary", {"ticks": len(series.columns["tick"])})
        log.close()

    record(LibraryLog(tmp_path / "library.mcap", TRIAL.params.dt_s, START_TIME_NS))
    record(TrialLogWriter(tmp_path / "ours.mcap", TRIAL.params.dt_s, START_TIME_NS))
    assert (tmp_path / "ours.mcap").read_bytes() == (tmp_path / "library.mcap").read_bytes()


def test_bulk_after_single_messages_cuts_chunks_as_the_library(tmp_path, series):
    """A bulk write that starts in a chunk already holding messages of another channel."""
    columns = {n: series.columns[n] for n in TICK_FIELDS}
    library = LibraryLog(tmp_path / "library.mcap", TRIAL.params.dt_s, START_TIME_NS)
    ours = TrialLogWriter(tmp_path / "ours.mcap", TRIAL.params.dt_s, START_TIME_NS)
    for log in (library, ours):
        log.write(EVENTS_TOPIC, 0, {"tick": 0, "kind": "start", "detail": {"text": "x" * 900}})
    for record in _rows(columns):
        library.write(TICK_TOPIC, record["tick"], record)
    ours.write_ticks(columns)
    library.close()
    ours.close()
    assert (tmp_path / "ours.mcap").read_bytes() == (tmp_path / "library.mcap").read_bytes()


def test_tick_messages_are_json_dumps_of_each_record(series):
    columns = {n: series.columns[n] for n in TICK_FIELDS}
    expected = [json.dumps(r, allow_nan=False).encode() for r in _rows(columns)]
    assert tick_messages(columns) == expected


def test_tick_messages_write_non_finite_values_as_null_as_the_recorder_does():
    columns = {n: np.array([0.5, -1e-300, 1e300]) for n in TICK_FIELDS}
    columns["tick"] = np.arange(3)
    columns["phase"] = np.array([0, 1, 2], dtype=np.int8)
    columns["y_m"] = np.array([math.nan, math.inf, -math.inf])
    messages = [json.loads(m) for m in tick_messages(columns)]
    assert [m["y_m"] for m in messages] == [None, None, None]
    assert messages == [json_safe(r) for r in _rows(columns)]


def test_bulk_file_is_valid_mcap_and_reads_back(tmp_path, series):
    path = tmp_path / "ours.mcap"
    with TrialLogWriter(path, TRIAL.params.dt_s, START_TIME_NS) as log:
        log.write_ticks({n: series.columns[n] for n in TICK_FIELDS})
    with path.open("rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        messages = list(reader.iter_messages())
    with path.open("rb") as f:
        records = list(StreamReader(f, validate_crcs=True).records)
    assert len(records) > summary.statistics.chunk_count
    assert summary.statistics.message_count == len(series.columns["tick"])
    assert [m.log_time for _, _, m in messages] == (
        START_TIME_NS + series.columns["tick"] * round(TRIAL.params.dt_s * 1e9)).tolist()
    log = read_trial_log(path)
    assert log.problem() is None
    for name in TICK_FIELDS:
        assert log.columns[name].tobytes() == series.columns[name].tobytes()
