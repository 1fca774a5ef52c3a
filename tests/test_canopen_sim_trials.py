"""Trials on the simulated CANopen rig through ``hilctl run``, as on today's rig (issue 22, items
5 and 6): rig-sim ``--protocol canopen`` over a pseudo-terminal in real time, and the lock-step
rig, where the main job's trial must hop as on hilctl's own frames and replay exactly."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hilctl.analysis.replay import replay
from hilctl.analysis.scoring import analyze_file
from hilctl.recording.trial_log import read_trial_log


def _run(out: Path, *args: str) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "hilctl.cli", "run", "--out", str(out),
                             "--json", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


def _summary(proc: subprocess.Popen[str]) -> dict:
    """The ``--json`` summary of a trial that must have ended ``done`` (its faults shown if not)."""
    stdout, stderr = proc.communicate(timeout=600)
    summary = json.loads(stdout) if stdout.strip() else {}
    assert (proc.returncode, summary.get("status")) == (0, "done"), (summary.get("faults"),
                                                                     stderr[-2000:])
    return summary


def _replays_exactly(out: Path, ticks: int) -> None:
    report = replay(out)
    assert (report.ticks, report.mismatched_ticks, report.first_mismatch_tick) == (ticks, 0, None)
    cli = subprocess.run([sys.executable, "-m", "hilctl.cli", "replay", str(out), "--verify",
                          "--json"], capture_output=True, text=True, timeout=120, check=False)
    assert cli.returncode == 0 and json.loads(cli.stdout)["mismatched_ticks"] == 0


def test_rig_sim_speaks_canopen_over_a_pty_through_a_trial_to_done(tmp_path):
    """``hilctl run --rig sim --protocol canopen``: rig-sim's CiA 402 drive and CiA 401 module
    on its SLCAN link alone (no stimulator port), brought up by the master, hopping; the file
    replays exactly. (The sensor budget is raised as the other rig-sim trials' are: a loaded
    machine's stalls must not end a test about the protocol.)"""
    out = tmp_path / "canopen-sim.mcap"
    summary = _summary(_run(out, "--rig", "sim", "--protocol", "canopen", "--duration-s", "3",
                            "--overrun-policy", "skip", "--sample-timeout-ticks", "1000"))
    assert summary["ticks"] == 6000
    log = read_trial_log(out)
    rig = log.metadata["hilctl.rig"]
    assert (rig["kind"], rig["protocol"], rig["rig"]["kind"]) == ("sim", "canopen", "canopen")
    assert rig["can"]["interface"] == "slcan" and rig["canopen"]["tpdo_timeout_ticks"] == 1000
    assert log.columns["pulse"].sum() > 0, "the trigger reached the stimulator"
    assert np.ptp(log.columns["encoder_um"]) > 500.0, "the drive moved the muscle"
    assert log.columns["lag_ticks"].min() >= 0
    _replays_exactly(out, 6000)


def test_the_main_jobs_trial_hops_on_canopen_as_on_todays_rig_and_replays_exactly(tmp_path):
    """The main job's trial (the default parameters, 15 s) on the lock-step rig of each protocol,
    the same preparation and seed: the steady apex within 2 % (measured 439.2 and 439.3 mm), and
    the CANopen trial's file replays exactly."""
    outs = {protocol: tmp_path / f"{protocol}.mcap" for protocol in ("hilrig", "canopen")}
    procs = {protocol: _run(out, "--rig", "lockstep", "--protocol", protocol, "--seed", "0",
                            "--duration-s", "15") for protocol, out in outs.items()}
    apex_m = {}
    for protocol, proc in procs.items():
        assert _summary(proc)["ticks"] == 30_000
        metrics = analyze_file(outs[protocol])[1].metrics
        assert metrics["cycle"] == 1, f"{protocol}: a steady period-1 hop"
        apex_m[protocol] = metrics["steady_apex_m"]
    assert apex_m["canopen"] == pytest.approx(apex_m["hilrig"], rel=0.02)
    _replays_exactly(outs["canopen"], 30_000)


def test_the_lockstep_canopen_rig_gives_the_same_trial_for_the_same_seed(tmp_path):
    """Bit-exact determinism: two lock-step CANopen trials of one seed log the same ticks and
    events, and another seed (another preparation, other noise) does not."""
    outs = [tmp_path / f"{name}.mcap" for name in ("a", "b", "other")]
    seeds = ("7", "7", "8")
    procs = [_run(out, "--rig", "lockstep", "--protocol", "canopen", "--seed", seed,
                  "--duration-s", "1") for out, seed in zip(outs, seeds, strict=True)]
    for proc in procs:
        _summary(proc)
    a, b, other = (read_trial_log(out) for out in outs)
    assert a.columns.keys() == b.columns.keys()
    for name, column in a.columns.items():
        assert np.array_equal(column, b.columns[name], equal_nan=True), name
    assert a.events == b.events
    assert not np.array_equal(a.columns["force_raw_counts"], other.columns["force_raw_counts"])
