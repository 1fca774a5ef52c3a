"""A study's report: the thesis's figures redrawn from the study's own trials, and a verdict on
each of its three hypotheses with the statistic behind it.

The study's trials are grouped by the set they come from and the field that set varies (the
initial height, the gain, the offset). Each figure shows the HIL trials as points, the fitted
prediction (the study's calibration's preparation through the stimulation code, held to the
rig's limits) and the plain model (the first-order software muscle) as curves over the set's
span, and the thesis's own simulated value where it states one (Fig. 4-3: a steady apex of
673.27 mm from every initial height).

The hypotheses, as the thesis states them (sec. 1.3) and as they are judged here:

1. *The leg is spring-like*: the stance work loop is nearly straight and closed — linearity
   R² ≥ :data:`SPRING_R2_MIN` and hysteresis (the loops' area over the work put in) ≤
   :data:`SPRING_HYSTERESIS_MAX`, on the median over the study's trials.
2. *One energy state*: the steady apex does not depend on the initial height — its spread over
   the initial-height set within :data:`ONE_STATE_SPREAD_MAX` of its mean, and every trial's
   return map stable (|slope| < 1).
3. *Height and frequency are modulated by gain and offset*: a least-squares trend of each
   against each, significant at :data:`ALPHA`; where it is not, the trials per point a trend of
   the fitted size would need for significance at that level with 80 % power (the thesis left
   this open "due to the limited number of experimental trials").
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure
from scipy import stats

from hilctl.analysis import plots
from hilctl.analysis.report import (
    STYLE,
    ReportedTrial,
    escape,
    html_table,
    kv_table,
    load_trials,
    png_img,
)
from hilctl.offline.sweep_engine import simulate_fast
from hilctl.offline.trials import run_offline
from hilctl.protocols.plan import PlannedTrial, expand
from hilctl.protocols.runner import JOURNAL, PROTOCOL_COPY, Journal, StepOutcome
from hilctl.protocols.schema import load_protocol
from hilctl.virtual_env.hil import CouplingParams
from hilctl.virtual_env.metrics import trial_metrics
from hilctl.virtual_env.params import Trial
from hilctl.virtual_env.preparation import PreparationParams
from hilctl.virtual_env.stimulation import Calibration, StimulationMap

SPRING_R2_MIN = 0.9
SPRING_HYSTERESIS_MAX = 0.3
ONE_STATE_SPREAD_MAX = 0.05
ALPHA = 0.05
POWER = 0.8
#: Fig. 4-3's steady apex (the thesis's simulation, gain 1 ≡ G_n 4 here, offset 0.01), in m.
THESIS_FIG_4_3_APEX_M = 0.67327
#: Points on each model curve over a set's span.
CURVE_POINTS = 7

_LABELS = {"initial_height_m": ("initial height (m)", "4-3, 4-8"),
           "gain": ("normalised gain G_n", "4-4, 4-10"),
           "offset": ("stimulation offset", "4-5, 4-11")}


@dataclass(frozen=True)
class StudySet:
    """The trials of one set of the study, by the field it varies."""

    field: str
    template: Trial  # the set's first planned trial: the curves vary only ``field`` of it
    values: list[float]  # the set's planned values
    trials: list[tuple[float, ReportedTrial]]  # (value, trial) of those that ran


def _varied(step: PlannedTrial) -> tuple[str, str] | None:
    """(set source, field) of a trial a set step made, from where its fields came."""
    for name, source in step.field_sources.items():
        if ".values." in source:
            return source.split(".values.")[0], name
    return None


def _value(trial: Trial, field: str) -> float:
    return float(trial.initial_height_m if field == "initial_height_m"
                 else getattr(trial.params, field))


def _with(trial: Trial, field: str, value: float) -> Trial:
    if field == "initial_height_m":
        return trial.model_copy(update={"initial_height_m": value})
    return trial.model_copy(update={"params": trial.params.model_copy(update={field: value})})


def study_sets(run_dir: Path) -> tuple[list[StudySet], list[tuple[Path, str]]]:
    """The run's sets, each with its trials that ran (the journal's last completed attempt),
    and the files that could not be read."""
    schedule = expand(load_protocol(run_dir / PROTOCOL_COPY))
    ran: dict[int, Path] = {}
    for record in Journal(run_dir / JOURNAL).records():
        if (record["event"] == "step_completed" and record.get("mcap_path")
                and record.get("status") in (StepOutcome.COMPLETED, StepOutcome.COLLAPSED)):
            ran[int(record["index"])] = Path(record["mcap_path"])
    groups: dict[tuple[str, str], list[PlannedTrial]] = {}
    for step in schedule.steps:
        key = _varied(step) if isinstance(step, PlannedTrial) else None
        if key is not None and isinstance(step, PlannedTrial):
            groups.setdefault(key, []).append(step)
    sets, unreadable = [], []
    for (_, field), steps in groups.items():
        reported, skipped = load_trials(ran[s.index] for s in steps if s.index in ran)
        unreadable += skipped
        by_path = {t.path: t for t in reported}
        trials = [(_value(s.trial, field), by_path[ran[s.index]]) for s in steps
                  if s.index in ran and ran[s.index] in by_path]
        sets.append(StudySet(field, steps[0].trial, [_value(s.trial, field) for s in steps],
                             trials))
    return sets, unreadable


# -- the model curves ------------------------------------------------------------------------------


@dataclass(frozen=True)
class Curve:
    x: list[float]
    apex_m: list[float]
    frequency_hz: list[float]


def _span(values: Sequence[float]) -> list[float]:
    lo, hi = min(values), max(values)
    return [float(v) for v in np.linspace(lo, hi, CURVE_POINTS)] if hi > lo else [lo]


def _nan(value: Any) -> float:
    return float(value) if isinstance(value, int | float) and math.isfinite(value) else math.nan


def prediction_curve(s: StudySet, prediction: tuple[PreparationParams, StimulationMap],
                     coupling: CouplingParams) -> Curve:
    """The fitted prediction over the set's span; a point the rig would stop is left blank."""
    xs, apex, freq = _span(s.values), [], []
    for x in xs:
        result = run_offline(_with(s.template, s.field, x), prediction=prediction,
                             coupling=coupling)
        failed = result.status.value == "failed"
        apex.append(math.nan if failed else _nan(result.metrics["steady_apex_m"]))
        freq.append(math.nan if failed else _nan(result.metrics["hop_frequency_hz"]))
    return Curve(xs, apex, freq)


def plain_curve(s: StudySet) -> Curve:
    """The plain model (the first-order software muscle) over the set's span."""
    xs, apex, freq = _span(s.values), [], []
    for x in xs:
        trial = _with(s.template, s.field, x)
        series = simulate_fast(trial)
        m = trial_metrics(series.columns, trial.params, series.collapsed)
        apex.append(_nan(m["steady_apex_m"]))
        freq.append(_nan(m["hop_frequency_hz"]))
    return Curve(xs, apex, freq)


def set_figure(s: StudySet, predicted: Curve, plain: Curve) -> Figure:
    """Steady apex (and hop frequency, for the gain and offset sets) against the set's field."""
    label, figs = _LABELS.get(s.field, (s.field, ""))
    with_frequency = s.field != "initial_height_m"
    fig = Figure(figsize=(7.0, 3.4 * (2 if with_frequency else 1)))
    axes = fig.subplots(2 if with_frequency else 1, 1, sharex=True, squeeze=False)[:, 0]
    x = [v for v, _ in s.trials]
    hil_apex = [_nan(t.analysis.metrics["steady_apex_m"]) * 1e3 for _, t in s.trials]
    hil_freq = [_nan(t.analysis.metrics["hop_frequency_hz"]) for _, t in s.trials]
    panels = [("steady apex (mm)", hil_apex, "apex_m", 1e3),
              ("hop frequency (Hz)", hil_freq, "frequency_hz", 1.0)][:len(axes)]
    for ax, (ylabel, hil, key, scale) in zip(axes, panels, strict=True):
        ax.plot(x, hil, "o", color="k", label="HIL trials", zorder=3)
        for curve, name, style in ((predicted, "fitted prediction", "-"),
                                   (plain, "plain model", "--")):
            ax.plot(curve.x, np.asarray(getattr(curve, key)) * scale, style, label=name)
        ax.set_ylabel(ylabel)
    if s.field == "initial_height_m":
        axes[0].axhline(THESIS_FIG_4_3_APEX_M * 1e3, color="tab:grey", linestyle=":",
                        label="thesis Fig. 4-3 (673 mm)")
    axes[0].set_title(f"Figs. {figs}: against the {label}")
    axes[0].legend(fontsize="small", loc="best", framealpha=0.8)
    axes[-1].set_xlabel(label)
    fig.tight_layout()
    return fig


# -- the verdicts ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Verdict:
    hypothesis: str
    verdict: str
    statistic: list[tuple[str, object]]


def spring_verdict(trials: Sequence[ReportedTrial]) -> Verdict:
    loops = [t.analysis.metrics["work_loop"] for t in trials]
    r2 = [_nan(w["linearity_r2"]) for w in loops]
    hyst = [_nan(w["hysteresis"]) for w in loops]
    r2_med = float(np.nanmedian(r2)) if any(map(math.isfinite, r2)) else math.nan
    h_med = float(np.nanmedian(hyst)) if any(map(math.isfinite, hyst)) else math.nan
    if not (math.isfinite(r2_med) and math.isfinite(h_med)):
        verdict = "not judged: no trial has a complete stance"
    elif r2_med >= SPRING_R2_MIN and h_med <= SPRING_HYSTERESIS_MAX:
        verdict = "supported: the work loops are straight and nearly closed"
    else:
        verdict = (f"not supported: a spring-like leg needs R² ≥ {SPRING_R2_MIN:g} and "
                   f"hysteresis ≤ {SPRING_HYSTERESIS_MAX:g}")
    return Verdict("1. the leg is spring-like", verdict,
                   [("trials", len(trials)), ("median linearity R²", r2_med),
                    ("median hysteresis", h_med)])


def one_state_verdict(heights: StudySet | None) -> Verdict:
    name = "2. one energy state, whatever the initial height"
    if heights is None or len(heights.trials) < 2:
        return Verdict(name, "not judged: fewer than two initial heights ran", [])
    apex = np.array([_nan(t.analysis.metrics["steady_apex_m"]) for _, t in heights.trials])
    slopes = [_nan(t.analysis.return_map.get("slope")) for _, t in heights.trials]
    if not np.isfinite(apex).all() or not apex.mean() > 0.0:
        return Verdict(name, "not supported: a trial has no steady apex",
                       [("steady apex (mm)", ", ".join(f"{a * 1e3:.1f}" for a in apex))])
    spread = float((apex.max() - apex.min()) / apex.mean())
    fitted = [s for s in slopes if math.isfinite(s)]
    stable = all(abs(s) < 1.0 for s in fitted)
    ok = spread <= ONE_STATE_SPREAD_MAX and stable
    if not fitted:
        maps = "; no return map could be fitted (too few hops), so the spread alone decides"
    elif len(fitted) < len(slopes):
        maps = (f"; the {len(fitted)} return maps fitted are "
                + ("stable" if stable else "not all stable (|slope| < 1 needed)"))
    else:
        maps = "; return maps " + ("all stable" if stable
                                   else "not all stable (|slope| < 1 needed)")
    verdict = ("supported" if ok else "not supported") + (
        f": the steady apex spreads {spread:.1%} of its mean over {len(apex)} initial heights"
        f" (≤ {ONE_STATE_SPREAD_MAX:.0%} needed){maps}")
    return Verdict(name, verdict, [
        ("initial heights", len(apex)), ("mean steady apex (mm)", float(apex.mean()) * 1e3),
        ("spread (max − min) / mean", spread),
        ("return map slopes", ", ".join(f"{s:.3f}" for s in slopes))])


def trend(x: Sequence[float], y: Sequence[float]) -> dict[str, float]:
    """Least-squares slope, its p-value, and the trials per point a slope of this size would
    need for significance at ALPHA with POWER (NaN where there are too few points)."""
    xs, ys = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    keep = np.isfinite(xs) & np.isfinite(ys)
    xs, ys = xs[keep], ys[keep]
    nan = math.nan
    if xs.size < 3 or np.ptp(xs) == 0.0:
        return {"points": float(xs.size), "slope": nan, "p": nan, "per_point": nan}
    fit = stats.linregress(xs, ys)
    residual_sd = float(np.sqrt(np.sum((ys - fit.intercept - fit.slope * xs) ** 2)
                                / (xs.size - 2)))
    return {"points": float(xs.size), "slope": float(fit.slope), "p": float(fit.pvalue),
            "per_point": _trials_per_point(abs(float(fit.slope)), residual_sd,
                                           float(np.std(xs)), xs.size)}


def _trials_per_point(slope: float, residual_sd: float, x_sd: float, points: int,
                      most: int = 1000) -> float:
    """The fewest trials per point for which a slope of this size, with this scatter, is
    significant at ALPHA with POWER (the t-test of a regression slope over ``points`` values,
    each run that many times); inf past ``most``."""
    if residual_sd == 0.0:
        return 1.0 if slope > 0.0 else math.inf
    for per_point in range(1, most + 1):
        n = per_point * points
        df = n - 2
        needed = stats.t.ppf(1.0 - ALPHA / 2.0, df) + stats.t.ppf(POWER, df)
        if slope * x_sd * math.sqrt(n) / residual_sd >= needed:
            return float(per_point)
    return math.inf


def modulation_verdict(sets: Sequence[StudySet]) -> Verdict:
    rows: list[tuple[str, object]] = []
    found, judged = [], 0
    for s in sets:
        if s.field not in ("gain", "offset"):
            continue
        x = [v for v, _ in s.trials]
        for what, key in (("apex", "steady_apex_m"), ("frequency", "hop_frequency_hz")):
            t = trend(x, [_nan(tr.analysis.metrics[key]) for _, tr in s.trials])
            name = f"{what} against {s.field}"
            if math.isnan(t["p"]):
                rows.append((name, f"too few points ({t['points']:.0f})"))
                continue
            judged += 1
            significant = t["p"] < ALPHA
            if significant:
                found.append(name)
            rows.append((name, f"slope {t['slope']:.4g}, p = {t['p']:.3g} "
                               + ("(significant)" if significant else
                                  f"(not significant; ~{t['per_point']:.0f} trials per point "
                                  f"would be needed at {1 - ALPHA:.0%} confidence, "
                                  f"{POWER:.0%} power)")))
    if judged == 0:
        verdict = "not judged: the gain and offset sets have too few trials"
    elif found:
        verdict = f"supported for {', '.join(found)} (p < {ALPHA:g})"
    else:
        verdict = f"not shown: no trend significant at p < {ALPHA:g}"
    return Verdict("3. height and frequency modulated by gain and offset", verdict, rows)


# -- the report ------------------------------------------------------------------------------------


def _figure(fig: Figure, caption: str) -> str:
    return f"<figure>{png_img(fig)}<figcaption>{escape(caption)}</figcaption></figure>"


def build_study_report(run_dir: Path, calibration: Calibration,
                       coupling: CouplingParams | None = None) -> str:
    """The study run in ``run_dir`` as one self-contained HTML page."""
    coupling = coupling or CouplingParams()
    if calibration.model_fit is None:
        raise ValueError(f"calibration {calibration.run_id} has no model fit")
    prediction = (PreparationParams.model_validate(calibration.model_fit.params),
                  calibration.stimulation_map())
    sets, unreadable = study_sets(run_dir)
    trials = [t for s in sets for _, t in s.trials]
    heights = next((s for s in sets if s.field == "initial_height_m"), None)
    title = f"Study {run_dir.name}"
    parts = [f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{escape(title)}</title>"
             f"<style>{STYLE}</style></head><body><h1>{escape(title)}</h1>",
             f"<p>{len(trials)} trial(s) in {len(sets)} set(s); predictions from calibration "
             f"{escape(calibration.run_id)}.</p><h2>Hypotheses</h2>"]
    for v in (spring_verdict(trials), one_state_verdict(heights), modulation_verdict(sets)):
        parts.append(f"<h3>{escape(v.hypothesis)}</h3><p><b>{escape(v.verdict)}</b></p>"
                     + (kv_table(v.statistic) if v.statistic else ""))
    parts.append("<h2>Figures</h2><div class='figs'>")
    for s in sets:
        label, figs = _LABELS.get(s.field, (s.field, ""))
        what = "steady apex" if s.field == "initial_height_m" else "steady apex and hop frequency"
        parts.append(_figure(set_figure(s, prediction_curve(s, prediction, coupling),
                                        plain_curve(s)),
                             f"Figs. {figs}: {what} against the {label}"))
    if heights is not None and heights.trials:
        parts.append(_figure(plots.convergence_figure(
            [(f"from {v:g} m", [h["apex_m"] for h in t.analysis.hops]) for v, t in
             heights.trials]), "Fig. 4-9: convergence from several initial heights"))
    gains = next((s for s in sets if s.field == "gain" and s.trials), None)
    for gain, loop in ([gains.trials[0], gains.trials[-1]] if gains else []):
        parts.append(_figure(plots.work_loop_figure(loop.log.columns, loop.analysis.params),
                             f"Figs. 4-6, 4-7: the work loop at G_n {gain:g}"))
    parts.append("</div><h2>Trials</h2>")
    rows = [(s.field, v, t.path.name, _nan(t.analysis.metrics["steady_apex_m"]) * 1e3,
             _nan(t.analysis.metrics["hop_frequency_hz"])) for s in sets for v, t in s.trials]
    parts.append(html_table(("set", "value", "file", "steady apex mm", "hop Hz"), rows))
    for path, reason in unreadable:
        parts.append(f"<p class='note'>{escape(path.name)}: not reported ({escape(reason)})</p>")
    parts.append("</body></html>")
    return "\n".join(parts)
