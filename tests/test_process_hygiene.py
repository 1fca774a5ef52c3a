"""Process hygiene with real processes: children the current directory cannot shadow, one loop per
data directory, nothing left running when the service is SIGKILLed, a recorder that cannot start
says why, and a terminal's Ctrl-C on ``hilctl run`` ends the trial cleanly."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest
from api_harness import Server, free_port
from proc_helpers import alive, descendants, wait_until, wait_until_gone

from hilctl.recording.recorder import RecorderStartError, start_recorder_process
from hilctl.recording.recovery import is_complete
from hilctl.recording.ring import TickRing
from hilctl.recording.trial_log import read_trial_log
from hilctl.runtime.command_socket import request


def _hilctl(*args: str) -> list[str]:
    return [sys.executable, "-P", "-m", "hilctl.cli", *args]


def test_children_start_even_where_folders_shadow_the_package(tmp_path):
    for name in ("hilctl", "drivers", "protocols"):
        (tmp_path / name).mkdir()
        (tmp_path / name / "__init__.py").write_text(f"raise ImportError('shadowing {name}')\n")
    out = tmp_path / "trial.mcap"
    result = subprocess.run(_hilctl("run", "--rig", "sim", "--duration-s", "1", "--out", str(out),
                                    "--overrun-policy", "skip", "--sample-timeout-ticks", "4000"),
                            cwd=tmp_path, capture_output=True, text=True, timeout=120,
                            check=False)
    assert result.returncode == 0, result.stderr
    assert is_complete(out) and len(read_trial_log(out).columns["tick"]) == 2000


def _start_loop(sock: Path, data: Path) -> subprocess.Popen:
    proc = subprocess.Popen(_hilctl("loop", "--socket", str(sock), "--data-dir", str(data),
                                    "--overrun-policy", "skip"),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    def answers() -> bool:
        assert proc.poll() is None, proc.communicate()
        try:
            return request(sock, {"id": 1, "op": "status"})["ok"]
        except (FileNotFoundError, ConnectionRefusedError):
            return False

    wait_until(answers, "the loop to answer")
    return proc


def _ticking(sock: Path, ticks: int) -> bool:
    """Has the loop on ``sock`` run ``ticks`` ticks of a trial?"""
    try:
        status = request(sock, {"id": 0, "op": "status"})
    except (FileNotFoundError, ConnectionRefusedError, TimeoutError):  # busy: ask again
        return False
    return status["state"] == "active" and status["tick"] >= ticks


def test_one_loop_per_data_directory(tmp_path):
    data = tmp_path / "data"
    first = _start_loop(tmp_path / "first.sock", data)
    try:
        second = subprocess.run(_hilctl("loop", "--socket", str(tmp_path / "second.sock"),
                                        "--data-dir", str(data)),
                                capture_output=True, text=True, timeout=120, check=False)
        serve = subprocess.run(_hilctl("serve", "--sim", "--port", str(free_port()),
                                       "--data-dir", str(data)),
                               capture_output=True, text=True, timeout=120, check=False)
    finally:
        first.terminate()
        first.communicate(timeout=60)
    needle = f"a service or loop (pid {first.pid}) is already running on it"
    assert second.returncode == 2 and needle in second.stderr, second.stderr
    assert serve.returncode == 2 and needle in serve.stderr, serve.stderr
    assert "Traceback" not in second.stderr + serve.stderr


def test_two_services_started_together_on_one_data_directory_one_is_refused(tmp_path):
    """The lock is taken before anything starts: the loser exits 2 with one message, starts no
    loop (nor restarts one for ever) and cannot report the winner's loop as its own."""
    data = tmp_path / "data"
    servers = [Server(data, sim=True), Server(data, sim=True)]
    outcomes: dict[int, BaseException | None] = {}

    def start(i: int) -> None:
        try:
            servers[i].start()
            outcomes[i] = None
        except RuntimeError as exc:  # it did not start
            outcomes[i] = exc

    threads = [threading.Thread(target=start, args=(i,)) for i in range(2)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    try:
        assert sorted(outcomes[i] is None for i in range(2)) == [False, True], outcomes
        winner, loser = sorted(servers, key=lambda s: outcomes[servers.index(s)] is not None)
        stderr = "".join(loser.stderr)
        assert loser.process.returncode == 2, stderr
        assert f"--data-dir {data}: a service or loop (pid {winner.process.pid}) is already " \
               f"running on it" in stderr
        assert "Traceback" not in stderr and "loop_restarting" not in stderr
        with winner.client() as c:
            status = c.get("/status").json()
        assert status["loop"]["state"] == "up"
        assert status["loop"]["pid"] in descendants(winner.process.pid)
    finally:
        for server in servers:
            server.stop()


def test_sigkill_of_the_service_leaves_no_process_and_a_complete_trial_file(tmp_path):
    data = tmp_path / "data"
    server = Server(data, sim=True, env={"HILCTL_START_TRIAL_S": "60"}).start()
    try:
        wait_until(lambda: _ticking(data / "loop.sock", 1000), "the trial's 1000th tick")
        children = descendants(server.process.pid)
        for name in (" loop ", " rig-sim ", "hilctl.recording.recorder"):
            assert any(name in c for c in children.values()), (name, children)
        server.process.kill()
        server.process.wait()
        wait_until_gone(children, "the service's children to end")
    finally:
        server.stop()
        for pid in filter(alive, descendants(server.process.pid)):
            os.kill(pid, signal.SIGKILL)
    trials = list(data.rglob("*.mcap"))
    assert len(trials) == 1 and is_complete(trials[0])
    log = read_trial_log(trials[0])
    assert log.events[-1]["kind"] == "interrupted"
    assert log.metadata["hilctl.summary"]["status"] == "interrupted"


@pytest.mark.parametrize(("out", "needle"), [
    ("{tmp}/no/such/dir/trial.mcap", "No such file or directory"),
    ("{tmp}", "Is a directory"),
])
def test_a_recorder_that_cannot_start_says_why_at_once(tmp_path, out, needle):
    with TickRing.create(capacity=64) as ring, pytest.raises(RecorderStartError) as refused:
        start_recorder_process(ring.name, out.format(tmp=tmp_path), {"hilctl.test": {}})
    assert needle in str(refused.value) and "within" not in str(refused.value)


def test_ctrl_c_at_the_terminal_ends_a_sim_run_cleanly(tmp_path):
    """The terminal sends SIGINT to the whole foreground process group: only the loop may act
    on it (rig-sim closing its pty under the loop was a CanOperationError traceback, exit 1)."""
    out, sock = tmp_path / "ctrl-c.mcap", tmp_path / "loop.sock"
    proc = subprocess.Popen(_hilctl("run", "--rig", "sim", "--duration-s", "60", "--out",
                                    str(out), "--overrun-policy", "skip", "--control-socket",
                                    str(sock), "--sample-timeout-ticks", "4000"),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)  # a foreground group of its own

    def ticking() -> bool:
        assert proc.poll() is None, proc.communicate()
        return _ticking(sock, 1000)

    try:
        wait_until(ticking, "1000 ticks")
        children = descendants(proc.pid)
        os.killpg(proc.pid, signal.SIGINT)
        _, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr and "hilctl run: interrupted" in stderr, stderr
    assert is_complete(out)
    log = read_trial_log(out)
    ticks = log.columns["tick"].tolist()
    assert ticks == list(range(len(ticks))) and len(ticks) >= 1000
    assert log.events[-1]["kind"] == "interrupted"
    assert all(e["kind"] != "recorder_stopped" for e in log.events)
    assert log.metadata["hilctl.summary"]["status"] == "interrupted"
    wait_until_gone(children, "rig-sim and the recorder to end")


@pytest.mark.parametrize("tab", ["closed", "open"])
def test_ctrl_c_on_serve_with_a_telemetry_socket_is_quiet(tmp_path, tab):
    """A browser tab closed its telemetry socket (or still has it open) while no trial runs: the
    socket's handler must not wait on for data that never comes (the shutdown waited out its
    graceful timeout, then cancelled it with chained tracebacks)."""
    from websockets.sync.client import connect

    server = Server(tmp_path / "data").start()
    try:
        with connect(server.url.replace("http", "ws") + "/api/v1/telemetry") as ws:
            assert '"hello"' in ws.recv()
            if tab == "open":
                returncode = server.stop()
        if tab == "closed":
            returncode = server.stop()
    finally:
        server.stop()
    stderr = "".join(server.stderr)
    assert returncode == 0, stderr
    assert "graceful shutdown exceeded" not in stderr and "Traceback" not in stderr, stderr


def test_a_recorder_that_cannot_start_fails_the_trial_not_the_loop(tmp_path):
    sock, data = tmp_path / "loop.sock", tmp_path / "data"
    proc = _start_loop(sock, data)
    try:
        (data / "taken.mcap").mkdir()  # the recorder cannot create its file there
        started = request(sock, {"id": 1, "op": "start_trial", "trial_id": "t1",
                                 "trial": {"duration_s": 1}, "out": str(data / "taken.mcap")})
        assert started["ok"], started

        def ended() -> dict | None:
            return request(sock, {"id": 2, "op": "status"}).get("last_trial")

        wait_until(ended, "the trial's end")
        last = ended()
        assert proc.poll() is None, "the loop lives on"
        assert last["status"] == "failed" and last["ticks"] == 0
        assert last["faults"][0]["reason"] == "recorder"
        assert "Is a directory" in last["faults"][0]["detail"]
    finally:
        proc.terminate()
        proc.communicate(timeout=60)


_ORPHAN_REAPER = """
import ctypes, os, subprocess, sys, time
from hilctl.api.loop_process import reap_orphans
ctypes.CDLL(None).prctl(36, 1, 0, 0, 0)  # PR_SET_CHILD_SUBREAPER: orphans come to us, as to PID 1
kept = subprocess.Popen([sys.executable, "-c", "pass"])
orphan_maker = "import subprocess as s, sys; print(s.Popen([sys.executable, '-c', 'pass']).pid)"
subprocess.run([sys.executable, "-c", orphan_maker], check=True, stdout=open("orphan.pid", "w"))
orphan = int(open("orphan.pid").read())
def zombie(pid):
    return open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[:2] == ["Z", str(os.getpid())]
deadline = time.monotonic() + 60
while not (zombie(orphan) and zombie(kept.pid)):
    assert time.monotonic() < deadline
    time.sleep(0.01)
print(reap_orphans({kept.pid}) == [orphan], os.path.exists(f"/proc/{orphan}"), kept.wait())
"""


def test_as_pid_1_the_service_reaps_orphans_but_not_its_own_children(tmp_path):
    """An orphan handed to the reaping process is collected; a child a Popen waits for is not
    (its Popen still gets its exit status)."""
    result = subprocess.run([sys.executable, "-c", _ORPHAN_REAPER], cwd=tmp_path,
                            capture_output=True, text=True, timeout=120, check=False)
    assert result.stdout.split() == ["True", "False", "0"], result.stderr
