"""``hilctl recover``: make a trial file left by a killed recorder readable and indexed again."""

from __future__ import annotations

import argparse
from pathlib import Path

from hilctl.errors import UserError
from hilctl.output_paths import trial_file
from hilctl.recording.recovery import recover_trial_log


def configure(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Rebuild a trial MCAP that a killed recorder left without its summary and "
        "index: keeps every complete chunk (all but the last fraction of a second). "
        "In place by default, keeping the original as TRIAL.mcap.bak; a complete "
        "file is left alone.")
    p.add_argument("path", metavar="TRIAL.mcap")
    p.add_argument("--out", type=trial_file, metavar="FIXED.mcap",
                   help="write the rebuilt file here and leave TRIAL.mcap untouched")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    try:
        report = recover_trial_log(Path(args.path), args.out)
    except ValueError as exc:
        raise UserError(str(exc)) from exc
    print(report.describe())
    return 0
