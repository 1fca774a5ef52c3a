"""``hilctl workloop``: work and net power per cycle of a work-loop ``.ddf`` trial (workloopR)."""

from __future__ import annotations

import argparse
import json
from typing import Any

from hilctl.analysis.aurora import read_ddf
from hilctl.analysis.workloop import (
    CYCLE_DEFINITIONS,
    analyze_cycles,
    parse_cycle_range,
    select_cycles,
)


def configure(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Split a sinusoidal work-loop trial into position cycles, correct the gear "
        "ratio and compute net work (-∮F dx) and net power per kept cycle, as "
        "rOpenSci's workloopR does (select_cycles + analyze_workloop).")
    p.add_argument("file", metavar="FILE.ddf", help="a work-loop .ddf file")
    p.add_argument("--cycle-def", choices=CYCLE_DEFINITIONS, default="lo",
                   help="cycle boundaries: lo = L0-to-L0, p2p = peak-to-peak, "
                        "t2t = trough-to-trough (default %(default)s)")
    p.add_argument("--keep-cycles", default="4-6", metavar="RANGE",
                   help="cycles to analyse, counted from 1, e.g. 3-5 or 2,4 (default %(default)s)")
    p.add_argument("--gear-ratio", type=float, default=1.0, metavar="GR",
                   help="lever gear ratio: position / GR, force × GR (default %(default)s)")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    keep = parse_cycle_range(args.keep_cycles)
    recording = read_ddf(args.file)
    sine = recording.sine_wave()
    selection = select_cycles(recording.position_mm, recording.sample_rate_hz,
                              sine["frequency_hz"], args.cycle_def, keep)
    cycles = analyze_cycles(recording.time_s, recording.position_mm, recording.force_mn,
                            recording.sample_rate_hz, selection, args.gear_ratio)
    result: dict[str, Any] = {
        "file": str(recording.path),
        "cycle_def": selection.cycle_def,
        "gear_ratio": args.gear_ratio,
        "cycle_frequency_hz": sine["frequency_hz"],
        "total_cycles": selection.total_cycles,
        "cycles": [
            {"cycle": c.cycle, "work_j": c.work_j, "net_power_w": c.net_power_w,
             "n_samples": int(c.time_s.size), "start_s": float(c.time_s[0]),
             "end_s": float(c.time_s[-1])}
            for c in cycles
        ],
    }
    result["mean_work_j"] = sum(c.work_j for c in cycles) / len(cycles)
    result["mean_net_power_w"] = sum(c.net_power_w for c in cycles) / len(cycles)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print(format_table(result))
    return 0


def format_table(result: dict[str, Any]) -> str:
    lines = [f"{result['file']}: {len(result['cycles'])} of {result['total_cycles']} cycles "
             f"({result['cycle_def']}), gear ratio {result['gear_ratio']:g}",
             f"{'cycle':>5}  {'work_mJ':>9}  {'net_power_mW':>12}  {'start_s':>8}  {'end_s':>8}"]
    lines += [f"{c['cycle']:>5}  {c['work_j'] * 1e3:>9.4f}  {c['net_power_w'] * 1e3:>12.4f}  "
              f"{c['start_s']:>8.4f}  {c['end_s']:>8.4f}" for c in result["cycles"]]
    lines.append(f"{'mean':>5}  {result['mean_work_j'] * 1e3:>9.4f}  "
                 f"{result['mean_net_power_w'] * 1e3:>12.4f}")
    return "\n".join(lines)
