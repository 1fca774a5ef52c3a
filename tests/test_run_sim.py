"""``hilctl run`` on the simulated rig over pseudo-terminals: replay, live commands, crashes."""

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from loop_helpers import stance_alternation_n
from proc_helpers import descendants, names_a_lost_link

from hilctl.analysis.replay import replay, replay_log
from hilctl.api.loop_process import group_members
from hilctl.drivers.interfaces import Fault
from hilctl.recording.recovery import is_complete, recover_trial_log
from hilctl.recording.trial_log import read_trial_log
from hilctl.runtime.command_socket import request

RUN_KEYS = {"ticks", "overruns", "lateness_us", "tet_us", "ring_drops", "faults", "out"}


def _hilctl(*args: str) -> list[str]:
    return [sys.executable, "-m", "hilctl.cli", *args]


def _start_live_run(out, sock, duration_s: int, *extra: str) -> subprocess.Popen:
    """``hilctl run --rig sim`` with its control socket, in a session of its own (so that a test
    can signal, or clean up, the loop and the rig-sim it starts)."""
    return subprocess.Popen(_hilctl("run", "--rig", "sim", "--duration-s", str(duration_s),
                                    "--out", str(out), "--overrun-policy", "skip",
                                    "--control-socket", str(sock), "--sample-timeout-ticks",
                                    "4000", *extra),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)


@contextlib.contextmanager
def _live_run(out, sock, duration_s: int, *extra: str) -> Iterator[subprocess.Popen]:
    """:func:`_start_live_run`, and whatever the test does, its session killed if still there."""
    proc = _start_live_run(out, sock, duration_s, *extra)
    try:
        yield proc
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def _wait_for_ticks(sock, proc, ticks: int) -> dict:
    """Ask the loop for its status until it has run ``ticks`` ticks (each answer takes a tick)."""
    while True:
        assert proc.poll() is None, proc.communicate()
        try:
            status = request(sock, {"id": 0, "op": "status"})
        except (FileNotFoundError, ConnectionRefusedError):
            continue
        if status["state"] == "active" and status["tick"] >= ticks:
            return status


def _done_summary(result: subprocess.CompletedProcess) -> dict:
    """The ``--json`` summary of a trial that must have ended ``done``. A failure shows the
    faults first: the summary opens with its timing, and pytest cuts a long message short."""
    try:
        summary = json.loads(result.stdout)
    except json.JSONDecodeError:
        summary = {}
    assert result.returncode == 0, (summary.get("faults"), summary.get("status"),
                                    result.stderr[-2000:])
    return summary


def test_five_second_trial_logs_10000_contiguous_ticks_and_replays_exactly(tmp_path):
    out = tmp_path / "trial.mcap"
    # this test is about logging and replay: a loaded machine's stalls must not end it early
    result = subprocess.run(_hilctl("run", "--rig", "sim", "--duration-s", "5", "--out", str(out),
                                    "--overrun-policy", "skip", "--sample-timeout-ticks", "4000",
                                    "--json"),
                            capture_output=True, text=True, timeout=120, check=False)
    summary = _done_summary(result)
    assert set(summary) >= RUN_KEYS and summary["ticks"] == 10_000
    assert set(summary["lateness_us"]) == {"p50", "p99", "p999", "max"}
    log = read_trial_log(out)
    assert log.columns["tick"].tolist() == list(range(10_000))
    assert log.columns["pulse"].sum() > 0, "the reflex stimulated the muscle"
    assert np.ptp(log.columns["encoder_um"]) > 500.0, "the VCM moved the muscle"
    assert {"hilctl.loop", "hilctl.rig", "hilctl.params"} <= set(log.metadata)
    assert log.metadata["hilctl.loop"]["params_hash"]
    # the tick's phase was locked onto rig-sim's clock before the trial, and the round trip of
    # every sample is logged (how prompt it is depends on the machine: not asserted)
    lock = next(e["detail"] for e in log.events if e["kind"] == "phase_lock")
    assert len(lock["prompt_pct"]) == 10 and 0.0 <= lock["shift_us"] < 500.0
    assert log.columns["lag_ticks"].min() >= 0
    report = replay(out)
    assert (report.ticks, report.mismatched_ticks, report.first_mismatch_tick) == (10_000, 0, None)
    cli = subprocess.run(_hilctl("replay", str(out), "--verify", "--json"), capture_output=True,
                         text=True, timeout=60, check=False)
    assert cli.returncode == 0 and json.loads(cli.stdout)["mismatched_ticks"] == 0

    # replay can fail: one changed force sample in stance changes the leg from then on
    k = int(np.flatnonzero(log.columns["phase"][4000:] == 1)[0]) + 4000
    log.columns["force_n"][k] += 1e-3
    tampered = replay_log(log)
    assert tampered.first_mismatch_tick == k and tampered.mismatched_ticks > 0  # l_cmd = l(y_k+1)


def test_the_thesis_split_with_the_implicit_coupling_over_ptys(tmp_path):
    """The virtual tendon on rig-sim over pseudo-terminals: no Nyquist oscillation (0.13 N of
    1 kHz in stance unremedied, 0.016 N with the implicit coupling, measured), and the trial
    replays exactly: the implicit coupling reads the logged encoder position too, and the
    stimulation map (the rate code's here) comes back from the log."""
    out = tmp_path / "split.mcap"
    result = subprocess.run(_hilctl("run", "--rig", "sim", "--duration-s", "4", "--out", str(out),
                                    "--series-elastic", "virtual", "--virtual-coupling",
                                    "implicit", "--stim-code", "rate", "--overrun-policy", "skip",
                                    "--sample-timeout-ticks", "4000", "--json"),
                            capture_output=True, text=True, timeout=120, check=False)
    _done_summary(result)
    log = read_trial_log(out)
    coupling = log.metadata["hilctl.loop"]["coupling"]
    assert (coupling["virtual_coupling"], coupling["stimulation"]["code"]) == ("implicit", "rate")
    assert log.metadata["hilctl.rig"]["stimulator"]["baudrate"] == 115_200
    alternation = stance_alternation_n(log.columns["phase"], log.columns["force_n"])
    assert alternation.size > 1000 and np.sqrt(np.mean(alternation ** 2)) < 0.06
    report = replay(out)
    assert (report.ticks, report.mismatched_ticks) == (8000, 0)


def _spinners(run_pid: int) -> dict[int, str]:
    """The CPU-awake spinners among the run's descendants: pid → scheduler state."""
    found = {}
    for pid, cmdline in descendants(run_pid).items():
        try:
            if "select.select" in cmdline:
                found[pid] = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:  # it ended while we looked
            continue
    return found


def test_keep_cpu_awake_spins_both_cpus_at_idle_priority_during_the_trial_only(tmp_path):
    out, sock = tmp_path / "awake.mcap", tmp_path / "loop.sock"
    cpus_here = len(os.sched_getaffinity(0))  # before the trial's shield moves this process
    with _live_run(out, sock, 3, "--keep-cpu-awake") as proc:
        _wait_for_ticks(sock, proc, 400)
        spinners = _spinners(proc.pid)
        assert len(spinners) == 2, "one for the loop's CPU, one for rig-sim's"
        assert all(os.sched_getscheduler(pid) == os.SCHED_IDLE for pid in spinners)
        cpus = [os.sched_getaffinity(pid) for pid in spinners]
        assert all(len(c) == 1 for c in cpus), "each pinned to one CPU"
        assert len(set.union(*cpus)) == min(2, cpus_here), "not the same one"
        stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 0, (stdout, stderr)
    assert _spinners(proc.pid) == {}, "no spinner outlives the run"
    guarantees = read_trial_log(out).metadata["hilctl.loop"]["guarantees"]
    assert guarantees["cpu_awake"] is (guarantees["cpu"] is not None)


def test_live_commands_over_the_socket_and_estop(tmp_path):
    out, sock = tmp_path / "live.mcap", tmp_path / "loop.sock"
    proc = _start_live_run(out, sock, 20, "--json", "--gain", "1", "--offset", "0.1")
    try:
        _wait_for_ticks(sock, proc, 1000)
        bad = request(sock, {"id": 1, "op": "set_params", "changes": {"gain": -1}})
        assert bad == {"id": 1, "ok": False,
                       "error": "gain = -1: Input should be greater than or equal to 0; "
                                "allowed [0, 100]"}
        assert request(sock, {"id": 2, "op": "set_params", "changes": {"mass_kg": 1}})[
            "ok"] is False
        assert "unknown op" in request(sock, {"id": 3, "op": "launch"})["error"]
        good = request(sock, {"id": 4, "op": "set_params", "changes": {"offset": 1.0, "gain": 0.0}})
        assert good["ok"] and good["id"] == 4
        changed_at = good["tick"]
        _wait_for_ticks(sock, proc, changed_at + 2000)
        stop = request(sock, {"id": 5, "op": "estop"})
        assert stop["ok"]
        stdout, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    summary = json.loads(stdout)
    assert summary["faults"][0]["reason"] == "estop"
    log = read_trial_log(out)
    assert log.param_changes == [{"tick": changed_at, "changes": {"offset": 1.0, "gain": 0.0},
                                  "source": "live"}]
    cols = log.columns
    last = int(cols["tick"][-1])
    assert last < 40_000 and cols["stim"][-1] == 0.0 and cols["pulse"][-1] == 0
    assert cols["l_cmd_m"][-1] == cols["l_cmd_m"][-2]
    assert [e["tick"] for e in log.events if e["kind"] == "fault"] == [last]
    stance = cols["phase"] == 1
    after = cols["tick"] >= changed_at
    assert np.all(cols["stim"][stance & after & (cols["tick"] < last)] == 1.0)
    # before it the reflex set the stimulation (saturating only at the peak force)
    assert np.mean(cols["stim"][stance & ~after] < 1.0) > 0.5
    assert replay(out).mismatched_ticks == 0


def test_sigkill_of_loop_and_recorder_leaves_a_recoverable_file(tmp_path):
    out, sock = tmp_path / "killed.mcap", tmp_path / "loop.sock"
    proc = _start_live_run(out, sock, 30)
    try:
        status = _wait_for_ticks(sock, proc, 6000)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the loop, its recorder and its rig-sim
        proc.communicate()
    report = recover_trial_log(out)
    assert report.status == "recovered"
    log = read_trial_log(out)
    ticks = log.columns["tick"]
    assert ticks.tolist() == list(range(len(ticks)))
    # how much survives depends on how far behind the recorder was (a loaded machine: seconds);
    # what survives is every tick from the first, without a gap
    assert 0 < len(ticks) <= status["tick"] + 1
    assert replay(out).mismatched_ticks == 0


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_a_signal_mid_trial_makes_the_rig_safe_and_finishes_the_file(tmp_path, signum):
    """docker stop / systemd (SIGTERM) and Ctrl-C (SIGINT) end a trial like its last tick does:
    outputs safe, an ``interrupted`` event, the END record (the recorder did not have to be
    stopped), a complete file with every tick, rig-sim gone."""
    out, sock = tmp_path / "stopped.mcap", tmp_path / "loop.sock"
    with _live_run(out, sock, 60) as proc:
        _wait_for_ticks(sock, proc, 1000)
        proc.send_signal(signum)
        _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 130 and "hilctl run: interrupted" in stderr, stderr
    assert is_complete(out)
    log = read_trial_log(out)
    ticks = log.columns["tick"].tolist()
    assert len(ticks) >= 1000 and ticks == list(range(len(ticks)))
    assert log.events[-1]["kind"] == "interrupted" and log.events[-1]["tick"] == len(ticks)
    assert all(e["kind"] != "recorder_stopped" for e in log.events)
    assert replay(out).mismatched_ticks == 0
    # nothing of the run's session is left (rig-sim, recorder); multiprocessing's resource
    # tracker ends on its own once its pipe closes, so this waits on the condition, guarded
    deadline = time.monotonic() + 60.0
    while group_members(proc.pid) and time.monotonic() < deadline:
        time.sleep(0.01)
    assert group_members(proc.pid) == []


def test_an_adapter_that_vanishes_mid_trial_is_a_fault_and_loses_no_tick(tmp_path):
    """rig-sim SIGKILLed (a USB-CAN adapter unplugged): the pty reads fail with EIO, and the
    loop faults on that tick with the link named, instead of a traceback; every tick up to the
    fault is in a complete file."""
    out, sock = tmp_path / "unplugged.mcap", tmp_path / "loop.sock"
    with _live_run(out, sock, 60, "--json") as proc:
        _wait_for_ticks(sock, proc, 1000)
        rig_sim = [p for p, cmdline in descendants(proc.pid).items() if "rig-sim" in cmdline]
        assert len(rig_sim) == 1
        os.kill(rig_sim[0], signal.SIGKILL)
        stdout, stderr = proc.communicate(timeout=120)
    assert "Traceback" not in stderr, stderr
    result = json.loads(stdout)
    assert result["status"] == "failed" and len(result["faults"]) == 1, result
    fault = result["faults"][0]
    assert fault["reason"] == "sensor" and fault["driver_faults"] & Fault.LINK_DOWN
    assert names_a_lost_link(fault["detail"])
    assert is_complete(out)
    log = read_trial_log(out)
    assert log.columns["tick"].tolist() == list(range(fault["tick"] + 1))
    assert log.events[-1]["kind"] == "fault"


@pytest.mark.parametrize(("args", "needle"), [
    (["--rig", "/no/such/rig.toml"], "no such configuration file"),
    (["--offset", "3"], "offset = 3.0"),
    (["--out", "/no/such/dir/x.mcap"], "its directory '/no/such/dir' does not exist"),
    (["--faults", "explode=1"], "unknown fault"),
    (["--stim-code", "fast"], "invalid choice: 'fast'"),
    (["--calibration", "no-such-run"], "no calibration 'no-such-run'"),
    (["--allowed-overruns", "-1"],
     "allowed_overruns = -1: Input should be greater than or equal to 0; allowed [0, 1e+06]"),
    (["--rig", "{bench}"], "a bench trial needs the calibration of its preparation"),
    (["--set", "dt_s=0.01"], "--set dt_s=0.01: the tick period is fixed per rig (0.5 ms), not a "
                             "parameter; it cannot be overridden"),
])
def test_bad_run_arguments_are_refused_clearly(args, needle, tmp_path):
    bench = tmp_path / "bench.toml"
    bench.write_text('[can]\ninterface = "virtual"\nchannel = "bench"\n'
                     '[stimulator]\nport = "/dev/null"\n')
    args = [a.format(bench=bench) for a in args]
    result = subprocess.run(_hilctl("run", "--duration-s", "1", *args), capture_output=True,
                            text=True, timeout=60, check=False)
    assert result.returncode == 2 and needle in result.stderr and "Traceback" not in result.stderr


@pytest.mark.parametrize("share", [False, True])
def test_other_tasks_leave_the_loops_cpu_for_the_trial_unless_told_to_share(tmp_path, share):
    """This test's own process is one of the other tasks: off the loop's CPU during the trial
    (``tuna --isolate``), back on it after; with ``--share-cpu``, never moved."""
    before = os.sched_getaffinity(0)
    if len(before) < 2:
        pytest.skip("one CPU: there is nowhere to move other tasks to")
    out, sock = tmp_path / "shield.mcap", tmp_path / "loop.sock"
    with _live_run(out, sock, 2, *(["--share-cpu"] if share else [])) as proc:
        status = _wait_for_ticks(sock, proc, 400)
        loop_cpu = status["guarantees"]["cpu"]
        during = os.sched_getaffinity(0)
        stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 0, (stdout, stderr)
    assert loop_cpu is not None, "the loop was not pinned: nothing to shield"
    assert during == (before if share else before - {loop_cpu})
    assert os.sched_getaffinity(0) == before
    log = read_trial_log(out)
    assert log.metadata["hilctl.loop"]["guarantees"]["cpu_shielded"] is not share
    start = next(e["detail"] for e in log.events if e["kind"] == "start")
    if share:
        assert "cpu_shield" not in start
    else:
        assert start["cpu_shield"]["cpu"] == loop_cpu and start["cpu_shield"]["tasks_moved"] >= 1
