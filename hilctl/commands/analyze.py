"""``hilctl analyze``: score a trial log (offline or real-time) as ``hilctl simulate`` does."""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Collection
from pathlib import Path

from hilctl.analysis.scoring import SCORED_COLUMNS, TrialAnalysis, analyze_file
from hilctl.errors import UserError
from hilctl.json_values import json_safe
from hilctl.output_paths import output_dir
from hilctl.recording.trial_log import TrialLog
from hilctl.runtime.hop_trend import trend_words


def configure(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Read a trial's MCAP file and print the model's metrics "
        "(docs/design/model.md §9: the keys of `hilctl simulate --json`), a "
        "per-hop table, the return map (apex n+1 "
        "against apex n: fixed point and slope, |slope| < 1 is locally stable) "
        "and, for real-time logs, a timing summary.")
    p.add_argument("trial", metavar="TRIAL.mcap")
    p.add_argument("--json", action="store_true", help="print everything as one JSON object")
    p.add_argument("--plots", type=output_dir, metavar="DIR",
                   help="write the trial's figures (PNG) to DIR")
    p.set_defaults(run=run)


def load(path: str, columns: Collection[str] | None = None) -> tuple[TrialLog, TrialAnalysis]:
    """The log (its tick ``columns``, all when None) and its analysis; unreadable files become
    one clear error."""
    try:
        return analyze_file(path, columns)
    except (OSError, ValueError, KeyError) as exc:
        raise UserError(f"TRIAL {path!r}: cannot be analysed: {exc}") from None


def run(args: argparse.Namespace) -> int:
    start = time.perf_counter()
    log, a = load(args.trial, None if args.plots else SCORED_COLUMNS)  # figures plot them all
    wall_s = time.perf_counter() - start
    written = []
    if args.plots:
        # imported here, not at the top: matplotlib would slow every `hilctl` start
        from hilctl.analysis import plots
        from hilctl.analysis.report import trial_figures

        out = Path(args.plots)
        out.mkdir(parents=True, exist_ok=True)
        written = [str(plots.save(fig, out / f"{name}.png"))
                   for name, fig in trial_figures(log, a).items()]
    if args.json:
        print(json.dumps(json_safe({**a.summary(), "wall_s": wall_s, "plots": written})))
    else:
        print(human_summary(a, args.trial, wall_s))
        if written:
            print(f"wrote {len(written)} figures to {args.plots}")
    return 0


def human_summary(a: TrialAnalysis, path: str, wall_s: float) -> str:
    m, p, rm = a.metrics, a.params, a.return_map
    complete = sum(1 for h in a.hops if h["complete"])
    incomplete = len(a.hops) - complete
    lines = [
        f"{path}: gain {p.gain:g}, offset {p.offset:g}, delay {p.delay_ms:g} ms, from "
        f"{a.initial_height_m:g} m; {m['ticks']} ticks, {complete} hops"
        + (f" and {incomplete} incomplete" if incomplete else "")
        + (" — COLLAPSED" if m["collapsed"] else ""),
        f"  steady apex     {m['steady_apex_m'] * 1e3:8.1f} mm above landing "
        f"(spread {m['apex_spread_m'] * 1e3:.1f} mm, cycle {m['cycle'] or 'irregular'})",
        f"  hop frequency   {m['hop_frequency_hz']:8.3f} Hz; leg stiffness "
        f"{m['leg_stiffness_n_per_m']:.4f} N/m; max compression {m['max_compression'] * 100:.1f} %",
        f"  return map      slope {rm['slope']:.3f}, fixed point {rm['fixed_point_m'] * 1e3:.1f} mm"
        f" over {rm['pairs']} pairs"
        + ("" if rm["stable"] is None else " — locally " + ("stable" if rm["stable"]
                                                             else "unstable")),
        "",
        "   hop   apex mm  flight s  contact s  peak F N  peak stim",
    ]
    lines += [f"  {h['hop']:4d} {h['apex_m'] * 1e3:9.1f} {h['flight_time_s']:9.4f} "
              f"{h['contact_time_s']:10.4f} {h['peak_force_n']:9.4f} {h['peak_stim']:10.3f}"
              + ("" if h["complete"] else "  (incomplete)") for h in a.hops]
    if a.timing:
        lines.append("")
        for name in ("lateness_us", "tet_us"):
            if name in a.timing:
                t = a.timing[name]
                lines.append(f"  {name:12s} p50 {t['p50']:.1f}  p99 {t['p99']:.1f}  "
                             f"p99.9 {t['p999']:.1f}  max {t['max']:.1f}")
        lines.append(f"  overruns     {a.timing['ticks_over_budget']} ticks over budget, "
                     f"{a.timing['overrun_events']} overrun events")
        if a.timing["one_period_share"] is not None:
            lines.append(f"  round trip   {a.timing['one_period_share']:.1%} of samples saw the "
                         f"previous tick's setpoint")
    if a.hop_trend is not None:
        lines.append(f"  hops         {trend_words(a.hop_trend)}")
    lines += [f"  fault        at tick {f['tick']}: {f['text']}" for f in a.faults]
    if a.note is not None:
        lines.append(f"  note: {a.note}")
    lines.append(f"  read and analysed in {wall_s:.2f} s")
    return "\n".join(lines)
