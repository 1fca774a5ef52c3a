"""``hilctl serve --foxglove``: a client speaking Foxglove's WebSocket protocol (the SDK's
subprotocol, ``foxglove.sdk.v1``, over the ``websockets`` library: the SDK has no Python
client) subscribes during a simulated real-time trial and receives the trial file's channels:
the same topics and schemas, ticks at the telemetry rate equal to the file's own rows, valid
against the schema, every path the shipped layout plots; a second client that never reads
costs the trial nothing."""

from __future__ import annotations

import itertools
import json
import struct
import time

import jsonschema
import pytest
from api_harness import GUARD_S, Server, free_port
from test_mcap_conventions import LAYOUT, _layout_paths
from websockets.sync.client import ClientConnection, connect

from hilctl.api.foxglove_bridge import RATE_HZ
from hilctl.api.telemetry_hub import decimation
from hilctl.cli import main
from hilctl.recording.trial_log import (
    EVENTS_SCHEMA,
    EVENTS_TOPIC,
    PARAMS_SCHEMA,
    PARAMS_TOPIC,
    TICK_SCHEMA,
    TICK_TOPIC,
    read_trial_log,
)

SUBPROTOCOL = "foxglove.sdk.v1"
_MESSAGE_DATA = 0x01
_HEADER = struct.Struct("<BIQ")  # opcode, subscription id, log time (ns)


def _subscribe(ws: ClientConnection) -> dict[int, str]:
    """The server's hello and channels, and a subscription to every channel: id -> topic."""
    info = json.loads(ws.recv(timeout=GUARD_S))
    assert info["op"] == "serverInfo" and info["name"] == "hilctl"
    advertised = json.loads(ws.recv(timeout=GUARD_S))
    assert advertised["op"] == "advertise"
    channels = {c["topic"]: c for c in advertised["channels"]}
    for topic, schema in ((TICK_TOPIC, TICK_SCHEMA), (PARAMS_TOPIC, PARAMS_SCHEMA),
                          (EVENTS_TOPIC, EVENTS_SCHEMA)):  # the trial file's channels
        c = channels[topic]
        assert (c["encoding"], c["schemaName"], c["schemaEncoding"]) == (
            "json", schema["title"], "jsonschema")
        assert json.loads(c["schema"]) == schema
    subscriptions = {i: topic for i, topic in enumerate(channels, start=1)}
    ws.send(json.dumps({"op": "subscribe", "subscriptions": [
        {"id": i, "channelId": channels[topic]["id"]} for i, topic in subscriptions.items()]}))
    return subscriptions


def _messages_until_stop(ws: ClientConnection, subscriptions: dict[int, str]
                         ) -> dict[str, list[tuple[int, dict]]]:
    """(log time, message) per topic, until the trial's ``end`` event."""
    received: dict[str, list[tuple[int, dict]]] = {t: [] for t in subscriptions.values()}
    deadline = time.monotonic() + GUARD_S  # a failure guard only
    while time.monotonic() < deadline:
        frame = ws.recv(timeout=GUARD_S)
        if isinstance(frame, str):  # status and other control messages
            continue
        opcode, subscription, log_time = _HEADER.unpack_from(frame)
        assert opcode == _MESSAGE_DATA
        message = json.loads(frame[_HEADER.size:])
        topic = subscriptions[subscription]
        received[topic].append((log_time, message))
        if topic == EVENTS_TOPIC and message["kind"] == "end":
            return received
    raise AssertionError(f"no end event within {GUARD_S:g} s")


@pytest.fixture(scope="module")
def streamed(tmp_path_factory):
    """A 2 s trial on the simulated rig with one Foxglove client reading and one that never
    reads a byte after subscribing: what the reader received, the trial, its file."""
    data = tmp_path_factory.mktemp("foxglove")
    port = free_port()
    with Server(data, sim=True, args=["--foxglove", f"127.0.0.1:{port}"]) as server, \
            server.client(headers=server.auth, timeout=GUARD_S + 10) as c, \
            connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL],
                    open_timeout=GUARD_S) as reader, \
            connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL],
                    open_timeout=GUARD_S, max_queue=1) as stalled:
        _subscribe(stalled)  # and never read again
        subscriptions = _subscribe(reader)
        r = c.post("/trials", json={"gain": 2.0, "duration_s": 2.0})
        assert r.status_code == 201, r.text
        received = _messages_until_stop(reader, subscriptions)
        trial = c.get(f"/trials/{r.json()['id']}", params={"wait_s": GUARD_S}).json()
        (data / "t.mcap").write_bytes(c.get(trial["mcap_url"].removeprefix("/api/v1")).content)
    return received, trial, read_trial_log(data / "t.mcap")


def test_ticks_arrive_at_the_telemetry_rate_valid_and_equal_to_the_file(streamed):
    received, trial, log = streamed
    assert trial["status"] == "done", trial  # the client that stopped reading cost nothing
    ticks = [m for _, m in received[TICK_TOPIC]]
    assert len(ticks) > 10
    for message in ticks:
        jsonschema.validate(message, TICK_SCHEMA)
    every = decimation(RATE_HZ)
    numbers = [m["tick"] for m in ticks]
    gaps = [b - a for a, b in itertools.pairwise(numbers)]
    assert all(g > 0 and g % every == 0 for g in gaps), gaps  # in order, one in ``every``
    assert sorted(gaps)[len(gaps) // 2] == every  # mostly none lost
    for message in ticks:  # the row the file holds for that tick, every field equal
        k = message["tick"]
        assert message == {n: log.columns[n][k].item() for n in message}, k
    assert set(ticks[0]) == set(log.columns)
    times = [t for t, _ in received[TICK_TOPIC]]
    # stamped as the file stamps them: the trial's start + tick · dt
    assert [b - a for a, b in itertools.pairwise(times)] == [g * 500_000 for g in gaps]


def test_events_arrive_valid_and_as_the_file_logs_them(streamed):
    received, _, log = streamed
    events = [m for _, m in received[EVENTS_TOPIC]]
    for message in events:
        jsonschema.validate(message, EVENTS_SCHEMA)
    kinds = [e["kind"] for e in events]
    assert kinds[0] == "start" and kinds[-1] == "end"
    assert events[0] == log.events[0]
    end = events[-1]["detail"]  # the trial's summary, as its file's hilctl.summary says it
    assert (end["status"], end["tick"]) == ("done", log.metadata["hilctl.summary"]["tick"])


@pytest.mark.parametrize("address,says", [("nohost", "HOST:PORT"),
                                          ("127.0.0.1:99999", "[0, 65535]")])
def test_a_bad_address_is_one_message(address, says, tmp_path, capsys):
    capsys.readouterr()
    assert main(["serve", "--foxglove", address, "--data-dir", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("hilctl serve: --foxglove") and says in err and "\n" not in err


def test_the_shipped_layout_finds_every_path_it_plots_live(streamed):
    received, _, _ = streamed
    first = {topic: messages[0][1] for topic, messages in received.items() if messages}
    for path in _layout_paths(json.loads(LAYOUT.read_text())):
        topic, _, field = path.partition(".")
        assert topic in first, f"{path}: no {topic} messages live"
        if field:
            assert isinstance(first[topic][field], int | float), path
