"""``hilctl report``: one self-contained HTML report of a trial file or of a run of trials."""

from __future__ import annotations

import argparse
from pathlib import Path

from hilctl.echo import echo
from hilctl.errors import UserError
from hilctl.input_files import MAX_TRIAL_FILE_BYTES, check_input, input_dir
from hilctl.output_paths import report_file

#: Where ``hilctl protocol run`` keeps run directories: DATA_DIR/protocol_runs/RUN_ID.
_DEFAULT_DATA_DIR = Path("data")
_RUNS_SUBDIR = "protocol_runs"


def configure(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Write one self-contained HTML file (PNG figures inlined) for TARGET: a "
        "trial's .mcap file, a directory of .mcap files (a run: reported together, "
        "with convergence across their initial heights), or the RUN_ID of a "
        "protocol run under DATA_DIR/protocol_runs/.")
    p.add_argument("target", metavar="TRIAL.mcap|DIR|RUN_ID")
    p.add_argument("--out", type=report_file, metavar="REPORT.html",
                   help="output file (default: report.html beside the trial, or in the run "
                        "directory)")
    p.add_argument("--data-dir", type=input_dir, default=str(_DEFAULT_DATA_DIR), metavar="DIR",
                   help="where protocol runs live, as for `hilctl protocol run` "
                        "(default %(default)s)")
    p.set_defaults(run=run)


def resolve(target: str, data_dir: Path) -> tuple[list[Path], Path]:
    """The trial files TARGET names, and the default report path."""
    path = Path(target)
    if not path.exists() and not any(sep in target for sep in "/\\"):
        path = data_dir / _RUNS_SUBDIR / target
    if path.is_dir():
        files = sorted(path.glob("*.mcap"))
        if not files:
            raise UserError(f"TARGET {echo(target)}: {echo(str(path))} holds no .mcap files")
        return files, path / "report.html"
    if path.exists():  # a trial file, or a FIFO or a device refused as such
        check_input(path, "trial file", MAX_TRIAL_FILE_BYTES)
        return [path], path.with_suffix(".html")
    raise UserError(f"TARGET {echo(target)}: neither a file, a directory, nor a run under "
                    f"{data_dir / _RUNS_SUBDIR}")


def run(args: argparse.Namespace) -> int:
    from hilctl.analysis.report import build_report, load_trials  # matplotlib: only when reporting

    files, default_out = resolve(args.target, args.data_dir)
    trials, skipped = load_trials(files)
    if not trials:
        reasons = "; ".join(f"{p.name}: {why}" for p, why in skipped)
        raise UserError(f"TARGET {echo(args.target)}: no readable hilctl trial ({reasons})")
    out = args.out or report_file(str(default_out))
    out.write_text(build_report(f"hilctl report — {args.target}", trials, skipped))
    print(f"wrote {out} ({len(trials)} trial(s)"
          + (f", {len(skipped)} file(s) not reported" if skipped else "") + ")")
    return 0
