"""``hilctl simulate``: one offline trial of the virtual hopper against the software muscle."""

from __future__ import annotations

import argparse
import json

from hilctl.errors import UserError, validate_all
from hilctl.offline import run_offline, write_offline_log
from hilctl.trial_log import json_safe
from virtual_env.params import ModelParams, Trial, describe_validation_error


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "simulate", help="run one trial offline (the thesis's simulation study)",
        description="Run one trial of the virtual hopper against the software muscle, as fast "
                    "as the CPU allows, and print its metrics (MODEL.md §9).")
    add_trial_arguments(p)
    p.add_argument("--n-sub", type=int, metavar="N",
                   help="use the monolithic ode5 reference with N sub-steps per tick")
    p.add_argument("--out", metavar="TRIAL.mcap", help="write every tick to an MCAP file")
    p.add_argument("--json", action="store_true", help="print the metrics as one JSON object")
    p.set_defaults(run=run)


def add_trial_arguments(p: argparse.ArgumentParser) -> None:
    """The trial's knobs, named as in the API (shared by simulate, run and sweep-like commands)."""
    defaults = ModelParams()
    p.add_argument("--gain", type=float, default=defaults.gain, metavar="G",
                   help="normalised feedback gain G_n = G·F_max (default %(default)s)")
    p.add_argument("--offset", type=float, default=defaults.offset, metavar="B",
                   help="stimulation offset in [0, 1] (default %(default)s)")
    p.add_argument("--initial-height-m", type=float, default=Trial().initial_height_m,
                   metavar="Y0", help="drop height (default %(default)s)")
    p.add_argument("--delay-ms", type=float, default=defaults.delay_ms, metavar="D",
                   help="reflex delay, a multiple of 0.5 ms (default %(default)s)")
    p.add_argument("--duration-s", type=float, default=Trial().duration_s, metavar="S",
                   help="trial length (default %(default)s)")
    p.add_argument("--t-ext-s", type=float, default=defaults.t_ext_s, metavar="T",
                   help="extended flight after each touchdown (default %(default)s)")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="override any model parameter by name (repeatable)")


def trial_from_args(args: argparse.Namespace) -> Trial:
    """The trial the flags describe; every problem of theirs in one :class:`UserError`."""
    changes = {"gain": args.gain, "offset": args.offset, "delay_ms": args.delay_ms,
               "t_ext_s": args.t_ext_s, **parse_overrides(args.set)}
    params, errors = validate_all(ModelParams, changes)
    trial, trial_errors = validate_all(Trial, {"params": params,
                                               "initial_height_m": args.initial_height_m,
                                               "duration_s": args.duration_s})
    lines = [line for e in errors + trial_errors
             for line in describe_validation_error(e).split("\n")]
    if lines:  # the trial checks its params again: a problem of theirs is said once
        raise UserError("invalid parameters:\n" + "\n".join(dict.fromkeys(lines)))
    return trial  # type: ignore[return-value]


def parse_overrides(items: list[str]) -> dict[str, object]:
    """``NAME=VALUE`` pairs; values are read as JSON numbers or taken as text."""
    known = ModelParams.model_fields
    changes: dict[str, object] = {}
    for item in items:
        name, sep, text = item.partition("=")
        name = name.strip()
        if not sep or not name:
            raise UserError(f"--set {item!r}: expected NAME=VALUE")
        if name not in known:
            raise UserError(f"--set {name}: unknown parameter; known: {', '.join(known)}")
        try:
            changes[name] = json.loads(text)
        except json.JSONDecodeError:
            changes[name] = text
    return changes


def run(args: argparse.Namespace) -> int:
    trial = trial_from_args(args)
    if args.n_sub is not None and args.n_sub < 1:
        raise UserError(f"--n-sub = {args.n_sub}: must be a whole number ≥ 1")
    result = run_offline(trial, args.n_sub)
    if args.out:
        mode = "simulate" if args.n_sub is None else "simulate-reference"
        write_offline_log(args.out, trial, result.series, mode, n_sub=args.n_sub)
    summary = {**result.metrics, "wall_s": result.wall_s}
    if args.json:
        print(json.dumps(json_safe(summary)))
    else:
        print(_human_summary(summary, trial, args.out))
    return 0




def _human_summary(m: dict, trial: Trial, out: str | None) -> str:
    p = trial.params
    sim_s = m["ticks"] * p.dt_s
    lines = [
        f"gain {p.gain:g}, offset {p.offset:g}, delay {p.delay_ms:g} ms, "
        f"from {trial.initial_height_m:g} m: {len(m['apex_heights_m'])} hops"
        + (" — COLLAPSED" if m["collapsed"] else ""),
        f"  steady apex     {m['steady_apex_m'] * 1e3:8.1f} mm above landing "
        f"(spread {m['apex_spread_m'] * 1e3:.1f} mm, cycle {m['cycle'] or 'irregular'})",
        f"  hop frequency   {m['hop_frequency_hz']:8.3f} Hz",
        f"  leg stiffness   {m['leg_stiffness_n_per_m']:8.4f} N/m, max compression "
        f"{m['max_compression'] * 100:.1f} %",
        f"  work loop       hysteresis {m['work_loop']['hysteresis']:.3f}, "
        f"linearity R² {m['work_loop']['linearity_r2']:.3f}",
        f"  {m['ticks']} ticks ({sim_s:.1f} s) in {m['wall_s']:.2f} s wall "
        f"({sim_s / m['wall_s']:.0f}× real time)",
    ]
    if out:
        lines.append(f"  wrote {out}")
    return "\n".join(lines)
