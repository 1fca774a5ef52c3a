"""Starts that meet the end of the previous trial: waited for, not refused; a refused start
records nothing. The supervisor against a scripted loop (its answers in order), then the whole
service against ``hilctl serve --sim``, driving starts back to back."""

from __future__ import annotations

import asyncio
import json
from typing import Any

import pytest
from api_harness import Server, loop_available
from websockets.sync.client import connect

from hilctl.api.loop_client import LoopRefused
from hilctl.api.settings import Settings
from hilctl.api.supervisor import Supervisor, TrialConflict
from hilctl.registry import Registry
from hilctl.virtual_env.params import Trial

GUARD_S = 120.0  # failure guard only: trials here last about a second


class ScriptedLoop:
    """Answers ``status`` from ``statuses`` in turn (the last one repeats); ``start_trial``
    with ``start`` (an answer, or an exception to raise)."""

    process = None

    def __init__(self, statuses: list[dict[str, Any]], start: Any = None) -> None:
        self.statuses = statuses
        self.start = start if start is not None else {"ok": True, "tick": 0}
        self.ops: list[str] = []

    async def request(self, op: str, **fields: Any) -> dict[str, Any]:
        self.ops.append(op)
        if op == "status":
            return self.statuses.pop(0) if len(self.statuses) > 1 else self.statuses[0]
        if isinstance(self.start, Exception):
            raise self.start
        return self.start


def _status(state: str, trial: str | None = None, last: str | None = None) -> dict[str, Any]:
    return {"state": state, "tick": 0, "trial": {"id": trial} if trial else None,
            "last_trial": {"id": last, "status": "done"} if last else None}


def _supervisor(tmp_path, loop: ScriptedLoop) -> Supervisor:
    settings = Settings(data_dir=tmp_path, status_period_s=0.001)
    return Supervisor(settings, Registry(tmp_path / "registry.sqlite"), loop)  # type: ignore[arg-type]


def test_a_start_the_loop_refuses_leaves_no_trial_row(tmp_path):
    async def scenario() -> Supervisor:
        sup = _supervisor(tmp_path, ScriptedLoop([_status("inactive")],
                                                 start=LoopRefused("start_trial: refused")))
        await sup.start()
        with pytest.raises(LoopRefused):
            await sup.start_trial(Trial())
        await sup.close()
        return sup

    sup = asyncio.run(scenario())
    assert sup.registry.list().total == 0


def test_a_start_waits_for_a_trial_whose_file_is_being_closed(tmp_path):
    # the previous trial's ticks are over (inactive) but the loop still reports it for three
    # polls while its recorder closes the file; then it is the last trial
    closing = [_status("inactive", trial="a" * 32)] * 3
    loop = ScriptedLoop([*closing, _status("inactive", last="a" * 32)])

    async def scenario() -> None:
        sup = _supervisor(tmp_path, loop)
        await sup.start()
        await sup.ready_for_start()
        await sup.start_trial(Trial())
        await sup.close()

    asyncio.run(scenario())
    assert loop.ops.count("status") >= 4 and "start_trial" in loop.ops


def test_a_running_trial_is_refused_at_once_and_nothing_recorded(tmp_path):
    loop = ScriptedLoop([_status("active", trial="a" * 32)])

    async def scenario() -> Supervisor:
        sup = _supervisor(tmp_path, loop)
        await sup.start()
        with pytest.raises(TrialConflict, match=f"trial {'a' * 32} is running"):
            await sup.ready_for_start()
        await sup.close()
        return sup

    sup = asyncio.run(scenario())
    assert "start_trial" not in loop.ops and sup.registry.list().total == 0


def test_a_loop_in_fault_is_refused(tmp_path):
    async def scenario() -> None:
        sup = _supervisor(tmp_path, ScriptedLoop([_status("fault")]))
        await sup.start()
        with pytest.raises(TrialConflict, match="the loop is fault; recover it first"):
            await sup.ready_for_start()
        await sup.close()

    asyncio.run(scenario())


# -- against the real service ----------------------------------------------------------------------

needs_loop = pytest.mark.skipif(not loop_available(), reason="needs the real loop")


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with Server(tmp_path_factory.mktemp("races"), sim=True) as s:
        yield s


@pytest.fixture
def c(server):
    with server.client(headers=server.auth, timeout=GUARD_S + 10) as client:
        yield client


def _ended(c, trial_id: str) -> dict[str, Any]:
    trial = c.get(f"/trials/{trial_id}", params={"wait_s": GUARD_S}).json()
    assert trial["status"] not in ("queued", "running"), trial
    return trial


def _ticking(server) -> None:
    """Returns once the telemetry carries the running trial's ticks."""
    with connect(server.url.replace("http", "ws") + "/api/v1/telemetry", open_timeout=10) as ws:
        while not json.loads(ws.recv(timeout=GUARD_S)).get("ticks"):
            pass


@needs_loop
def test_a_start_right_after_a_stop_runs_and_a_refused_one_leaves_no_row(c, server):
    first = c.post("/trials", json={"duration_s": 60.0})
    assert first.status_code == 201, first.text
    _ticking(server)
    total = c.get("/trials").json()["total"]
    refused = c.post("/trials", json={"duration_s": 1.0})
    assert refused.status_code == 409, refused.text
    assert "is running; stop it first" in refused.json()["message"]
    assert c.get("/trials").json()["total"] == total  # the refusal recorded nothing

    assert c.post(f"/trials/{first.json()['id']}/stop").status_code == 200
    second = c.post("/trials", json={"duration_s": 0.5})  # the first is still closing its file
    assert second.status_code == 201, second.text
    assert _ended(c, first.json()["id"])["status"] == "aborted"
    assert _ended(c, second.json()["id"])["status"] == "done"


@needs_loop
def test_a_start_sent_as_the_telemetry_shows_the_end_runs(c, server):
    url = server.url.replace("http", "ws") + "/api/v1/telemetry"
    with connect(url, open_timeout=10) as ws:
        first = c.post("/trials", json={"duration_s": 0.5}).json()["id"]
        while not any(r.get("record") == "end" for r in json.loads(ws.recv(timeout=GUARD_S))
                      .get("records", ())):
            pass
        second = c.post("/trials", json={"duration_s": 0.5})
    assert second.status_code == 201, second.text
    assert _ended(c, first)["status"] == "done"
    assert _ended(c, second.json()["id"])["status"] == "done"


@needs_loop
def test_back_to_back_trials_each_start(c):
    for _ in range(3):
        r = c.post("/trials", json={"duration_s": 0.5})
        assert r.status_code == 201, r.text
        assert _ended(c, r.json()["id"])["status"] == "done"


class _AliveProcess:
    pid, exited = 12345, False


@pytest.mark.parametrize(("process", "silent_s", "lost"), [
    (None, 11.0, True),  # attached: nobody to ask whether it still runs
    (_AliveProcess(), 11.0, False),  # ours and alive: a starved machine, not a lost loop
    (_AliveProcess(), 121.0, True),
])
def test_a_silent_loop_is_called_lost_only_when_it_is_gone_or_silent_for_long(
        tmp_path, monkeypatch, process, silent_s, lost):
    loop = ScriptedLoop([_status("active", trial="b" * 32)])
    loop.process = process
    sup = _supervisor(tmp_path, loop)
    sup.registry.create_trial("b" * 32, Trial().model_dump(mode="json"))
    sup.registry.mark_running("b" * 32, str(tmp_path / "b.mcap"), None)
    sup._activate("b" * 32, seen=True)
    sup.status_at = sup._active_since = 1000.0
    monkeypatch.setattr("hilctl.api.supervisor.time.monotonic", lambda: 1000.0 + silent_s)
    spawned = []
    monkeypatch.setattr(sup, "_spawn", spawned.append)
    sup._check_loop_lost("timed out")
    assert (sup.registry.get("b" * 32)["status"] == "failed") is lost
    for coro in spawned:
        coro.close()
