"""The trial registry: one SQLite file (WAL) indexing every trial, its parameters and results.

Rows are written by the api process only (one writer); WAL lets readers such as the analysis tools
open the file while a trial runs. A trial left ``running`` by a crashed service is marked
``failed`` at the next start and its MCAP file is recovered if the recorder's recovery exists.
"""

from __future__ import annotations

import builtins
import importlib
import json
import sqlite3
import threading
from collections.abc import Callable, Collection, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import UTC, datetime
from enum import Enum, StrEnum
from pathlib import Path
from typing import Any


class RecordStatus(StrEnum):
    """A trial's (and a protocol run's) row: where it is in its life, as the registry keeps it."""

    QUEUED = "queued"
    RUNNING = "running"
    DONE = "done"
    FAILED = "failed"
    ABORTED = "aborted"


STATUSES = tuple(s.value for s in RecordStatus)
FINISHED = (RecordStatus.DONE, RecordStatus.FAILED, RecordStatus.ABORTED)
#: A row that has not ended yet: a trial or run the service may still start, or is running.
UNFINISHED = (RecordStatus.QUEUED, RecordStatus.RUNNING)
CRASH_ERROR = "interrupted by a crash"


def record_status(status: object, allowed: Collection[RecordStatus] = (*UNFINISHED, *FINISHED)
                  ) -> RecordStatus:
    """``status`` as the registry's :class:`RecordStatus`, refused (``ValueError``, naming it and
    the ``allowed`` ones) unless it is one of them: so a typo never reaches the database.

    A member of another vocabulary (a :class:`~hilctl.runtime.status.TrialStatus`, a step's
    outcome) is refused even where its value reads the same: it goes through its one mapping
    (``TrialStatus.recorded``, ``record_of_outcome``) first. A plain string is taken for the
    value it is (rows read back, query parameters).
    """
    foreign = isinstance(status, Enum) and not isinstance(status, RecordStatus)
    if isinstance(status, str) and not foreign and status in allowed:
        return RecordStatus(status)
    shown = repr(status.value if isinstance(status, RecordStatus) else status)
    hint = f" (a {type(status).__name__}: map it to a RecordStatus first)" if foreign else ""
    raise ValueError(f"status = {shown}: must be one of {', '.join(allowed)}{hint}")


_SCHEMA = f"""
CREATE TABLE IF NOT EXISTS protocol_runs (
    id TEXT PRIMARY KEY,
    protocol_name TEXT NOT NULL,
    protocol_hash TEXT NOT NULL,
    status TEXT NOT NULL CHECK (status IN {STATUSES!r}),
    created_at TEXT NOT NULL,
    finished_at TEXT,
    error TEXT
);
CREATE TABLE IF NOT EXISTS trials (
    id TEXT PRIMARY KEY,
    status TEXT NOT NULL CHECK (status IN {STATUSES!r}),
    created_at TEXT NOT NULL,
    started_at TEXT,
    finished_at TEXT,
    params_json TEXT NOT NULL,
    protocol_run_id TEXT REFERENCES protocol_runs(id),
    protocol_step INTEGER,
    protocol_name TEXT,
    protocol_hash TEXT,
    metrics_json TEXT,
    events_json TEXT,
    mcap_path TEXT,
    start_tick INTEGER,
    error TEXT
);
CREATE TABLE IF NOT EXISTS calibrations (
    run_id TEXT PRIMARY KEY,
    created_at TEXT NOT NULL,
    calibration_json TEXT NOT NULL
);
CREATE INDEX IF NOT EXISTS trials_created ON trials (created_at);
CREATE INDEX IF NOT EXISTS trials_status ON trials (status);
"""

_JSON_COLUMNS = {"params_json": "params", "metrics_json": "metrics", "events_json": "events"}


def now_iso() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds")


@dataclass(frozen=True)
class TrialPage:
    trials: list[dict[str, Any]]
    total: int


class Registry:
    """Thread-safe access to the registry file; every method is one short transaction."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None)
        self._db.row_factory = sqlite3.Row
        self._lock = threading.Lock()
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=NORMAL")
        self._db.execute("PRAGMA foreign_keys=ON")
        self._db.executescript(_SCHEMA)

    def close(self) -> None:
        with self._lock:
            self._db.close()

    @contextmanager
    def _tx(self) -> Iterator[sqlite3.Connection]:
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                yield self._db
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
            self._db.execute("COMMIT")

    # -- protocol runs -----------------------------------------------------------------------------

    def create_protocol_run(self, run_id: str, name: str, sha256: str) -> None:
        """A new run's row, ``queued``."""
        with self._tx() as db:
            db.execute("INSERT INTO protocol_runs (id, protocol_name, protocol_hash, status, "
                       "created_at) VALUES (?, ?, ?, ?, ?)",
                       (run_id, name, sha256, RecordStatus.QUEUED, now_iso()))

    def set_protocol_run(self, run_id: str, status: RecordStatus, error: str | None = None
                         ) -> None:
        """A run's status (a finished one gets its end time); any other value is refused."""
        status = record_status(status)
        finished = now_iso() if status in FINISHED else None
        with self._tx() as db:
            db.execute("UPDATE protocol_runs SET status = ?, finished_at = ?, error = ? "
                       "WHERE id = ?", (status, finished, error, run_id))

    def get_protocol_run(self, run_id: str) -> dict[str, Any] | None:
        with self._lock:
            row = self._db.execute("SELECT * FROM protocol_runs WHERE id = ?",
                                   (run_id,)).fetchone()
        return dict(row) if row else None

    # -- trials ------------------------------------------------------------------------------------

    def protocol_run_trials(self, run_id: str) -> builtins.list[str]:
        """The ids of a run's trials and contractions, in step order."""
        with self._lock:
            rows = self._db.execute("SELECT id FROM trials WHERE protocol_run_id = ? "
                                    "ORDER BY protocol_step, rowid", (run_id,)).fetchall()
        return [row["id"] for row in rows]

    def put_calibration(self, run_id: str, created_at: str, calibration: dict[str, Any]) -> None:
        """Store (or replace) the calibration a protocol run made."""
        with self._tx() as db:
            db.execute("INSERT OR REPLACE INTO calibrations VALUES (?, ?, ?)",
                       (run_id, created_at, json.dumps(calibration)))

    def calibrations(self) -> list[dict[str, Any]]:
        """Every stored calibration, newest first."""
        with self._lock:
            rows = self._db.execute("SELECT calibration_json FROM calibrations "
                                    "ORDER BY created_at DESC, run_id DESC").fetchall()
        return [json.loads(r[0]) for r in rows]

    def get_calibration(self, run_id: str) -> dict[str, Any] | None:
        with self._lock:
            row = self._db.execute("SELECT calibration_json FROM calibrations WHERE run_id = ?",
                                   (run_id,)).fetchone()
        return json.loads(row[0]) if row else None

    def create_trial(self, trial_id: str, params: dict[str, Any], *,
                     protocol_run_id: str | None = None, protocol_step: int | None = None,
                     protocol_name: str | None = None, protocol_hash: str | None = None) -> None:
        with self._tx() as db:
            db.execute(
                "INSERT INTO trials (id, status, created_at, params_json, protocol_run_id, "
                "protocol_step, protocol_name, protocol_hash) "
                "VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                (trial_id, RecordStatus.QUEUED, now_iso(), json.dumps(params), protocol_run_id,
                 protocol_step, protocol_name, protocol_hash))

    def mark_running(self, trial_id: str, mcap_path: str, start_tick: int | None) -> None:
        with self._tx() as db:
            db.execute("UPDATE trials SET status = ?, started_at = ?, mcap_path = ?, "
                       "start_tick = ? WHERE id = ?",
                       (RecordStatus.RUNNING, now_iso(), mcap_path, start_tick, trial_id))

    def set_start_tick(self, trial_id: str, tick: int | None) -> None:
        with self._tx() as db:
            db.execute("UPDATE trials SET start_tick = ? WHERE id = ?", (tick, trial_id))

    def finish(self, trial_id: str, status: RecordStatus, *, metrics: dict | None = None,
               events: list | None = None, error: str | None = None) -> None:
        """Record a trial's end; only the first end counts (a finished trial stays finished).
        ``status`` must be a finished one."""
        status = record_status(status, FINISHED)
        with self._tx() as db:
            db.execute(
                "UPDATE trials SET status = ?, finished_at = ?, metrics_json = ?, events_json = ?,"
                " error = ? WHERE id = ? AND status IN (?, ?)",
                (status, now_iso(), _dumps(metrics), _dumps(events), error, trial_id,
                 *UNFINISHED))

    def set_results(self, trial_id: str, metrics: dict | None, events: list | None) -> None:
        """Attach results computed after the trial ended (from its MCAP file)."""
        with self._tx() as db:
            db.execute("UPDATE trials SET metrics_json = ?, events_json = ? WHERE id = ?",
                       (_dumps(metrics), _dumps(events), trial_id))

    def get(self, trial_id: str) -> dict[str, Any] | None:
        with self._lock:
            row = self._db.execute("SELECT * FROM trials WHERE id = ?", (trial_id,)).fetchone()
        return _trial_row(row) if row else None

    def running(self) -> dict[str, Any] | None:
        with self._lock:
            row = self._db.execute("SELECT * FROM trials WHERE status = ? "
                                   "ORDER BY started_at DESC LIMIT 1",
                                   (RecordStatus.RUNNING,)).fetchone()
        return _trial_row(row) if row else None

    def list(self, *, status: RecordStatus | None = None, protocol_name: str | None = None,
             protocol_run_id: str | None = None, since: str | None = None,
             until: str | None = None, limit: int = 50, offset: int = 0) -> TrialPage:
        """Newest first; ``since``/``until`` compare ISO timestamps of creation."""
        if status is not None:
            status = record_status(status)
        clauses, args = [], []
        for column, op, value in (("status", "=", status), ("protocol_name", "=", protocol_name),
                                  ("protocol_run_id", "=", protocol_run_id),
                                  ("created_at", ">=", since), ("created_at", "<", until)):
            if value is not None:
                clauses.append(f"{column} {op} ?")
                args.append(value)
        where = f"WHERE {' AND '.join(clauses)}" if clauses else ""
        with self._lock:
            total = self._db.execute(f"SELECT count(*) FROM trials {where}", args).fetchone()[0]
            rows = self._db.execute(
                f"SELECT * FROM trials {where} ORDER BY created_at DESC, rowid DESC "
                "LIMIT ? OFFSET ?", [*args, limit, offset]).fetchall()
        return TrialPage([_trial_row(r) for r in rows], total)

    def recover_interrupted(self, recover: Callable[[Path], Any] | None = None,
                            keep: frozenset[str] = frozenset()) -> builtins.list[str]:
        """Mark trials a crash left ``running`` or ``queued`` as failed; recover their files.

        ``keep``: trials the loop still reports as running (the service restarted, the loop did
        not). ``recover`` defaults to the recorder's ``hilctl.recording.recovery.recover_trial_log``
        when that module is installed. A recovery error is kept in the trial's ``error``, never
        raised.
        """
        recover = recover or default_recovery()
        with self._lock:
            rows = self._db.execute("SELECT id, status, mcap_path FROM trials "
                                    "WHERE status IN (?, ?)", UNFINISHED).fetchall()
        ids = []
        for row in rows:
            if row["id"] in keep:
                continue
            error = (CRASH_ERROR if row["status"] == RecordStatus.RUNNING
                     else "never started: service stopped")
            path = row["mcap_path"]
            if recover is not None and path and Path(path).exists():
                try:
                    report = recover(Path(path))
                    if getattr(report, "status", None) == "recovered":
                        error += f"; MCAP recovered ({getattr(report, 'ticks', '?')} ticks kept)"
                except Exception as exc:  # the registry must start whatever the file's state
                    error += f"; MCAP recovery failed: {exc}"
            self.finish(row["id"], RecordStatus.FAILED, error=error)
            ids.append(row["id"])
        with self._tx() as db:
            db.execute("UPDATE protocol_runs SET status = ?, finished_at = ?, error = ? "
                       "WHERE status IN (?, ?)",
                       (RecordStatus.FAILED, now_iso(), CRASH_ERROR, *UNFINISHED))
        return ids


def default_recovery() -> Callable[[Path], Any] | None:
    try:
        return importlib.import_module("hilctl.recording.recovery").recover_trial_log
    except (ImportError, AttributeError):
        return None


def _dumps(value: Any) -> str | None:
    return None if value is None else json.dumps(value, allow_nan=False)


def _trial_row(row: sqlite3.Row) -> dict[str, Any]:
    out = dict(row)
    for column, key in _JSON_COLUMNS.items():
        text = out.pop(column)
        out[key] = json.loads(text) if text is not None else None
    return out
