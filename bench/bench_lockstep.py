"""Rehearsal at speed: a 15 s lock-step trial, today's path against the new one, in one run.

Each path runs in a fresh process of its own, the same trial (the default cell, the default
preparation, the real loop with its drivers, codecs and safety check, recorded to nothing):

* ``before`` — python-can's ``virtual`` bus (a deep copy per frame) and the emulator's
  interpreted sub-step (``HILCTL_LOCKSTEP_BUS=virtual HILCTL_RIG_STEP=interpreted``);
* ``after`` — the copy-free in-process bus and the compiled sub-step (the defaults).

Each process first runs a 0.1 s trial (numba's cache loaded, the kernels typed), then the timed
one; it prints the trial's wall and CPU time and × real time, and how long the process took to
be ready. The paths' logged columns are compared bit for bit (the same trial must come out of
both). ``--calibration`` also runs ``hilctl protocol run stimulation_calibration --rig lockstep``
end to end (its rests in model time) and prints its wall and CPU time. Figures only; nothing
passes or fails on time.

    python bench/bench_lockstep.py [--duration-s 15] [--repeat 3] [--calibration]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

PATHS = {"before": {"HILCTL_LOCKSTEP_BUS": "virtual", "HILCTL_RIG_STEP": "interpreted"},
         "after": {"HILCTL_LOCKSTEP_BUS": "lockstep", "HILCTL_RIG_STEP": "compiled"}}


def child(duration_s: float) -> None:
    """One path, in this process: ready time, then the timed trial's figures as JSON."""
    started = time.perf_counter()
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from loop_helpers import run_lockstep_trial

    from hilctl.virtual_env.hil import CouplingParams
    from hilctl.virtual_env.params import Trial

    coupling = CouplingParams()
    run_lockstep_trial(Trial(duration_s=0.1), coupling)  # warm: caches loaded, kernels typed
    ready_s = time.perf_counter() - started
    wall, cpu = time.perf_counter(), time.process_time()
    summary, columns = run_lockstep_trial(Trial(duration_s=duration_s), coupling)
    wall_s, cpu_s = time.perf_counter() - wall, time.process_time() - cpu
    digest = hashlib.sha256()
    for name in sorted(columns):
        if name not in ("wall_ns", "lateness_us", "tet_us"):  # the clock's, not the model's
            digest.update(name.encode() + columns[name].tobytes())
    print(json.dumps({"status": summary.status.value, "ticks": summary.ticks, "wall_s": wall_s,
                      "cpu_s": cpu_s, "ready_s": ready_s, "columns": digest.hexdigest()}))


def run_path(name: str, duration_s: float) -> dict:
    env = {**os.environ, **PATHS[name]}
    out = subprocess.run([sys.executable, __file__, "--child", "--duration-s", repr(duration_s)],
                         capture_output=True, text=True, env=env, check=False)
    if out.returncode != 0:
        sys.exit(f"{name}: failed\n{out.stderr}")
    return json.loads(out.stdout.splitlines()[-1])


def _children_cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def calibration() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        start, cpu = time.perf_counter(), _children_cpu_s()
        out = subprocess.run([sys.executable, "-m", "hilctl.cli", "protocol", "run",
                              "stimulation_calibration", "--rig", "lockstep", "--data-dir", tmp],
                             capture_output=True, text=True, check=False)
        wall_s, cpu_s = time.perf_counter() - start, _children_cpu_s() - cpu
    last = out.stdout.strip().splitlines()[-1] if out.stdout.strip() else out.stderr[-300:]
    print(f"stimulation_calibration --rig lockstep: {wall_s:.1f} s wall, {cpu_s:.1f} s CPU "
          f"(its recorders included) end to end (planned 18 min 09 s, of which 17.5 min "
          f"rests); exit {out.returncode}: {last}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration-s", type=float, default=15.0)
    parser.add_argument("--repeat", type=int, default=3, help="runs of each path, interleaved")
    parser.add_argument("--calibration", action="store_true")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(args.duration_s)
        return
    print(f"{args.duration_s:g} s lock-step trial; load average {os.getloadavg()[0]:.1f}")
    print(f"{'path':<7} {'wall s':>7} {'× real':>7} {'cpu s':>6} {'× real cpu':>10} "
          f"{'ready s':>7}  status")
    results: dict[str, list[dict]] = {name: [] for name in PATHS}
    for _ in range(args.repeat):
        for name in PATHS:
            r = run_path(name, args.duration_s)
            results[name].append(r)
            print(f"{name:<7} {r['wall_s']:>7.2f} {args.duration_s / r['wall_s']:>7.1f} "
                  f"{r['cpu_s']:>6.2f} {args.duration_s / r['cpu_s']:>10.1f} "
                  f"{r['ready_s']:>7.2f}  {r['status']} ({r['ticks']} ticks)", flush=True)
    best = {name: min(r["cpu_s"] for r in rs) for name, rs in results.items()}
    best_wall = {name: min(r["wall_s"] for r in rs) for name, rs in results.items()}
    same = len({r["columns"] for rs in results.values() for r in rs}) == 1
    print(f"best: before {args.duration_s / best_wall['before']:.1f}× real time wall "
          f"({args.duration_s / best['before']:.1f}× CPU), after "
          f"{args.duration_s / best_wall['after']:.1f}× wall "
          f"({args.duration_s / best['after']:.1f}× CPU): "
          f"{best['before'] / best['after']:.1f}× faster in CPU time; "
          f"logged columns {'identical' if same else 'DIFFER'} on both paths")
    if args.calibration:
        calibration()


if __name__ == "__main__":
    main()
