"""The trial registry: SQLite in WAL mode, filters and pages, and crash recovery at start."""

from __future__ import annotations

import shutil
import sqlite3

import pytest

from hilctl.recording.recovery import is_complete
from hilctl.recording.trial_log import TICK_FIELDS, TICK_TOPIC, TrialLogWriter, read_trial_log
from hilctl.registry import CRASH_ERROR, RecordStatus, Registry
from hilctl.runtime.status import TrialStatus
from hilctl.virtual_env.params import Trial

PARAMS = Trial().model_dump(mode="json")


@pytest.fixture
def reg(tmp_path):
    r = Registry(tmp_path / "registry.sqlite")
    yield r
    r.close()


def test_wal_mode_and_round_trip(reg, tmp_path):
    reg.create_trial("a" * 32, PARAMS)
    row = reg.get("a" * 32)
    assert row["status"] == "queued"
    assert row["params"] == PARAMS
    mode = sqlite3.connect(tmp_path / "registry.sqlite").execute("PRAGMA journal_mode").fetchone()
    assert mode[0] == "wal"


def test_life_cycle_and_first_end_wins(reg):
    reg.create_trial("b" * 32, PARAMS)
    reg.mark_running("b" * 32, "/data/trials/b.mcap", 1234)
    assert reg.running()["id"] == "b" * 32
    reg.finish("b" * 32, "done", metrics={"steady_apex_m": 0.1})
    reg.finish("b" * 32, "failed", error="late")  # a second end must not overwrite the first
    row = reg.get("b" * 32)
    assert (row["status"], row["metrics"], row["error"]) == ("done", {"steady_apex_m": 0.1}, None)
    assert row["start_tick"] == 1234 and row["finished_at"] is not None
    assert reg.running() is None


def test_refuses_unknown_status(reg):
    reg.create_trial("c" * 32, PARAMS)
    with pytest.raises(ValueError, match="status = 'finished'"):
        reg.finish("c" * 32, "finished")
    with pytest.raises(sqlite3.IntegrityError):
        reg._db.execute("UPDATE trials SET status = 'bogus'")


def test_a_status_that_is_not_the_registrys_never_reaches_the_database(reg):
    reg.create_trial("c" * 32, PARAMS)
    with pytest.raises(ValueError, match=r"status = 'aborted ': must be one of done, failed, "
                                         r"aborted$"):
        reg.finish("c" * 32, "aborted ")
    with pytest.raises(ValueError, match="status = 'running': must be one of done, failed"):
        reg.finish("c" * 32, RecordStatus.RUNNING)  # a trial ends finished
    # another vocabulary's member goes through its mapping first, even where the value reads
    # the same (TrialStatus.DONE is "done"; a collapse is recorded done too)
    with pytest.raises(ValueError, match="a TrialStatus: map it to a RecordStatus first"):
        reg.finish("c" * 32, TrialStatus.DONE)
    assert reg.get("c" * 32)["status"] == "queued"

    reg.create_protocol_run("r" * 32, "gain_set", "0" * 64)
    with pytest.raises(ValueError, match="status = 'finished': must be one of queued, running, "
                                         "done, failed, aborted"):
        reg.set_protocol_run("r" * 32, "finished")  # the runner's end, not the registry's
    assert reg.get_protocol_run("r" * 32)["status"] == "queued"
    reg.set_protocol_run("r" * 32, RecordStatus.ABORTED, "stopped")
    run = reg.get_protocol_run("r" * 32)
    assert (run["status"], run["error"]) == ("aborted", "stopped") and run["finished_at"]
    assert type(run["status"]) is str  # the stored row is the wire string

    with pytest.raises(ValueError, match="status = 'bogus'"):
        reg.list(status="bogus")
    reg.finish("c" * 32, TrialStatus.COLLAPSED.recorded, metrics={"collapsed": True})
    assert reg.list(status=RecordStatus.DONE).total == 1


def test_list_filters_and_pages_newest_first(reg):
    ids = [f"{i:032x}" for i in range(7)]
    for i, trial_id in enumerate(ids):
        reg.create_trial(trial_id, PARAMS, protocol_name="gain_set" if i % 2 else None)
    page = reg.list(limit=3, offset=0)
    assert page.total == 7
    assert [t["id"] for t in page.trials] == ids[::-1][:3]
    assert [t["id"] for t in reg.list(limit=3, offset=6).trials] == [ids[0]]
    gain = reg.list(protocol_name="gain_set")
    assert gain.total == 3 and all(t["protocol_name"] == "gain_set" for t in gain.trials)
    reg.finish(ids[0], "aborted")
    assert [t["id"] for t in reg.list(status="aborted").trials] == [ids[0]]
    first = reg.get(ids[0])["created_at"]
    assert reg.list(until=first).total == 0
    assert reg.list(since=first).total == 7


def test_survives_reopen(tmp_path):
    path = tmp_path / "registry.sqlite"
    r = Registry(path)
    r.create_trial("d" * 32, PARAMS)
    r.finish("d" * 32, "done", events=[{"tick": 3, "kind": "touchdown"}])
    r.close()
    again = Registry(path)
    assert again.get("d" * 32)["events"] == [{"tick": 3, "kind": "touchdown"}]
    again.close()


def _abandoned_mcap(path, n_ticks):
    """A trial file as a killed recorder leaves it: chunks on disk, no summary or footer."""
    writer = TrialLogWriter(path, 0.0005)
    for k in range(n_ticks):
        record = dict.fromkeys(TICK_FIELDS, 0.0) | {"tick": k, "phase": 0, "y_m": 1.0 + k * 1e-6}
        writer.write(TICK_TOPIC, k, record)
    writer._file.flush()
    copy = path.with_name("abandoned.mcap")
    shutil.copy(path, copy)
    writer.close()
    shutil.move(copy, path)


def test_crash_marks_running_failed_and_recovers_its_mcap(reg, tmp_path):
    mcap = tmp_path / "trials" / "e.mcap"
    mcap.parent.mkdir()
    _abandoned_mcap(mcap, 20000)
    assert not is_complete(mcap)
    reg.create_trial("e" * 32, PARAMS)
    reg.mark_running("e" * 32, str(mcap), 0)
    reg.create_trial("f" * 32, PARAMS)  # queued, never started
    reg.create_trial("0" * 32, PARAMS)
    reg.mark_running("0" * 32, str(tmp_path / "trials" / "kept.mcap"), 0)

    interrupted = reg.recover_interrupted(keep=frozenset({"0" * 32}))

    assert sorted(interrupted) == ["e" * 32, "f" * 32]
    crashed = reg.get("e" * 32)
    assert crashed["status"] == "failed"
    assert crashed["error"].startswith(CRASH_ERROR)
    assert "MCAP recovered" in crashed["error"]
    assert is_complete(mcap)
    assert len(read_trial_log(mcap).columns["tick"]) > 0
    assert reg.get("f" * 32)["status"] == "failed"
    assert reg.get("0" * 32)["status"] == "running"  # the loop still runs it


def test_recovery_failure_is_kept_not_raised(reg, tmp_path):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file")
    reg.create_trial("1" * 32, PARAMS)
    reg.mark_running("1" * 32, str(bad), 0)

    def recover(path):
        raise ValueError(f"{path.name}: not an MCAP file")

    reg.recover_interrupted(recover)
    assert reg.get("1" * 32)["error"] == f"{CRASH_ERROR}; MCAP recovery failed: bad.mcap: " \
                                         "not an MCAP file"
