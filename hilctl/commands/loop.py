"""``hilctl loop``: the long-lived loop process (the operator service starts it)."""

from __future__ import annotations

import argparse
from pathlib import Path

from hilctl.commands.run import add_rig_arguments, coupling_from_args, limits_from_args
from hilctl.loop_daemon import run_daemon


def configure(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Own one rig and run trials on command over a Unix socket (newline-"
        "delimited JSON: status, start_trial, set_params, estop, recover, stop_trial, "
        "shutdown).")
    p.add_argument("--socket", required=True, metavar="PATH", help="command socket to create")
    p.add_argument("--data-dir", default="data", metavar="DIR",
                   help="trial files must lie inside it (default ./data)")
    add_rig_arguments(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    return run_daemon(Path(args.socket), Path(args.data_dir), args.rig, coupling_from_args(args),
                      limits_from_args(args), args.seed, args.faults, not args.no_realtime,
                      args.sample_timeout_ticks, lock_phase=not args.no_phase_lock,
                      keep_cpu_awake=args.keep_cpu_awake)
