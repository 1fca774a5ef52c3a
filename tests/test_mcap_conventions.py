"""Trial files follow the MCAP ecosystem's conventions: one time base (the trial's wall-clock
start plus tick·dt), event details as JSON objects, data-section CRCs, and the Foxglove layout
shipped in docs/ names only topics and fields the files hold."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.records import DataEnd, Message, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import Writer
from test_fuzz_mcap import START_TIME_NS, TRIAL, write_realtime_trial

from hilctl.offline.trials import write_offline_log
from hilctl.recording import trial_log
from hilctl.recording.recovery import recover_trial_log
from hilctl.recording.trial_log import (
    EVENTS_SCHEMA,
    EVENTS_TOPIC,
    TIME_METADATA,
    TrialLogWriter,
    read_trial_log,
)
from hilctl.virtual_env.simulation import simulate

LAYOUT = Path(__file__).resolve().parents[1] / "docs" / "foxglove" / "hilctl-trial.json"
DT_NS = round(TRIAL.params.dt_s * 1e9)


def _records(path: Path) -> list:
    """Every record, through the mcap library's reader with every CRC it knows checked."""
    with path.open("rb") as f:
        return list(StreamReader(f, validate_crcs=True).records)


def _messages(path: Path, topic: str) -> list[Message]:
    records = _records(path)
    ids = {r.id for r in records if getattr(r, "topic", None) == topic}
    return [r for r in records if isinstance(r, Message) and r.channel_id in ids]


def _offline_trial(path: Path, start_time_ns: int | None = None) -> Path:
    """``hilctl simulate --out``'s file; its start is the wall clock unless one is named."""
    with pytest.MonkeyPatch.context() as patch:
        if start_time_ns is not None:
            patch.setattr(trial_log, "time_ns", lambda: start_time_ns)
        write_offline_log(path, TRIAL, simulate(TRIAL), "simulate")
    return path


@pytest.fixture(scope="module")
def realtime(tmp_path_factory) -> Path:
    return write_realtime_trial(tmp_path_factory.mktemp("realtime") / "realtime.mcap")


def _assert_stamped_from(path: Path, start_time_ns: int) -> None:
    ticks = _messages(path, "/hil/tick")
    assert [m.log_time for m in ticks] == [start_time_ns + m.sequence * DT_NS for m in ticks]
    assert all(m.publish_time == m.log_time for m in ticks)
    assert [json.loads(m.data)["tick"] for m in ticks] == list(range(TRIAL.ticks))
    events = _messages(path, EVENTS_TOPIC)
    assert events and all(m.log_time == start_time_ns + json.loads(m.data)["tick"] * DT_NS
                          for m in events)
    assert read_trial_log(path).metadata[TIME_METADATA] == {"start_time_ns": start_time_ns,
                                                            "dt_ns": DT_NS}


def test_a_real_time_trial_is_stamped_from_its_start(realtime):
    _assert_stamped_from(realtime, START_TIME_NS)


def test_a_simulation_is_stamped_from_the_wall_clock_when_it_is_written(tmp_path):
    before_ns = time.time_ns()
    path = _offline_trial(tmp_path / "sim.mcap")
    after_ns = time.time_ns()
    start_ns = read_trial_log(path).metadata[TIME_METADATA]["start_time_ns"]
    assert before_ns <= start_ns <= after_ns
    _assert_stamped_from(path, start_ns)


def test_two_simulations_differ_by_their_start_time_only(tmp_path):
    a = read_trial_log(_offline_trial(tmp_path / "a.mcap"))
    b = read_trial_log(_offline_trial(tmp_path / "b.mcap"))
    assert a.columns.keys() == b.columns.keys()
    for name in a.columns:
        np.testing.assert_array_equal(a.columns[name], b.columns[name])
    assert a.events == b.events
    same = [_offline_trial(tmp_path / f"{n}.mcap", START_TIME_NS).read_bytes() for n in "cd"]
    assert same[0] == same[1]
    later = _offline_trial(tmp_path / "e.mcap", START_TIME_NS + 1).read_bytes()
    assert later != same[0]


def test_event_details_are_json_objects_in_the_file(tmp_path, realtime):
    assert EVENTS_SCHEMA["properties"]["detail"]["type"] == "object"
    path = tmp_path / "events.mcap"
    with TrialLogWriter(path, TRIAL.params.dt_s, START_TIME_NS) as log:
        log.write(EVENTS_TOPIC, 1, {"tick": 1, "kind": "fault",
                                    "detail": {"reason": "sensor", "driver_faults": 4}})
        log.write(EVENTS_TOPIC, 2, {"tick": 2, "kind": "phase_lock",
                                    "detail": json.dumps({"shift_us": 12.5})})
        log.write(EVENTS_TOPIC, 3, {"tick": 3, "kind": "stop",
                                    "detail": "stopped by the operator"})
        log.write(EVENTS_TOPIC, 4, {"tick": 4, "kind": "ring_full", "detail": "8"})
        log.write(EVENTS_TOPIC, 5, {"tick": 5, "kind": "touchdown"})
    expected = [{"tick": 1, "kind": "fault", "detail": {  # the writer puts the words in
                    "reason": "sensor", "driver_faults": 4, "driver_fault_names": ["STALE"],
                    "text": "sensor: a driver fault; STALE (the load cell's counts froze: a "
                            "stuck sensor)"}},
                {"tick": 2, "kind": "phase_lock", "detail": {"shift_us": 12.5}},
                {"tick": 3, "kind": "stop", "detail": {"text": "stopped by the operator"}},
                {"tick": 4, "kind": "ring_full", "detail": {"text": "8"}},
                {"tick": 5, "kind": "touchdown"}]
    assert [json.loads(m.data) for m in _messages(path, EVENTS_TOPIC)] == expected
    assert read_trial_log(path).events == expected
    # the loop passes its details as JSON text today: in the file they are objects
    loop_events = [json.loads(m.data) for m in _messages(realtime, EVENTS_TOPIC)]
    assert all(isinstance(e["detail"], dict) for e in loop_events)
    start = next(e for e in loop_events if e["kind"] == "start")
    assert "guarantees" in start["detail"]


def _old_trial(path: Path) -> Path:
    """A file as hilctl wrote them before: details as strings, log times from 0, no data CRC."""
    with path.open("wb") as f:
        writer = Writer(f)
        writer.start()
        old_schema = {**EVENTS_SCHEMA, "properties": {**EVENTS_SCHEMA["properties"],
                                                      "detail": {"type": "string"}}}
        channel = writer.register_channel(EVENTS_TOPIC, "json", writer.register_schema(
            "hilctl.Event", "jsonschema", json.dumps(old_schema).encode()))
        for tick, detail in ((0, json.dumps({"reason": "sensor", "driver_faults": 65536})),
                             (7, "stopped by the operator")):
            writer.add_message(channel, tick * DT_NS, json.dumps(
                {"tick": tick, "kind": "fault" if tick == 0 else "stop",
                 "detail": detail}).encode(), tick * DT_NS, tick)
        writer.finish()
    return path


def test_a_file_with_string_details_reads_them_as_objects(tmp_path):
    path = _old_trial(tmp_path / "old.mcap")
    want = [{"tick": 0, "kind": "fault", "detail": {"reason": "sensor", "driver_faults": 65536}},
            {"tick": 7, "kind": "stop", "detail": {"text": "stopped by the operator"}}]
    log = read_trial_log(path)
    assert log.events == want and log.problem() is None
    report = recover_trial_log(path)
    assert report.status == "complete" and report.events == want


def test_every_file_carries_a_data_section_crc_that_the_mcap_reader_checks(tmp_path, realtime):
    offline = _offline_trial(tmp_path / "sim.mcap", START_TIME_NS)
    for path in (realtime, offline):
        (end,) = [r for r in _records(path) if isinstance(r, DataEnd)]
        assert end.data_section_crc != 0
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(realtime.read_bytes()[:len(realtime.read_bytes()) * 2 // 3])
    rebuilt = tmp_path / "rebuilt.mcap"
    recover_trial_log(cut, rebuilt)
    (end,) = [r for r in _records(rebuilt) if isinstance(r, DataEnd)]
    assert end.data_section_crc != 0


def test_damaged_metadata_is_found_by_the_data_crc_and_recovered(tmp_path):
    """A digit changed in a metadata value: still JSON, outside every chunk, so only the data
    section's CRC shows that the file is not what was written."""
    data = bytearray(_offline_trial(tmp_path / "sim.mcap", START_TIME_NS).read_bytes())
    at = data.index(str(START_TIME_NS).encode())
    data[at] = ord("2")
    path = tmp_path / "damaged.mcap"
    path.write_bytes(bytes(data))
    log = read_trial_log(path)
    assert log.metadata[TIME_METADATA]["start_time_ns"] != START_TIME_NS  # it reads, wrongly
    assert log.problem().startswith("damaged: the data section fails its CRC")
    with pytest.raises(Exception, match="crc validation failed in DataEnd"):
        _records(path)
    report = recover_trial_log(path)
    assert report.status == "recovered" and report.ticks == TRIAL.ticks
    assert "DataEnd" in report.problem
    rebuilt = read_trial_log(path)
    assert rebuilt.problem() is None
    assert rebuilt.partial().startswith("recovered by 'hilctl recover'")


def _leaves(node) -> list[str]:
    if isinstance(node, str):
        return [node]
    return _leaves(node["first"]) + _leaves(node["second"])


def _layout_paths(layout: dict) -> list[str]:
    """Every message path a panel plots or shows: '/topic.field' or '/topic'."""
    paths = []
    for config in layout["configById"].values():
        paths += [p["value"] for p in config.get("paths", [])]
        paths += [config["topicPath"]] if "topicPath" in config else []
    return paths


def test_the_foxglove_layout_names_only_what_a_trial_file_holds(realtime):
    layout = json.loads(LAYOUT.read_text())
    assert sorted(_leaves(layout["layout"])) == sorted(layout["configById"])
    assert {panel.split("!")[0] for panel in layout["configById"]} == {
        "Plot", "StateTransitions", "RawMessages"}
    records = _records(realtime)
    schemas = {s.id: json.loads(s.data) for s in records if isinstance(s, Schema)}
    channels = {r.topic: r for r in records if hasattr(r, "topic")}
    first = {}  # channel id -> its first message
    for m in records:
        if isinstance(m, Message):
            first.setdefault(m.channel_id, json.loads(m.data))
    sample = {topic: first[c.id] for topic, c in channels.items() if c.id in first}
    paths = _layout_paths(layout)
    assert {"/hil/tick.y_m", "/hil/tick.force_n", "/hil/tick.l_ce_m", "/hil/tick.l_cmd_m",
            "/hil/tick.stim", "/hil/tick.pulse", "/hil/tick.lateness_us", "/hil/tick.tet_us",
            "/hil/events"} <= set(paths)
    for path in paths:
        topic, _, field = path.partition(".")
        assert topic in sample, f"{path}: no {topic} messages in a real-time trial file"
        if field:
            assert field in schemas[channels[topic].schema_id]["properties"], path
            assert isinstance(sample[topic][field], int | float), path
