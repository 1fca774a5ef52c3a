"""One self-contained HTML report of a trial or a run of trials: tables and inlined PNG figures.

A report is a single file (figures base64-inlined, no scripts, no external styles) so that it
can be mailed, archived next to the data, or opened on a machine without hilctl.
"""

from __future__ import annotations

import base64
import html
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from matplotlib.figure import Figure

from hilctl import __version__
from hilctl.analysis import plots
from hilctl.analysis.scoring import TrialAnalysis, analyze_file
from hilctl.recording.trial_log import TrialLog

STYLE = """
body { font-family: sans-serif; margin: 2em; max-width: 75em; color: #222; }
table { border-collapse: collapse; margin: 0.5em 0 1.5em; font-size: 0.9em; }
th, td { border: 1px solid #ccc; padding: 0.2em 0.6em; text-align: right; }
th { background: #eee; } td.l, th.l { text-align: left; }
img { max-width: 100%; height: auto; margin: 0.3em; }
.figs { display: flex; flex-wrap: wrap; align-items: flex-start; }
.note { color: #a33; }
"""
_METRIC_ROWS = (
    ("steady apex above landing (mm)", "steady_apex_m", 1e3),
    ("apex spread, last 5 (mm)", "apex_spread_m", 1e3),
    ("cycle (0 = irregular)", "cycle", None),
    ("hop frequency (Hz)", "hop_frequency_hz", 1.0),
    ("leg stiffness (N/m)", "leg_stiffness_n_per_m", 1.0),
    ("max compression (%)", "max_compression", 100.0),
    ("collapsed", "collapsed", None),
    ("ticks", "ticks", None),
)


@dataclass(frozen=True)
class ReportedTrial:
    path: Path
    log: TrialLog
    analysis: TrialAnalysis


def trial_figures(log: TrialLog, a: TrialAnalysis) -> dict[str, Figure]:
    """One trial's figures, by file stem, in the order a report shows them."""
    cols, p = log.columns, a.params
    apexes = [hop["apex_m"] for hop in a.hops if not math.isnan(hop["apex_m"])]
    return {
        "com": plots.com_figure(cols, p),
        "length": plots.length_figure(
            cols, p, vcm_zero_m=log.metadata.get("hilctl.rig", {}).get("vcm_zero_m")),
        "stim_force": plots.stim_force_figure(cols, p),
        "work_loop": plots.work_loop_figure(cols, p),
        "return_map": plots.return_map_figure(a.metrics["apex_heights_m"], a.return_map),
        "convergence": plots.convergence_figure([(f"from {a.initial_height_m:g} m", apexes)]),
    }


def load_trials(paths: Iterable[Path]) -> tuple[list[ReportedTrial], list[tuple[Path, str]]]:
    """The files that are hopping trials, and (file, reason) for those that are not."""
    trials, skipped = [], []
    for path in paths:
        try:
            log, analysis = analyze_file(path)
        except (OSError, ValueError, KeyError) as exc:
            skipped.append((path, str(exc)))
            continue
        trials.append(ReportedTrial(path, log, analysis))
    return trials, skipped


def build_report(title: str, trials: Sequence[ReportedTrial],
                 skipped: Sequence[tuple[Path, str]] = ()) -> str:
    parts = [f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{escape(title)}</title>"
             f"<style>{STYLE}</style></head><body><h1>{escape(title)}</h1>"
             f"<p>hilctl {__version__}: {len(trials)} trial(s).</p>"]
    if len(trials) > 1:
        parts.append("<h2>Run summary</h2>" + _summary_table(trials))
        runs = [(f"{t.path.stem} (from {t.analysis.initial_height_m:g} m)", _apexes(t.analysis))
                for t in trials]
        parts.append(png_img(plots.convergence_figure(runs)))
    for path, reason in skipped:
        parts.append(f"<p class='note'>{escape(path.name)}: not reported ({escape(reason)})</p>")
    for t in trials:
        parts.append(_trial_section(t))
    parts.append("</body></html>")
    return "\n".join(parts)


def _trial_section(t: ReportedTrial) -> str:
    a, p = t.analysis, t.analysis.params
    meta = t.log.metadata.get("hilctl.trial", {})
    params = [("gain G_n", p.gain), ("offset", p.offset), ("delay (ms)", p.delay_ms),
              ("extended flight (s)", p.t_ext_s), ("flight muscle", p.flight_muscle.value),
              ("initial height (m)", a.initial_height_m),
              ("duration (s)", meta.get("duration_s", "")), ("mode", meta.get("mode", ""))]
    metrics = [(label, _scaled(a.metrics[key], scale)) for label, key, scale in _METRIC_ROWS]
    metrics += [(f"work loop {k}", v) for k, v in a.metrics["work_loop"].items()]
    rm = a.return_map
    ret = [("pairs fitted", rm["pairs"]), ("slope", rm["slope"]),
           ("fixed point (mm)", _scaled(rm["fixed_point_m"], 1e3)),
           ("locally stable (|slope| < 1)", "—" if rm["stable"] is None else rm["stable"])]
    parts = [f"<h2>{escape(t.path.name)}</h2>"]
    if a.note is not None:  # scored, but not the whole trial: said where the reader looks
        parts.append(f"<p class='note'>Not the whole trial: {escape(a.note)}.</p>")
    parts.append("<div class='figs'>")
    parts += [png_img(fig) for fig in trial_figures(t.log, a).values()]
    parts.append("</div><h3>Parameters</h3>" + kv_table(params))
    parts.append("<h3>Metrics (docs/design/model.md §9)</h3>" + kv_table(metrics))
    parts.append("<h3>Return map</h3>" + kv_table(ret))
    if a.timing:
        parts.append("<h3>Timing</h3>" + _timing_table(a.timing))
    parts.append("<h3>Hops</h3>" + _hop_table(a.hops))
    return "\n".join(parts)


def _summary_table(trials: Sequence[ReportedTrial]) -> str:
    head = ("file", "gain", "offset", "delay ms", "from m", "steady apex mm", "hop Hz",
            "return slope", "collapsed")
    rows = []
    for t in trials:
        a = t.analysis
        rows.append((t.path.name, a.params.gain, a.params.offset, a.params.delay_ms,
                     a.initial_height_m, _scaled(a.metrics["steady_apex_m"], 1e3),
                     a.metrics["hop_frequency_hz"], a.return_map["slope"],
                     a.metrics["collapsed"]))
    return html_table(head, rows)


def _hop_table(hops: Sequence[dict]) -> str:
    head = ("hop", "apex mm", "flight s", "contact s", "peak force N", "peak stim", "complete")
    rows = [(h["hop"], _scaled(h["apex_m"], 1e3), h["flight_time_s"], h["contact_time_s"],
             h["peak_force_n"], h["peak_stim"], h["complete"]) for h in hops]
    return html_table(head, rows)


def _timing_table(timing: dict) -> str:
    head = ("", "p50", "p99", "p99.9", "max")
    rows = [(name, *(timing[name][k] for k in ("p50", "p99", "p999", "max")))
            for name in ("lateness_us", "tet_us") if name in timing]
    note = (f"<p>{timing['ticks_over_budget']} ticks over budget, "
            f"{timing['overrun_events']} overrun events.</p>")
    return html_table(head, rows) + note


def _apexes(a: TrialAnalysis) -> list[float]:
    return [h["apex_m"] for h in a.hops if not math.isnan(h["apex_m"])]


def _scaled(value, scale: float | None):
    return value * scale if scale is not None and isinstance(value, float) else value


def kv_table(pairs: Sequence[tuple[str, object]]) -> str:
    body = "".join(f"<tr><td class='l'>{escape(k)}</td><td>{_cell(v)}</td></tr>" for k, v in pairs)
    return f"<table>{body}</table>"


def html_table(head: Sequence[str], rows: Iterable[Sequence]) -> str:
    th = "".join(f"<th>{escape(h)}</th>" for h in head)
    body = "".join("<tr>" + "".join(f"<td>{_cell(v)}</td>" for v in r) + "</tr>" for r in rows)
    return f"<table><tr>{th}</tr>{body}</table>"


def _cell(value) -> str:
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return "—" if not math.isfinite(value) else f"{value:.6g}"
    return escape(str(value))


def png_img(fig: Figure) -> str:
    data = base64.b64encode(plots.png_bytes(fig)).decode("ascii")
    return f"<img alt='figure' src='data:image/png;base64,{data}'>"


def escape(text: str) -> str:
    return html.escape(text, quote=True)
