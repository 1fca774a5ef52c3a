"""``hilctl bench loop``: the real-time loop's timing on the simulated rig, as figures.

Runs one trial of ``--seconds`` on ``hilctl rig-sim`` and prints lateness and tick execution
time percentiles, overruns and ring drops (the keys of ``hilctl run --json``). Conditions:
``alone`` (no recorder) and ``recorder`` (the recorder process draining the ring into MCAP);
bench/bench_api_load.py adds the operator service under load. Never pass/fail: figures only.
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
from pathlib import Path

from hilctl.commands.run import add_rig_arguments, realtime_options_from_args, run_realtime_trial
from hilctl.commands.simulate import add_trial_arguments, trial_from_args


def configure(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="bench", required=True, metavar="BENCH")
    loop = sub.add_parser("loop", help="loop timing on the simulated rig",
                          description=__doc__.splitlines()[0])
    loop.add_argument("--seconds", type=float, default=60.0, help="trial length (default 60)")
    loop.add_argument("--condition", choices=("alone", "recorder"), default="recorder")
    loop.add_argument("--json", action="store_true")
    add_trial_arguments(loop)
    add_rig_arguments(loop)
    loop.set_defaults(run=run, overrun_policy="skip", control_socket=None)


def run(args: argparse.Namespace) -> int:
    args.duration_s = args.seconds
    trial = trial_from_args(args)
    with tempfile.TemporaryDirectory(prefix="hilctl-bench-") as tmp:
        out = None if args.condition == "alone" else Path(tmp) / "bench.mcap"
        summary = run_realtime_trial(trial, realtime_options_from_args(args), out)
    result = {**summary.as_json(None), "condition": args.condition, "seconds": args.seconds,
              "machine": f"{platform.node()} {platform.machine()} "
                         f"Python {platform.python_version()}"}
    if args.json:
        print(json.dumps(result))
        return 0
    late, tet = result["lateness_us"], result["tet_us"]
    print(f"loop {args.condition}, {args.seconds:g} s, {summary.ticks} ticks "
          f"on {result['machine']}")
    print(f"  lateness µs  p50 {late['p50']:7.1f}  p99 {late['p99']:7.1f}  "
          f"p99.9 {late['p999']:7.1f}  max {late['max']:8.1f}")
    print(f"  TET µs       p50 {tet['p50']:7.1f}  p99 {tet['p99']:7.1f}  max {tet['max']:8.1f}")
    print(f"  overruns {summary.overruns}, ring drops {summary.ring_drops}, "
          f"faults {len(summary.faults)}")
    return 0
