"""The recorder process and crash recovery: real processes, real shared memory, real MCAP files."""

from __future__ import annotations

import json
import multiprocessing
import os
import signal
import subprocess
import sys
import time

import pytest
from mcap.reader import make_reader
from test_ring import tick_values

from hilctl.cli import main as hilctl_main
from hilctl.recording.recorder import Recorder, RecorderStartError, start_recorder_process
from hilctl.recording.recovery import RECOVERY_METADATA, is_complete, recover_trial_log
from hilctl.recording.ring import TICK_RECORD_FIELDS, TickRing
from hilctl.recording.trial_log import TIME_METADATA, parameter_hash, read_trial_log

PARAMS = {"gain": 1.5, "offset": 0.05, "delay_ms": 10.0}
METADATA = {
    "hilctl.configuration": {"rig": "simulated", "can_interface": "slcan"},
    "hilctl.calibration": {"force_n_per_count": 1.25e-4, "force_offset_counts": 812},
    "hilctl.software": {"version": "0.1.0"},
    "hilctl.params": {**PARAMS, "hash": parameter_hash(PARAMS)},
    "hilctl.guarantees": {"deadline_policy": "re-phase", "max_lateness_us": 250.0},
}


def _wait_until(condition, what: str, timeout_s: float = 30.0) -> None:
    """Poll a condition another process makes true (a deadline only guards against hangs)."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.0005)


def _push_all(ring: TickRing, ticks: range) -> None:
    """Push every tick, waiting for room instead of dropping (the recorder sets the pace)."""
    for k in ticks:
        _wait_until(lambda: ring.backlog < ring.tick_capacity, "room in the ring")
        assert ring.push_tick(tick_values(k))


def _produce(ring_name: str, n_ticks: int) -> None:
    """The loop's side, in a process of its own."""
    ring = TickRing.attach(ring_name)
    ring.push_params({"tick": 0, "changes": PARAMS, "source": "config"})
    _push_all(ring, range(n_ticks // 2))
    ring.push_event({"tick": n_ticks // 2, "kind": "touchdown", "detail": ""})
    ring.push_params({"tick": n_ticks // 2, "changes": {"gain": 2.0}, "source": "api"})
    _push_all(ring, range(n_ticks // 2, n_ticks))
    ring.push_end({"ticks": n_ticks, "ring_drops": ring.drops})
    ring.close()


def _tick_rows(columns: dict) -> list[tuple]:
    return list(zip(*(columns[n].tolist() for n in TICK_RECORD_FIELDS), strict=True))


def test_cross_process_trial_is_recorded_completely(tmp_path):
    out = tmp_path / "trial.mcap"
    n = 10_000
    with TickRing.create() as ring:
        before_ns = time.time_ns()
        recorder = start_recorder_process(ring.name, out, METADATA)
        after_ns = time.time_ns()
        producer = multiprocessing.get_context("spawn").Process(target=_produce,
                                                                 args=(ring.name, n))
        producer.start()
        producer.join()
        assert producer.exitcode == 0
        assert recorder.wait(timeout=60) == 0
        assert ring.drops == 0
    log = read_trial_log(out)
    assert _tick_rows(log.columns) == [tick_values(k) for k in range(n)]
    assert log.param_changes == [
        {"tick": 0, "changes": PARAMS, "source": "config"},
        {"tick": n // 2, "changes": {"gain": 2.0}, "source": "api"}]
    assert log.events == [{"tick": n // 2, "kind": "touchdown", "detail": {"text": ""}}]
    clock = log.metadata.pop(TIME_METADATA)
    assert log.metadata == {**METADATA, "hilctl.summary": {"ticks": n, "ring_drops": 0}}
    assert clock["dt_ns"] == 500_000
    assert before_ns <= clock["start_time_ns"] <= after_ns  # the recorder's clock as it opened
    assert is_complete(out)


def test_a_full_ring_becomes_one_ring_full_event_at_the_gap(tmp_path):
    out = tmp_path / "trial.mcap"
    with TickRing.create(capacity=16) as ring:
        recorder = Recorder(ring, out, METADATA)
        pushed = [ring.push_tick(tick_values(k)) for k in range(20)]
        assert pushed == [True] * 12 + [False] * 8  # 4 of the 16 slots are the end reserve
        recorder.poll()
        for k in range(20, 30):
            ring.push_tick(tick_values(k))
        ring.push_end({"ticks": 26})
        recorder.run()
    log = read_trial_log(out)
    assert log.columns["tick"].tolist() == [*range(12), *range(20, 30)]
    assert log.events == [{"tick": 12, "kind": "ring_full", "detail": {"dropped_records": 8}}]


def test_a_non_finite_value_is_logged_as_null_not_lost(tmp_path):
    out = tmp_path / "trial.mcap"
    i = TICK_RECORD_FIELDS.index("activation")
    bad = list(tick_values(1))
    bad[i] = float("nan")
    with TickRing.create(capacity=16) as ring:
        recorder = Recorder(ring, out, METADATA)
        for values in (tick_values(0), tuple(bad), tick_values(2)):
            ring.push_tick(values)
        ring.push_end({})
        recorder.run()
    assert read_trial_log(out).columns["activation"].tolist() == [
        tick_values(0)[i], None, tick_values(2)[i]]


def test_sigkill_mid_trial_then_recover_loses_under_a_second(tmp_path):
    out = tmp_path / "trial.mcap"
    with TickRing.create() as ring:
        recorder = start_recorder_process(ring.name, out, METADATA)
        ring.push_event({"tick": 0, "kind": "start", "detail": ""})
        k = 0
        while ring.recorder_read_seq < 8_000:  # ≈ 4 s of trial, pushed as fast as it drains
            if ring.backlog < ring.tick_capacity:
                assert ring.push_tick(tick_values(k))
                k += 1
            else:
                time.sleep(0.0005)  # let the recorder drain (pacing, not synchronisation)
        os.kill(recorder.pid, signal.SIGKILL)
        for j in range(k, k + 4_000):  # ≈ 2 s more: the loop keeps going, dropping when full
            ring.push_tick(tick_values(j))
        recorder.wait(timeout=30)
        consumed_ticks = ring.recorder_read_seq - 1  # the start event came first
    assert not is_complete(out)

    assert hilctl_main(["recover", str(out)]) == 0
    with out.open("rb") as f:
        assert make_reader(f).get_summary() is not None
    log = read_trial_log(out)
    ticks = log.columns["tick"].tolist()
    assert ticks == list(range(len(ticks)))
    assert consumed_ticks - 2_000 <= len(ticks) <= consumed_ticks
    assert _tick_rows(log.columns) == [tick_values(k) for k in range(len(ticks))]
    assert log.events == [{"tick": 0, "kind": "start", "detail": {"text": ""}}]
    assert log.metadata[RECOVERY_METADATA]["ticks"] == len(ticks)
    assert {n: log.metadata[n] for n in METADATA} == METADATA
    assert (tmp_path / "trial.mcap.bak").stat().st_size > 0

    again = recover_trial_log(out)
    assert again.status == "complete"


def test_sigterm_drains_the_ring_and_finishes_cleanly(tmp_path):
    out = tmp_path / "trial.mcap"
    with TickRing.create() as ring:
        recorder = start_recorder_process(ring.name, out, METADATA)
        _push_all(ring, range(3_000))
        _wait_until(lambda: ring.recorder_read_seq == ring.write_seq, "the recorder to catch up")
        recorder.terminate()
        assert recorder.wait(timeout=30) == 0
    assert is_complete(out)
    log = read_trial_log(out)
    assert log.columns["tick"].tolist() == list(range(3_000))
    assert log.events == [{"tick": 3_000, "kind": "recorder_stopped",
                           "detail": {"text": "SIGTERM"}}]


def test_a_stop_right_after_the_start_loses_no_tick(tmp_path):
    """What a loop killed in its first 0.1 s leaves: the service SIGTERMs its group at once."""
    out = tmp_path / "trial.mcap"
    with TickRing.create() as ring:
        recorder = start_recorder_process(ring.name, out, METADATA)
        _push_all(ring, range(200))
        recorder.terminate()
        assert recorder.wait(timeout=30) == 0
    assert read_trial_log(out).columns["tick"].tolist() == list(range(200))


def test_a_recorder_that_cannot_start_is_an_error_with_its_reason(tmp_path):
    with pytest.raises(RecorderStartError, match=r"recorder for .*bad\.mcap: --ring "
                                                 r"'hilctl-no-such-ring': no such shared-memory"):
        start_recorder_process("hilctl-no-such-ring", tmp_path / "bad.mcap", METADATA)


_ORPHANING_PARENT = """
import json, sys
from hilctl.recording.recorder import start_recorder_process
p = start_recorder_process(sys.argv[1], sys.argv[2], json.loads(sys.argv[3]))
print(p.pid, flush=True)
"""


def test_recorder_finishes_the_file_when_its_loop_dies(tmp_path):
    out = tmp_path / "trial.mcap"
    with TickRing.create() as ring:
        _push_all(ring, range(100))  # published before the recorder starts: it must get them all
        parent = subprocess.run([sys.executable, "-c", _ORPHANING_PARENT, ring.name, str(out),
                                 json.dumps(METADATA)], capture_output=True, text=True,
                                check=True)
        pid = int(parent.stdout)
        _wait_until(lambda: not _alive(pid), "the orphaned recorder to exit")
    log = read_trial_log(out)
    assert log.columns["tick"].tolist() == list(range(100))
    assert log.events[-1]["kind"] == "recorder_stopped"
    assert log.events[-1]["detail"] == {"text": "producer exited without END"}


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as f:  # a zombie (not yet reaped by init) has exited
        return f.read().rsplit(")", 1)[1].split()[0] != "Z"


def test_recover_rejects_what_is_not_a_trial_file(tmp_path, capsys):
    bogus = tmp_path / "notes.mcap"
    bogus.write_text("not an mcap file")
    assert hilctl_main(["recover", str(bogus)]) == 2
    assert "not an MCAP file" in capsys.readouterr().err
    assert hilctl_main(["recover", str(tmp_path / "missing.mcap")]) == 2


@pytest.mark.parametrize(("cut_bytes", "all_ticks_kept"), [(1, True), (5_000, False)])
def test_recover_into_another_file_keeps_the_original(tmp_path, cut_bytes, all_ticks_kept):
    """A 1-byte cut tears only the last message index; 5 kB tears into the last chunk."""
    out = tmp_path / "trial.mcap"
    with TickRing.create() as ring:
        recorder = Recorder(ring, out, METADATA, flush_every_ticks=100)
        _push_and_poll(ring, recorder, 1_000)
        data = out.read_bytes()  # the file as a kill would leave it, torn mid-chunk
        recorder.close()
    torn = tmp_path / "torn.mcap"
    torn.write_bytes(data[:-cut_bytes])
    fixed = tmp_path / "fixed.mcap"
    report = recover_trial_log(torn, fixed)
    assert torn.read_bytes() == data[:-cut_bytes]
    ticks = read_trial_log(fixed).columns["tick"].tolist()
    assert ticks == list(range(report.ticks)) and report.ticks > 0
    assert (report.ticks == 1_000) is all_ticks_kept
    assert report.problem is not None


def _push_and_poll(ring: TickRing, recorder: Recorder, n: int) -> None:
    for k in range(n):
        ring.push_tick(tick_values(k))
        recorder.poll()
