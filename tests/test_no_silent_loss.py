"""No tick is lost without a word: the ring holds 10 s of ticks, and a recorder that still falls
behind stops the trial on a ``recorder`` fault with every tick up to it in the file."""

from __future__ import annotations

import pytest
from loop_helpers import make_runtime
from test_ring import tick_values

from hilctl.recording.recorder import Recorder
from hilctl.recording.ring import END_RESERVE_SLOTS, TickRing
from hilctl.recording.trial_log import read_trial_log
from hilctl.virtual_env.params import ModelParams, Trial

TICK_RATE_HZ = 2000


def test_the_default_ring_holds_ten_seconds_of_ticks():
    with TickRing.create() as ring:
        assert ring.tick_capacity >= 10 * TICK_RATE_HZ


def test_a_full_ring_refuses_ticks_but_keeps_room_to_end_the_trial():
    with TickRing.create(capacity=256) as ring:
        accepted = 0
        while ring.push_tick(tick_values(accepted)):
            accepted += 1
        assert accepted == 256 - END_RESERVE_SLOTS
        assert ring.push_last_tick(tick_values(accepted))
        assert ring.push_event({"tick": accepted, "kind": "fault", "detail": "recorder"})
        assert ring.push_end({"tick": accepted + 1, "status": "failed"})
        records = ring.pop_batch(256)
        assert [v[0] for _, v in records[:-2]] == list(range(accepted + 1))


def test_a_stalled_recorder_ends_the_trial_on_a_recorder_fault_with_every_tick_kept(tmp_path):
    """The recorder does not read during the trial (a stalled disk); it drains afterwards."""
    out = tmp_path / "stalled.mcap"
    trial = Trial(params=ModelParams(), duration_s=1.0)
    runtime, _ = make_runtime()
    with TickRing.create(capacity=512) as ring:
        recorder = Recorder(ring, out, {"hilctl.test": {"case": "stalled recorder"}})
        try:
            summary = runtime.run_trial(trial, ring)
        finally:
            runtime.close()
        while not recorder.ended and recorder.poll():
            pass
        recorder.close()
    assert summary.status == "failed"
    assert [f["reason"] for f in summary.faults] == ["recorder"]
    fault_tick = summary.faults[0]["tick"]
    assert fault_tick < trial.ticks - 1, "the ring filled before the trial's end"
    log = read_trial_log(out)
    assert log.columns["tick"].tolist() == list(range(fault_tick + 1))
    faults = [e for e in log.events if e["kind"] == "fault"]
    assert len(faults) == 1 and faults[0]["detail"]["reason"] == "recorder"
    assert log.metadata["hilctl.summary"]["status"] == "failed"


@pytest.mark.parametrize("stalled_at", [0, 100])
def test_an_isometric_trial_stops_on_a_recorder_fault_too(tmp_path, stalled_at):
    out = tmp_path / "iso.mcap"
    trial = Trial(params=ModelParams(), duration_s=0.5)
    runtime, _ = make_runtime()
    with TickRing.create(capacity=256) as ring:
        recorder = Recorder(ring, out, {"hilctl.test": {"case": "stalled isometric"}})
        for _ in range(stalled_at):
            recorder.poll()
        try:
            summary = runtime.run_isometric(trial, frozenset({10}), ring)
        finally:
            runtime.close()
        while not recorder.ended and recorder.poll():
            pass
        recorder.close()
    assert summary.status == "failed" and summary.faults[0]["reason"] == "recorder"
    log = read_trial_log(out)
    assert log.columns["tick"].tolist() == list(range(summary.faults[0]["tick"] + 1))
