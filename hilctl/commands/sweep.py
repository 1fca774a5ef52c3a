"""``hilctl sweep``: a grid of offline trials over gain, offset, delay and initial height."""

from __future__ import annotations

import argparse
import json
import os
import sys
from importlib.util import find_spec
from pathlib import Path

from hilctl.commands.simulate import TRIAL_DEFAULTS, parse_overrides
from hilctl.output_paths import output_dir

_ENGINE = "compiled (numba)" if find_spec("numba") else "interpreted (numba not installed)"
_LIST = "LIST"
_LIST_HELP = "values as a,b,c or start:stop:count"


def configure(p: argparse.ArgumentParser) -> None:
    defaults = argparse.Namespace(**TRIAL_DEFAULTS)
    p.description = (
        "Run one offline trial per cell of the gain × offset × delay × initial "
        "height grid, in parallel, and write cells.csv, cells.json, one JSON per "
        "cell (a rerun with the same --out skips finished cells) and contour maps. "
        f"Engine: {_ENGINE}.")
    p.add_argument("--gain", default=str(defaults.gain), metavar=_LIST,
                   help=f"normalised gains: {_LIST_HELP} (default %(default)s)")
    p.add_argument("--offset", default=str(defaults.offset), metavar=_LIST,
                   help=f"stimulation offsets: {_LIST_HELP} (default %(default)s)")
    p.add_argument("--delay-ms", default=str(defaults.delay_ms), metavar=_LIST,
                   help=f"reflex delays, multiples of 0.5 ms: {_LIST_HELP} (default %(default)s)")
    p.add_argument("--initial-height-m", default=str(defaults.initial_height_m), metavar=_LIST,
                   help=f"drop heights: {_LIST_HELP} (default %(default)s)")
    p.add_argument("--duration-s", type=float, default=defaults.duration_s, metavar="S",
                   help="length of every trial (default %(default)s)")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="override any other model parameter for every cell (repeatable)")
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1, metavar="N",
                   help="local worker processes (default: the CPU count, %(default)s)")
    p.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                   help="run the cells on this Dask cluster instead (needs the dask extra)")
    # the default is hilctl.offline.sweep.DEFAULT_WORKER_TIMEOUT_S, not imported here (numba)
    p.add_argument("--worker-timeout-s", type=float, default=60.0, metavar="S",
                   help="with --scheduler: give up once the cluster has had no worker for this "
                        "long (default %(default)g)")
    p.add_argument("--out", type=output_dir, required=True, metavar="DIR", help="results directory")
    p.add_argument("--no-plots", action="store_true", help="skip the contour and curve PNGs")
    p.add_argument("--json", action="store_true",
                   help='print {"cells": [...], "wall_s": ...} as one JSON object')
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from hilctl.errors import UserError
    from hilctl.json_values import json_safe
    from hilctl.offline.sweep import SweepSpec, parse_values, run_sweep

    overrides = parse_overrides(args.set)
    swept = {"gain", "offset", "delay_ms"} & set(overrides)
    if swept:
        raise UserError(f"--set {', '.join(sorted(swept))}: swept by its own flag; "
                        "use --gain/--offset/--delay-ms")
    axes = {"gain": parse_values("--gain", args.gain),
            "offset": parse_values("--offset", args.offset),
            "delay_ms": parse_values("--delay-ms", args.delay_ms),
            "initial_height_m": parse_values("--initial-height-m", args.initial_height_m)}
    spec = SweepSpec(axes, args.duration_s, overrides)
    result = run_sweep(spec, args.out, jobs=args.jobs, scheduler=args.scheduler,
                       worker_timeout_s=args.worker_timeout_s)
    if result.skipped:
        print(f"hilctl sweep: resumed: {result.skipped} of {len(result.rows)} cells were "
              f"already in {args.out} and were skipped", file=sys.stderr)
    figures = [] if args.no_plots else _write_figures(Path(args.out), result.rows, spec)
    if args.json:
        print(json.dumps(json_safe({"cells": result.rows, "wall_s": result.wall_s})))
    else:
        ran = len(result.rows) - result.skipped
        print(f"{len(result.rows)} cells ({ran} run, {result.skipped} skipped) in "
              f"{result.wall_s:.2f} s; wrote {Path(args.out) / 'cells.csv'}, cells.json"
              + (f" and {len(figures)} figures" if figures else ""))
    return 0


def _write_figures(out: Path, rows: list[dict], spec) -> list[Path]:
    from hilctl.analysis import plots
    from hilctl.offline.sweep import sweep_figures

    return [plots.save(fig, out / name) for name, fig in sweep_figures(rows, spec)]
