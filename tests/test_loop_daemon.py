"""``hilctl loop``: trials on command over its socket, refusals, e-stop and recovery, shutdown."""

import subprocess
import sys

import pytest

from hilctl.recording.trial_log import read_trial_log
from hilctl.runtime.command_socket import request


@pytest.fixture
def daemon(tmp_path):
    sock, data = tmp_path / "loop.sock", tmp_path / "data"
    proc = subprocess.Popen([sys.executable, "-m", "hilctl.cli", "loop", "--socket", str(sock),
                             "--data-dir", str(data), "--overrun-policy", "skip",
                             # about commands, not fault detection: stalls must not fault it
                             "--sample-timeout-ticks", "4000"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    def ask(op, **fields):
        while True:  # until the loop has bound its socket
            assert proc.poll() is None, proc.communicate()
            try:
                return request(sock, {"id": 1, "op": op, **fields})
            except (FileNotFoundError, ConnectionRefusedError):
                continue

    yield ask, data, proc
    if proc.poll() is None:
        proc.kill()
    proc.communicate()


def _wait_for(ask, predicate):
    while True:
        status = ask("status")
        if predicate(status):
            return status


def test_trials_on_command_with_live_changes_and_stop(daemon):
    ask, data, proc = daemon
    assert ask("status")["state"] == "inactive"
    out = data / "t1.mcap"
    assert ask("start_trial", trial_id="t1", trial={"duration_s": 30}, out=str(out))["ok"]
    busy = ask("start_trial", trial_id="t2", trial={}, out=str(data / "t2.mcap"))
    assert busy == {"id": 1, "ok": False, "error": "start_trial: a trial is already running"}
    _wait_for(ask, lambda s: s["state"] == "active" and s["tick"] > 500)
    change = ask("set_params", changes={"gain": 2.0})
    assert change["ok"]
    assert ask("stop_trial")["ok"]
    status = _wait_for(ask, lambda s: s["last_trial"] is not None)
    assert status["state"] == "inactive" and status["last_trial"]["status"] == "aborted"
    log = read_trial_log(out)
    assert log.param_changes[0]["tick"] == change["tick"]
    assert log.columns["tick"].tolist() == list(range(status["last_trial"]["ticks"]))
    assert ask("shutdown") == {"id": 1, "ok": True}
    assert proc.wait(timeout=30) == 0


def test_refusals_estop_and_recover(daemon, tmp_path):
    ask, data, _ = daemon
    outside = ask("start_trial", trial={}, out=str(tmp_path / "outside.mcap"))
    assert not outside["ok"] and "inside the data directory" in outside["error"]
    invalid = ask("start_trial", trial={"duration_s": -1}, out=str(data / "x.mcap"))
    assert not invalid["ok"] and "duration_s = -1" in invalid["error"]
    assert "not in fault" in ask("recover")["error"]
    assert ask("estop")["ok"]
    assert ask("status")["state"] == "fault"
    refused = ask("start_trial", trial={}, out=str(data / "y.mcap"))
    assert not refused["ok"] and "recover it first" in refused["error"]
    assert ask("recover")["ok"] and ask("status")["state"] == "inactive"
