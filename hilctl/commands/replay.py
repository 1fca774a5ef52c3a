"""``hilctl replay TRIAL.mcap --verify``: re-run ``update()`` on the logged inputs, bit for bit."""

from __future__ import annotations

import argparse
import json

from hilctl.analysis.replay import TickBar, replay


def configure(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Re-run the controller tick on a trial's logged force samples and "
        "parameter changes, as fast as the CPU allows, and compare every logged "
        "output bit for bit.")
    p.add_argument("trial", metavar="TRIAL.mcap")
    p.add_argument("--verify", action="store_true",
                   help="exit 1 if any tick differs (the comparison always runs)")
    p.add_argument("--json", action="store_true",
                   help="print ticks, mismatched_ticks, first_mismatch_tick")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    report = replay(args.trial, _progress)
    if args.json:
        print(json.dumps(report.as_json()))
    elif report.mismatched_ticks:
        print(f"{report.mismatched_ticks} of {report.ticks} ticks differ; first at tick "
              f"{report.first_mismatch_tick} ({', '.join(report.first_mismatch_fields)})")
    else:
        print(f"{report.ticks} ticks replayed, all outputs identical")
    if report.note is not None and not args.json:
        print(f"note: {report.note}")
    return 1 if args.verify and report.mismatched_ticks else 0


def _progress(total_ticks: int) -> TickBar:
    from hilctl.commands.progress import terminal_bar

    return terminal_bar(total=total_ticks, unit="tick", unit_scale=True, desc="replay",
                        mininterval=0.5)
