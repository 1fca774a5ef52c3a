"""A loop that dies under ``hilctl serve --sim`` is started again: its trial is failed with a
readable file, nothing of the dead loop is left running, and the next trial runs.

The loop is SIGKILLed for real. Waiting is on conditions: ``GET /trials/{id}?wait_s=`` returns at
the trial's end, and ``GET /status`` is polled until the loop says what is awaited; the guard
times only fail a test that would otherwise hang.
"""

from __future__ import annotations

import os
import signal

import pytest
from api_harness import GUARD_S, Server, loop_available, status_until
from proc_helpers import descendants, names_a_lost_link, wait_until_gone
from pydantic import ValidationError

from hilctl.api.loop_process import RestartPolicy
from hilctl.api.settings import Settings
from hilctl.api.supervisor import SHUTDOWN_ERROR
from hilctl.drivers.interfaces import Fault
from hilctl.recording.trial_log import read_trial_log
from hilctl.registry import Registry

IN_FLIGHT_TICKS = 200  # 0.1 s: the default drop from 1.2 m lands at tick ≈ 414
needs_loop = pytest.mark.skipif(not loop_available(),
                                reason="needs the real loop: `hilctl loop` is not available yet")


def _kill_loop(c) -> tuple[int, list[int]]:
    """SIGKILL the loop process; returns its pid and the processes it started (rig-sim...)."""
    pid = c.get("/status").json()["loop"]["pid"]
    started = descendants(pid)
    assert any("rig-sim" in cmdline for cmdline in started.values()), started
    os.kill(pid, signal.SIGKILL)
    return pid, list(started)


@needs_loop
def test_a_killed_loop_fails_its_trial_and_comes_back(tmp_path):
    with Server(tmp_path, sim=True) as server, \
            server.client(headers=server.auth, timeout=GUARD_S + 10) as c:
        before = c.get("/status").json()["loop"]
        assert before | {"pid": None, "events": []} == {
            "state": "up", "managed": True, "pid": None, "restarts": 0, "last_exit": None,
            "events": []}

        # Killed and run again within the first flight (touchdown is at tick ≈ 414): on a badly
        # loaded machine a stance can end in a real safety fault (vcm_range) before the kill.
        trial_id = c.post("/trials", json={"duration_s": 60.0}).json()["id"]
        status_until(c, lambda s: (s["loop_trial"] or {}).get("id") == trial_id
                      and s["tick"] >= IN_FLIGHT_TICKS, "first 0.1 s of the trial recorded")
        old_pid, old_members = _kill_loop(c)

        trial = c.get(f"/trials/{trial_id}", params={"wait_s": GUARD_S}).json()
        assert trial["status"] == "failed", trial
        assert "loop process exited during the trial (killed by SIGKILL)" in trial["error"]
        path = tmp_path / "killed.mcap"
        path.write_bytes(c.get(f"/trials/{trial_id}/mcap").content)
        ticks = len(read_trial_log(path).columns["tick"])
        assert ticks >= IN_FLIGHT_TICKS and trial["metrics"]["ticks"] == ticks

        status = status_until(c, lambda s: s["loop"]["state"] == "up", "loop back up")
        assert status["state"] == "inactive"
        loop = status["loop"]
        assert (loop["restarts"], loop["last_exit"]) == (1, "killed by SIGKILL")
        assert loop["pid"] not in (None, old_pid)
        assert [e["event"] for e in loop["events"]] == [
            "loop_exited", "loop_restarting", "loop_restarted"]
        assert f"pid {old_pid}: killed by SIGKILL" in loop["events"][0]["detail"]
        wait_until_gone(old_members, "the killed loop's rig-sim and recorder")  # no leak

        r = c.post("/trials", json={"duration_s": 0.1})
        assert r.status_code == 201, r.text
        again = c.get(f"/trials/{r.json()['id']}", params={"wait_s": GUARD_S}).json()
        assert again["status"] == "done", again
        assert again["metrics"]["ticks"] == IN_FLIGHT_TICKS
        assert c.get("/status").json()["loop"]["restarts"] == 1
    assert any("loop: loop_restarted" in line for line in server.stderr)  # the service's log


@needs_loop
@pytest.mark.parametrize(("env", "state"), [
    ({"HILCTL_LOOP_RESTART_BACKOFF_S": "600", "HILCTL_LOOP_RESTART_BACKOFF_MAX_S": "600"},
     "restarting"),
    ({"HILCTL_LOOP_RESTART_MAX": "0"}, "down"),
])
def test_without_a_loop_trials_are_refused_and_estop_still_answers(tmp_path, env, state):
    with Server(tmp_path, sim=True, env=env) as server, \
            server.client(headers=server.auth, timeout=GUARD_S + 10) as c:
        _, old_members = _kill_loop(c)
        status = status_until(c, lambda s: s["loop"]["state"] == state, f"loop {state}")
        assert status["state"] == "unavailable" and status["loop"]["pid"] is None
        assert f"the loop is {state}" in status["loop_error"]

        r = c.post("/trials", json={"duration_s": 1.0})
        assert r.status_code == 503, r.text
        assert f"start_trial: the loop is {state}" in r.json()["message"]
        assert c.get("/trials").json()["total"] == 0  # refused before anything was recorded

        r = c.post("/estop")
        assert r.status_code == 200, r.text
        estop = r.json()
        assert (estop["delivered"], estop["tick"]) == (False, None)
        assert f"the loop is {state}" in estop["message"]
        assert "setpoint timeout" in estop["message"]
        assert c.get("/health").json()["loop"] == "unavailable"
    assert server.process.returncode == 0  # a pending restart does not hold up the shutdown
    wait_until_gone(old_members, "the killed loop's rig-sim")


def test_restart_policy_backs_off_and_stops_at_the_limit():
    now = [0.0]
    policy = RestartPolicy(max_restarts=4, window_s=60.0, backoff_s=0.5, backoff_max_s=2.0,
                           clock=lambda: now[0])
    delays = []
    for _ in range(5):
        delays.append(policy.next_delay())
        now[0] += delays[-1] or 0.0
    assert delays == [0.5, 1.0, 2.0, 2.0, None]  # doubled, capped, then refused
    assert policy.next_delay() is None  # refused stays refused within the window
    now[0] = 0.5 + 60.0  # the first restart has left the window: one more is allowed
    assert policy.next_delay() == 2.0
    assert policy.next_delay() is None
    now[0] += 1000.0  # stable for a whole window: back to the first backoff
    assert [policy.next_delay() for _ in range(2)] == [0.5, 1.0]


def test_restart_policy_zero_never_restarts():
    assert RestartPolicy(0, 60.0, 0.5, 2.0, clock=lambda: 0.0).next_delay() is None


def test_restart_settings_are_validated():
    with pytest.raises(ValidationError, match="loop_restart_backoff_max_s = 1: must be at least "
                                              "loop_restart_backoff_s = 5"):
        Settings(loop_restart_backoff_s=5.0, loop_restart_backoff_max_s=1.0)
    with pytest.raises(ValidationError, match="loop_restart_max"):
        Settings(loop_restart_max=-1)


@needs_loop
def test_an_unplugged_rig_fails_its_trial_and_a_fresh_loop_reopens_it(tmp_path):
    """rig-sim SIGKILLed mid-trial (a USB-CAN adapter pulled): the trial fails on a link-down
    fault with every tick kept, the loop exits, and the service's new loop opens a new rig on
    which the next trial runs."""
    with Server(tmp_path, sim=True) as server, \
            server.client(headers=server.auth, timeout=GUARD_S + 10) as c:
        trial_id = c.post("/trials", json={"duration_s": 60.0}).json()["id"]
        status_until(c, lambda s: (s["loop_trial"] or {}).get("id") == trial_id
                      and s["tick"] >= IN_FLIGHT_TICKS, "first 0.1 s of the trial recorded")
        loop_pid = c.get("/status").json()["loop"]["pid"]
        rig_sim = [p for p, cmdline in descendants(loop_pid).items() if "rig-sim" in cmdline]
        assert len(rig_sim) == 1
        os.kill(rig_sim[0], signal.SIGKILL)

        trial = c.get(f"/trials/{trial_id}", params={"wait_s": GUARD_S}).json()
        assert trial["status"] == "failed", trial
        fault = trial["events"][-1]["detail"]
        assert trial["events"][-1]["kind"] == "fault" and fault["driver_faults"] & Fault.LINK_DOWN
        assert names_a_lost_link(fault["detail"])
        # the same words whether the service saw the trial end or the loop exit first
        assert trial["error"].startswith(f"sensor at tick {fault['tick']} ({fault['detail']})")
        assert trial["metrics"]["ticks"] == fault["tick"] + 1  # every tick up to the fault
        status = status_until(c, lambda s: s["loop"]["state"] == "up"
                               and s["loop"]["restarts"] == 1, "a fresh loop")
        assert status["loop"]["last_exit"] == "exit status 1"  # the loop left: its link was down
        r = c.post("/trials", json={"duration_s": 0.1})
        assert r.status_code == 201, r.text
        again = c.get(f"/trials/{r.json()['id']}", params={"wait_s": GUARD_S}).json()
        assert again["status"] == "done", again


@needs_loop
@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_stopping_the_service_mid_trial_ends_that_trial_aborted_with_its_file(tmp_path, signum):
    """docker stop or Ctrl-C on the service: the loop stops the trial and finishes its file,
    and the registry says so at once (not ``running`` until the next start calls it a crash)."""
    with Server(tmp_path, sim=True) as server, \
            server.client(headers=server.auth, timeout=GUARD_S + 10) as c:
        trial_id = c.post("/trials", json={"duration_s": 60.0}).json()["id"]
        status_until(c, lambda s: (s["loop_trial"] or {}).get("id") == trial_id
                      and s["tick"] >= IN_FLIGHT_TICKS, "first 0.1 s of the trial recorded")
        server.process.send_signal(signum)
        assert server.process.wait(GUARD_S) == 0
    registry = Registry(tmp_path / "registry.sqlite")
    row = registry.get(trial_id)
    registry.close()
    assert (row["status"], row["error"]) == ("aborted", SHUTDOWN_ERROR)
    log = read_trial_log(row["mcap_path"])
    assert row["metrics"]["ticks"] == len(log.columns["tick"]) >= IN_FLIGHT_TICKS
    assert log.events[-1]["kind"] == "stop"
