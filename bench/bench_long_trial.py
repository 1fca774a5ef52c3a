"""A 10-minute trial (1.2 M ticks) read back: peak RSS of ``hilctl analyze`` and ``hilctl replay
--verify`` (issue 26 item 9: at most 300 MB each).

Makes the trial on the lock-step rig (the real loop, drivers and recorder on a virtual clock)
with the default preparation made not to fatigue, so that it hops the whole 10 minutes (the
default preparation fatigues and ends on ``vcm_range`` after about 140 s), unless ``--trial``
names a file already made. Then runs each command in its own process and reports its peak
resident memory (``ru_maxrss`` of the finished child, ``resource.getrusage(RUSAGE_CHILDREN)``)
and wall time. Prints figures; never fails on them.

    python bench/bench_long_trial.py [--duration-s 600] [--trial FILE] [--keep FILE] [--json]
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from hilctl.children import python_argv
from hilctl.recording.recorder import recording
from hilctl.runtime.manager import LoopRuntime
from hilctl.runtime.rigs import LockstepRing, lockstep_rig
from hilctl.runtime.rt import VirtualClock
from hilctl.runtime.safety import SafetyLimits
from hilctl.virtual_env.hil import CouplingParams
from hilctl.virtual_env.params import ModelParams, Trial
from hilctl.virtual_env.preparation import PreparationParams

#: Issue 26 item 9's bound on each command's peak resident memory.
TARGET_MB = 300
#: The default preparation without its fatigue: what a preparation that holds looks like.
UNTIRING = PreparationParams(fatigue_fast_per_s=0.0, fatigue_slow_per_s=0.0)


def make_trial(path: Path, duration_s: float) -> dict:
    """Record one lock-step trial of ``duration_s`` on the untiring preparation; its summary."""
    coupling = CouplingParams()
    trial = Trial(params=ModelParams(), duration_s=duration_s)
    rig, rig_meta = lockstep_rig(coupling, preparation=UNTIRING)
    runtime = LoopRuntime(rig, coupling, SafetyLimits(), trial.params.dt_s, realtime=False,
                          clock=VirtualClock())
    try:
        runtime.configure()
        with recording(path, runtime.trial_metadata(trial, rig_meta, "lockstep"),
                       trial.params.dt_s) as ring:
            summary = runtime.run_trial(trial, LockstepRing(ring))
    finally:
        runtime.close()
    return summary.as_json(str(path))


def child_peak(argv: list[str]) -> tuple[float, float, str]:
    """(peak RSS in MB, wall s, stdout) of one command run to its end in a child process.

    ``ru_maxrss`` of RUSAGE_CHILDREN is the largest of the waited-for children so far, so each
    command is measured in a fresh intermediate process that runs only it.
    """
    probe = ("import resource, subprocess, sys, time, json; t = time.perf_counter(); "
             "out = subprocess.run(sys.argv[1:], check=True, capture_output=True, text=True); "
             "print(json.dumps([resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024, "
             "time.perf_counter() - t, out.stdout]))")
    out = subprocess.run([sys.executable, "-c", probe, *argv], check=True, capture_output=True,
                         text=True).stdout
    peak_mb, wall_s, stdout = json.loads(out)
    return peak_mb, wall_s, stdout


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration-s", type=float, default=600.0)
    parser.add_argument("--trial", type=Path, help="measure this file instead of making one")
    parser.add_argument("--keep", type=Path, help="make the trial here and keep it")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        res: dict = {"machine": f"{platform.machine()}, Python {platform.python_version()}"}
        path = args.trial
        if path is None:
            path = args.keep or Path(tmp) / "long.mcap"
            start = time.perf_counter()
            summary = make_trial(path, args.duration_s)
            res.update(make_s=time.perf_counter() - start, status=summary["status"],
                       faults=summary["faults"])
        res["file_mb"] = path.stat().st_size / 1e6
        cli = python_argv("hilctl.cli")
        res["analyze_mb"], res["analyze_s"], _ = child_peak([*cli, "analyze", str(path),
                                                             "--json"])
        res["replay_mb"], res["replay_s"], replayed = child_peak(
            [*cli, "replay", str(path), "--verify", "--json"])
        report = json.loads(replayed)
        res["ticks"], res["mismatched_ticks"] = report["ticks"], report["mismatched_ticks"]
        res["baseline_mb"], _, _ = child_peak([sys.executable, "-c", "import hilctl.analysis."
                                               "replay, hilctl.analysis.scoring"])
    if args.json:
        print(json.dumps(res))
        return
    made = (f"made in {res['make_s']:.0f} s, {res['status']}" if "make_s" in res else "given")
    print(f"machine: {res['machine']}; trial: {res['ticks']} ticks, {res['file_mb']:.1f} MB "
          f"MCAP ({made})")
    print(f"  imports alone       peak RSS {res['baseline_mb']:6.1f} MB")
    for name in ("analyze", "replay"):
        peak_mb = res[f"{name}_mb"]
        print(f"  {name:8s} --json    peak RSS {peak_mb:6.1f} MB ({peak_mb / TARGET_MB:.2f}x the "
              f"{TARGET_MB} MB target: {'met' if peak_mb <= TARGET_MB else 'NOT MET'}), "
              f"{res[f'{name}_s']:.1f} s")
    print(f"  replay: {res['mismatched_ticks']} mismatched ticks")


if __name__ == "__main__":
    main()
