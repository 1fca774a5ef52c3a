"""A long trial is read block by block (issue 26 item 9): the ticks parsed a block at a time,
only the columns a reader uses kept, and replay turning them into numbers a block at a time,
must give exactly what one read of the whole file gives. The blocks are made small here so that
a short real-time trial crosses many of their boundaries."""

from __future__ import annotations

import json

import numpy as np
import pytest

from hilctl.analysis import replay as replay_module
from hilctl.analysis.replay import REPLAYED_COLUMNS, replay_log
from hilctl.analysis.scoring import SCORED_COLUMNS, analyze_file
from hilctl.cli import main
from hilctl.json_values import json_safe
from hilctl.recording import trial_log
from hilctl.recording.trial_log import read_trial_log

WHOLE = 1 << 40  # a block larger than any file: the whole file parsed at once


@pytest.fixture(scope="module")
def lockstep_file(tmp_path_factory):
    """A 5 s trial of the real loop on the lock-step rig: 10 000 ticks, real-time columns."""
    path = tmp_path_factory.mktemp("streamed") / "trial.mcap"
    assert main(["run", "--rig", "lockstep", "--duration-s", "5", "--out", str(path),
                 "--json"]) == 0
    return path


def _read(path, monkeypatch, block: int, columns=None):
    monkeypatch.setattr(trial_log, "TICK_BLOCK", block)
    return read_trial_log(path, columns)


def test_the_blocks_read_every_tick_and_event_as_one_read_does(lockstep_file, monkeypatch):
    whole = _read(lockstep_file, monkeypatch, WHOLE)
    blocks = _read(lockstep_file, monkeypatch, 999)
    assert whole.columns["tick"].tolist() == list(range(10_000))
    assert list(blocks.columns) == list(whole.columns)
    for name, column in whole.columns.items():
        assert blocks.columns[name].dtype == column.dtype, name
        np.testing.assert_array_equal(blocks.columns[name], column, err_msg=name)
    assert (blocks.events, blocks.param_changes, blocks.metadata) == (
        whole.events, whole.param_changes, whole.metadata)


def test_a_read_keeps_only_the_columns_asked_for(lockstep_file, monkeypatch):
    log = _read(lockstep_file, monkeypatch, 999, SCORED_COLUMNS)
    assert set(log.columns) == {"tick", "phase", *SCORED_COLUMNS}


def test_analyze_of_the_streamed_read_equals_analyze_of_the_whole_file(lockstep_file,
                                                                       monkeypatch, capsys):
    monkeypatch.setattr(trial_log, "TICK_BLOCK", WHOLE)
    _, whole = analyze_file(lockstep_file)  # every column, one block
    monkeypatch.setattr(trial_log, "TICK_BLOCK", 999)
    _, streamed = analyze_file(lockstep_file, SCORED_COLUMNS)
    assert json.dumps(json_safe(streamed.summary())) == json.dumps(json_safe(whole.summary()))
    assert whole.timing is not None and len(whole.hops) > 3  # real-time, several hops
    assert main(["analyze", str(lockstep_file), "--json"]) == 0  # the command's streamed read
    printed = json.loads(capsys.readouterr().out)
    assert printed["hops"] == json_safe(whole.summary())["hops"]


def test_replay_in_blocks_is_bit_exact_and_finds_the_same_first_mismatch(lockstep_file,
                                                                         monkeypatch):
    monkeypatch.setattr(replay_module, "_REPLAY_BLOCK", WHOLE)
    whole = replay_log(_read(lockstep_file, monkeypatch, WHOLE))
    assert (whole.ticks, whole.mismatched_ticks, whole.first_mismatch_tick) == (10_000, 0, None)
    monkeypatch.setattr(replay_module, "_REPLAY_BLOCK", 777)
    log = _read(lockstep_file, monkeypatch, 999, REPLAYED_COLUMNS)
    assert replay_log(log) == whole
    # one changed force sample in stance, just past a replay block's start, changes the leg
    k = int(np.flatnonzero(log.columns["phase"][4 * 777:] == 1)[0]) + 4 * 777
    log.columns["force_n"][k] += 1e-3
    tampered = replay_log(log)
    monkeypatch.setattr(replay_module, "_REPLAY_BLOCK", WHOLE)
    assert replay_log(log) == tampered
    assert tampered.first_mismatch_tick == k and tampered.mismatched_ticks > 0
