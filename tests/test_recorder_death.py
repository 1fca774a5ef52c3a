"""A trial whose recorder dies is never ``done`` (issue 26, item 1, defect D5).

Killed mid-trial, the recorder is noticed on the next tick through its pidfd: the trial ends on a
``recorder`` fault with the rig made safe, says how many ticks its file holds of those it ran, and
names ``hilctl recover``. A recorder that ends badly after the last tick fails the trial too.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys

from api_harness import GUARD_S, Server, status_until
from loop_helpers import make_runtime
from proc_helpers import descendants, wait_until

from hilctl.recording.recorder import RecorderLink
from hilctl.recording.trial_log import read_trial_log
from hilctl.runtime.recorded import account_for_lost_recorder, run_recorded
from hilctl.runtime.status import TrialStatus, TrialSummary
from hilctl.virtual_env.params import ModelParams, Trial

KILL_AT_TICK = 1500


def _kill_and_wait(pid: int) -> None:
    """SIGKILL ``pid`` and block until it has died (not reaped: the loop's link reaps it)."""
    os.kill(pid, signal.SIGKILL)
    os.waitid(os.P_PID, pid, os.WEXITED | os.WNOWAIT)


def test_a_recorder_killed_mid_trial_ends_the_trial_on_the_next_tick(tmp_path):
    out = tmp_path / "killed.mcap"
    trial = Trial(params=ModelParams(), duration_s=3.0)
    runtime, rig = make_runtime()
    links: list[RecorderLink] = []

    def kill_at(tick: int) -> None:
        if tick == KILL_AT_TICK:
            _kill_and_wait(links[0].process.pid)

    try:
        summary = run_recorded(out, runtime.trial_metadata(trial, None, "lockstep"),
                               trial.params.dt_s,
                               lambda sink: runtime.run_trial(trial, sink, kill_at),
                               lockstep=True, on_start=links.append)
    finally:
        runtime.close()
    assert summary.status == TrialStatus.FAILED
    assert [f["reason"] for f in summary.faults] == ["recorder"]
    fault = summary.faults[0]
    assert fault["tick"] == KILL_AT_TICK + 1, "seen on the tick after the kill"
    assert summary.ticks == KILL_AT_TICK + 2
    assert "killed by SIGKILL" in fault["detail"]
    assert fault["recover"] == f"hilctl recover {out}"
    assert fault["ticks_run"] == summary.ticks
    assert 0 <= fault["ticks_in_file"] < summary.ticks
    assert f"holds {fault['ticks_in_file']} of the {summary.ticks} ticks" in fault["file"]
    # the rig was made safe on that tick: no pulse, the VCM held at the last command
    last_setpoint, last_pulse = rig.writes[-1]
    assert not last_pulse
    assert last_setpoint == rig.writes[-2][0]


def test_a_recorder_that_fails_after_the_last_tick_fails_the_trial(tmp_path):
    """It ended before finishing the file: the trial has no fault of its own, and gets one."""
    out = tmp_path / "cut.mcap"
    _cli("simulate", "--duration-s", "1", "--out", str(out))
    size = out.stat().st_size
    with out.open("r+b") as f:
        f.truncate(size // 2)  # an unfinished file, as a killed writer leaves it
    summary = TrialSummary(ticks=2000, status=TrialStatus.DONE)
    account_for_lost_recorder(summary, out, -signal.SIGKILL)
    assert summary.status == TrialStatus.FAILED
    (fault,) = summary.faults
    assert fault["reason"] == "recorder"
    assert "killed by SIGKILL after the trial's last tick" in fault["detail"]
    assert 0 < fault["ticks_in_file"] < 2000
    assert "(unfinished)" in fault["file"]


def test_hilctl_run_with_its_recorder_killed_exits_1_saying_what_the_file_holds(tmp_path):
    """D5 on the CLI: the recorder SIGKILLed from outside while the trial runs."""
    out = tmp_path / "trial.mcap"
    proc = subprocess.Popen(_argv("run", "--rig", "lockstep", "--duration-s", "20", "--json",
                                  "--out", str(out)),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    wait_until(lambda: out.exists() and out.stat().st_size > 200_000,
               "the recorder to have written part of the trial")
    (recorder,) = [pid for pid, cmd in descendants(proc.pid).items()
                   if "hilctl.recording.recorder" in cmd]
    os.kill(recorder, signal.SIGKILL)
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 1, stderr
    result = json.loads(stdout)
    assert result["status"] == "failed"
    (fault,) = result["faults"]
    assert fault["reason"] == "recorder"
    assert fault["ticks_in_file"] < fault["ticks_run"] < 40_000
    assert fault["recover"] == f"hilctl recover {out}"
    assert "Traceback" not in stderr
    recovered = _cli("recover", str(out))
    assert recovered.returncode == 0, recovered.stderr
    assert len(read_trial_log(out).columns["tick"]) == fault["ticks_in_file"]


def _argv(*args: str) -> list[str]:
    return [sys.executable, "-m", "hilctl.cli", *args]


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(_argv(*args), capture_output=True, text=True, timeout=300, check=False)


def test_the_service_fails_a_trial_whose_recorder_was_killed_and_says_so(tmp_path):
    """D5 on the API: the trial is ``failed`` in the registry, and its fault names the file's
    count and ``hilctl recover`` (the service then recovers the file itself)."""
    with Server(tmp_path, sim=True) as server, \
            server.client(headers=server.auth, timeout=GUARD_S + 10) as c:
        trial_id = c.post("/trials", json={"duration_s": 30.0}).json()["id"]
        status = status_until(c, lambda s: (s["loop_trial"] or {}).get("id") == trial_id
                               and s["tick"] >= 2000, "the trial's first second")
        (recorder,) = [pid for pid, cmd in descendants(status["loop"]["pid"]).items()
                       if "hilctl.recording.recorder" in cmd]
        os.kill(recorder, signal.SIGKILL)
        trial = c.get(f"/trials/{trial_id}", params={"wait_s": GUARD_S}).json()
        assert trial["status"] == "failed", trial
        assert "killed by SIGKILL mid-trial" in trial["error"]
        last = c.get("/status").json()["last_trial"]
        (fault,) = last["faults"]
        assert fault["reason"] == "recorder"
        assert fault["recover"].startswith("hilctl recover ")
        assert fault["ticks_in_file"] < fault["ticks_run"] < 60_000
