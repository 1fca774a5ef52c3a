"""The thesis's figures from trial columns and sweep tables (matplotlib, PNG, no display needed).

Figures are built on :class:`matplotlib.figure.Figure` directly rather than through pyplot, so
no global state or GUI backend is involved and reports can be drawn from worker processes.

| function | thesis figure |
|---|---|
| :func:`length_figure` | D-5/D-6: length command against measured length |
| :func:`com_figure` | D-5/D-6: centre-of-mass trajectory, stance shaded |
| :func:`stim_force_figure` | D-5/D-6: stimulation and muscle force |
| :func:`work_loop_figure` | 4-1: leg force against compression over one stance |
| :func:`convergence_figure` | 4-9: apex over hops from several initial heights |
| :func:`return_map_figure` | apex n+1 against apex n, with its fitted fixed point |
| :func:`apex_contour_figure` | 4-4, 4-5, D-4: steady apex over gain × offset |
| :func:`delay_curves_figure` | D-1 – D-3: steady apex against the reflex delay |
"""

from __future__ import annotations

import io
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from hilctl.virtual_env.controller import Phase
from hilctl.virtual_env.leg import Leg
from hilctl.virtual_env.metrics import last_complete_stance
from hilctl.virtual_env.params import ModelParams

_SIZE = (7.0, 3.6)
_MM = 1e3


def png_bytes(fig: Figure) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, bbox_inches="tight")
    return buf.getvalue()


def save(fig: Figure, path: str | Path) -> Path:
    path = Path(path)
    path.write_bytes(png_bytes(fig))
    return path


def _window(columns: Mapping[str, np.ndarray], dt_s: float, window_s: float | None) -> slice:
    """The last ``window_s`` seconds of the trial (all of it when None)."""
    n = len(columns["phase"])
    return slice(0, n) if window_s is None else slice(max(0, n - round(window_s / dt_s)), n)


def _time(columns: Mapping[str, np.ndarray], dt_s: float) -> np.ndarray:
    return columns["time_s"] if "time_s" in columns else np.arange(len(columns["phase"])) * dt_s


def _legend_below(ax, ncol: int = 3) -> None:
    """The legend under the axes, where it cannot hide a peak or a point (the saved figure
    grows to hold it: ``bbox_inches="tight"``)."""
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=ncol, fontsize="small",
              frameon=False)


def _shade_stance(ax, t: np.ndarray, phase: np.ndarray) -> None:
    ax.fill_between(t, 0, 1, where=phase == Phase.STANCE, transform=ax.get_xaxis_transform(),
                    color="tab:orange", alpha=0.2, linewidth=0, label="stance")


def length_figure(columns: Mapping[str, np.ndarray], params: ModelParams,
                  window_s: float | None = 3.0, vcm_zero_m: float | None = None) -> Figure:
    """The length command against the measured length.

    Real-time logs: ``l_cmd_m`` against the encoder (``vcm_zero_m`` + ``encoder_um``) when the
    VCM zero is known, else against ``l_ce_m``. Offline logs have no command: the leg's MTC
    length and the fibre length.
    """
    w = _window(columns, params.dt_s, window_s)
    t = _time(columns, params.dt_s)[w]
    fig = Figure(figsize=_SIZE)
    ax = fig.add_subplot()
    if "l_cmd_m" in columns:
        ax.plot(t, columns["l_cmd_m"][w] * _MM, label="command l_cmd")
    else:
        ax.plot(t, columns["l_mtc_m"][w] * _MM, label="MTC length l_mtc (leg)")
    if "encoder_um" in columns and vcm_zero_m is not None:
        ax.plot(t, (vcm_zero_m + columns["encoder_um"][w] * 1e-6) * _MM, linestyle="--",
                label="measured (encoder)")
    else:
        ax.plot(t, columns["l_ce_m"][w] * _MM, label="fibre length l_ce")
    _shade_stance(ax, t, columns["phase"][w])
    ax.set(xlabel="time (s)", ylabel="length (mm)", title="Length command and measured length")
    _legend_below(ax)
    return fig


def com_figure(columns: Mapping[str, np.ndarray], params: ModelParams,
               window_s: float | None = None) -> Figure:
    w = _window(columns, params.dt_s, window_s)
    t = _time(columns, params.dt_s)[w]
    fig = Figure(figsize=_SIZE)
    ax = fig.add_subplot()
    ax.plot(t, columns["y_m"][w], color="tab:blue", label="y (centre of mass)")
    ax.axhline(params.landing_height_m, color="grey", linestyle="--", linewidth=0.8,
               label="landing height")
    _shade_stance(ax, t, columns["phase"][w])
    ax.set(xlabel="time (s)", ylabel="height (m)", title="Centre-of-mass trajectory")
    _legend_below(ax)
    return fig


def stim_force_figure(columns: Mapping[str, np.ndarray], params: ModelParams,
                      window_s: float | None = 3.0) -> Figure:
    w = _window(columns, params.dt_s, window_s)
    t = _time(columns, params.dt_s)[w]
    fig = Figure(figsize=(_SIZE[0], _SIZE[1] * 1.4))
    ax_stim, ax_force = fig.subplots(2, 1, sharex=True)
    ax_stim.plot(t, columns["stim"][w], color="tab:green")
    ax_stim.set(ylabel="stimulation", ylim=(-0.05, 1.05), title="Stimulation and muscle force")
    ax_force.plot(t, columns["force_n"][w], color="tab:red")
    ax_force.set(xlabel="time (s)", ylabel="force (N)")
    for ax in (ax_stim, ax_force):
        _shade_stance(ax, t, columns["phase"][w])
    return fig


def work_loop_figure(columns: Mapping[str, np.ndarray], params: ModelParams) -> Figure:
    """F_leg against compression over the last complete stance, loading and unloading apart."""
    fig = Figure(figsize=(4.8, 4.0))
    ax = fig.add_subplot()
    stance = last_complete_stance(columns["phase"])
    if stance is not None:
        leg = Leg(params)
        y = columns["y_m"][stance]
        f = np.array([leg.leg_force(F, yy) for F, yy in zip(columns["force_n"][stance], y,
                                                              strict=True)])
        x = (params.landing_height_m - y) * _MM
        turn = int(np.argmax(x))
        ax.plot(x[:turn + 1], f[:turn + 1] * _MM, color="tab:red", label="loading")
        ax.plot(x[turn:], f[turn:] * _MM, color="tab:blue", label="unloading")
        _legend_below(ax, ncol=2)
    else:
        ax.text(0.5, 0.5, "no complete stance", ha="center", transform=ax.transAxes)
    ax.set(xlabel="leg compression (mm)", ylabel="leg force (mN)", title="Leg work loop")
    return fig


def return_map_figure(apexes_m: Sequence[float], fit: Mapping) -> Figure:
    fig = Figure(figsize=(4.8, 4.4))
    ax = fig.add_subplot()
    a = np.asarray(apexes_m, dtype=float) * _MM
    if a.size >= 2:
        ax.plot(a[:-1], a[1:], "o-", markersize=3, linewidth=0.5, color="tab:blue",
                label="hops")
        ax.plot(a[0], a[1], "s", color="tab:grey", label="first hop (transient)")
        lo, hi = float(a.min()), float(a.max())
        ax.plot([lo, hi], [lo, hi], color="grey", linestyle="--", linewidth=0.8,
                label="apex n+1 = apex n")
        if np.isfinite(fit.get("slope", np.nan)):
            xs = np.array([lo, hi])
            ax.plot(xs, fit["slope"] * xs + fit["intercept_m"] * _MM, color="tab:red",
                    label=f"fit: slope {fit['slope']:.3f}")
            fp = fit["fixed_point_m"] * _MM
            ax.plot(fp, fp, "*", markersize=12, color="tab:red",
                    label=f"fixed point {fp:.1f} mm")
        _legend_below(ax, ncol=2)
    ax.set(xlabel="apex n (mm)", ylabel="apex n+1 (mm)", title="Return map")
    return fig


def convergence_figure(runs: Sequence[tuple[str, Sequence[float]]]) -> Figure:
    """Apex above landing over hops, one line per run; hop 0 is the drop height. The title
    says "several initial heights" only when there are several."""
    fig = Figure(figsize=_SIZE)
    ax = fig.add_subplot()
    for label, apexes in runs:
        ax.plot(np.arange(len(apexes)), np.asarray(apexes, dtype=float) * _MM, "o-",
                markersize=3, label=label)
    title = ("Convergence from several initial heights" if len(runs) > 1
             else f"Apex over hops ({runs[0][0]})" if runs else "Apex over hops")
    ax.set(xlabel="hop", ylabel="apex above landing (mm)", title=title)
    if runs:
        _legend_below(ax)
    return fig


def apex_contour_figure(gains: Sequence[float], offsets: Sequence[float], apex_m: np.ndarray,
                        title: str, collapsed: np.ndarray | None = None) -> Figure:
    """Steady apex (mm) over the gain × offset grid. Every cell whose trial collapsed is
    marked, and left out of the contours even when it had an apex before it fell; a cell with
    no steady apex (NaN) is left blank."""
    fig = Figure(figsize=(5.6, 4.4))
    ax = fig.add_subplot()
    apex = np.asarray(apex_m, dtype=float)
    fell = (np.zeros(apex.shape, dtype=bool) if collapsed is None
            else np.asarray(collapsed, dtype=float) > 0)
    z = np.ma.masked_where(fell | ~np.isfinite(apex), apex * _MM)
    if z.count() >= 2 and len(gains) >= 2 and len(offsets) >= 2:
        filled = ax.contourf(gains, offsets, z, levels=12, cmap="viridis")
        lines = ax.contour(gains, offsets, z, levels=filled.levels, colors="k",
                           linewidths=0.4)
        ax.clabel(lines, fontsize=7, fmt="%.0f")
        fig.colorbar(filled, ax=ax, label="steady apex (mm)")
    gx, gy = np.meshgrid(gains, offsets)
    blank = np.ma.getmaskarray(z)
    ax.plot(gx[~blank], gy[~blank], ".", color="k", markersize=3, label="cells")
    if fell.any():
        ax.plot(gx[fell], gy[fell], "x", color="tab:red", label="collapsed", clip_on=False)
    unsteady = blank & ~fell
    if unsteady.any():
        ax.plot(gx[unsteady], gy[unsteady], "o", mfc="none", color="tab:grey",
                label="no steady apex", clip_on=False)
    _legend_below(ax)
    ax.set(xlabel="normalised gain G_n", ylabel="offset", title=title)
    return fig


def delay_curves_figure(delays_ms: Sequence[float], curves: Mapping[str, Sequence[float]],
                        title: str) -> Figure:
    fig = Figure(figsize=_SIZE)
    ax = fig.add_subplot()
    for label, apexes in curves.items():
        ax.plot(delays_ms, np.asarray(apexes, dtype=float) * _MM, "o-", markersize=3,
                label=label)
    ax.set(xlabel="reflex delay (ms)", ylabel="steady apex (mm)", title=title)
    if curves:
        _legend_below(ax, ncol=4)
    return fig
