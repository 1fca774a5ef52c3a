"""``hilctl simulate``: one offline trial of the virtual hopper against the software muscle."""

from __future__ import annotations

import argparse
import json
from typing import TYPE_CHECKING

from hilctl.input_files import input_dir
from hilctl.output_paths import trial_file

if TYPE_CHECKING:
    from hilctl.virtual_env.hil import CouplingParams
    from hilctl.virtual_env.params import Trial
    from hilctl.virtual_env.preparation import PreparationParams
    from hilctl.virtual_env.stimulation import StimulationMap

#: The trial flags' defaults: ``ModelParams()``'s and ``Trial()``'s, written out so that building
#: the parser loads no pydantic (tests/test_cli_imports.py checks that they are the models').
TRIAL_DEFAULTS = {"gain": 4.0, "offset": 0.1, "delay_ms": 20.0, "t_ext_s": 0.0,
                  "initial_height_m": 1.2, "duration_s": 15.0}
#: The ode5 reference's sub-steps per tick, each multiplying the trial's cost: it converges from
#: about 50 (docs/design/model.md §7), and 1000 already takes minutes for a 15 s trial.
MAX_N_SUB = 1_000


def configure(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Run one trial of the virtual hopper against the software muscle, as fast "
        "as the CPU allows, and print its metrics (docs/design/model.md §9).")
    add_trial_arguments(p)
    p.add_argument("--n-sub", type=int, metavar="N",
                   help="use the monolithic ode5 reference with N sub-steps per tick")
    p.add_argument("--out", type=trial_file, metavar="TRIAL.mcap",
                   help="write every tick to an MCAP file")
    p.add_argument("--json", action="store_true", help="print the metrics as one JSON object")
    p.add_argument("--calibration", metavar="RUN_ID|FILE",
                   help="run the hopper on the preparation this calibration fitted, through "
                        "its stimulation code: the prediction of that preparation's HIL trial")
    p.add_argument("--stim-code", choices=["rate", "recruitment"], default=None,
                   help="with --calibration: the code (default the rig's default)")
    p.add_argument("--data-dir", type=input_dir, default="data", metavar="DIR",
                   help="where --calibration RUN_ID is looked up (default %(default)s)")
    p.add_argument("--series-elastic", choices=["physical", "virtual"], default="physical",
                   help="with --calibration: the rig's coupling whose VCM travel and slew the "
                        "prediction is held to (default %(default)s)")
    p.add_argument("--vcm-zero-mm", type=float, default=None, metavar="MM",
                   help="with --calibration: muscle length at VCM position 0 (default the "
                        "coupling's)")
    p.set_defaults(run=run)


def add_trial_arguments(p: argparse.ArgumentParser) -> None:
    """The trial's knobs, named as in the API (shared by simulate, run and sweep-like commands)."""
    defaults = argparse.Namespace(**TRIAL_DEFAULTS)
    p.add_argument("--gain", type=float, default=defaults.gain, metavar="G",
                   help="normalised feedback gain G_n = G·F_max (default %(default)s)")
    p.add_argument("--offset", type=float, default=defaults.offset, metavar="B",
                   help="stimulation offset in [0, 1] (default %(default)s)")
    p.add_argument("--initial-height-m", type=float, default=defaults.initial_height_m,
                   metavar="Y0", help="drop height (default %(default)s)")
    p.add_argument("--delay-ms", type=float, default=defaults.delay_ms, metavar="D",
                   help="reflex delay, a multiple of 0.5 ms (default %(default)s)")
    p.add_argument("--duration-s", type=float, default=defaults.duration_s, metavar="S",
                   help="trial length (default %(default)s)")
    p.add_argument("--t-ext-s", type=float, default=defaults.t_ext_s, metavar="T",
                   help="extended flight after each touchdown (default %(default)s)")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="override any model parameter by name (repeatable)")


def trial_from_args(args: argparse.Namespace) -> Trial:
    """The trial the flags describe; every problem of theirs in one :class:`UserError`."""
    from hilctl.errors import UserError, trial_problems

    changes = {"gain": args.gain, "offset": args.offset, "delay_ms": args.delay_ms,
               "t_ext_s": args.t_ext_s, **parse_overrides(args.set)}
    trial, problems = trial_problems(changes, args.initial_height_m, args.duration_s)
    if trial is None:
        raise UserError("invalid parameters:\n" + "\n".join(problems))
    return trial


def parse_overrides(items: list[str]) -> dict[str, object]:
    """``NAME=VALUE`` pairs; values are read as JSON numbers or taken as text. A field fixed per
    rig (``dt_s``) is refused here, saying why, before anything runs."""
    from hilctl.echo import cut, echo
    from hilctl.errors import UserError
    from hilctl.virtual_env.params import FIXED_PER_RIG, ModelParams

    known = ModelParams.model_fields
    changes: dict[str, object] = {}
    for item in items:
        name, sep, text = item.partition("=")
        name = name.strip()
        if not sep or not name:
            raise UserError(f"--set {echo(item)}: expected NAME=VALUE")
        if name not in known:
            raise UserError(f"--set {echo(name)}: unknown parameter; known: {', '.join(known)}")
        if name in FIXED_PER_RIG:
            raise UserError(f"--set {name}={cut(text)}: {FIXED_PER_RIG[name]}; it cannot be "
                            f"overridden")
        try:
            changes[name] = json.loads(text)
        except json.JSONDecodeError:
            changes[name] = text
    return changes


def run(args: argparse.Namespace) -> int:
    from hilctl.errors import UserError
    from hilctl.json_values import json_safe
    from hilctl.offline.trials import run_offline, write_offline_log

    trial = trial_from_args(args)
    if args.n_sub is not None and not 1 <= args.n_sub <= MAX_N_SUB:
        raise UserError(f"--n-sub = {args.n_sub}: must be a whole number from 1 to {MAX_N_SUB} "
                        "(MAX_N_SUB: sub-steps per 0.5 ms tick; the reference converges "
                        "from about 50)")
    if args.calibration is not None and args.n_sub is not None:
        raise UserError("--calibration and --n-sub: the ode5 reference has the software muscle "
                        "only; choose one")
    result = run_offline(trial, args.n_sub, prediction=_prediction(args),
                         coupling=_rig_coupling(args))
    if args.out:
        mode = "simulate" if args.n_sub is None else "simulate-reference"
        write_offline_log(args.out, trial, result.series, mode, n_sub=args.n_sub)
    summary = {**result.summary(), "wall_s": result.wall_s}
    if args.json:
        print(json.dumps(json_safe(summary)))
    else:
        print(_human_summary(summary, trial, args.out))
    return 0


def _prediction(args: argparse.Namespace) -> tuple[PreparationParams, StimulationMap] | None:
    """The fitted preparation and stimulation map of ``--calibration``, if given."""
    if args.calibration is None:
        return None
    from pathlib import Path

    from hilctl.errors import UserError
    from hilctl.runs.calibration import resolve_calibration
    from hilctl.virtual_env.preparation import PreparationParams
    from hilctl.virtual_env.stimulation import DEFAULT_STIM_CODE, StimCode

    calibration = resolve_calibration(args.calibration, Path(args.data_dir))
    if calibration.model_fit is None:
        raise UserError(f"--calibration {args.calibration}: it has no model fit")
    code = StimCode(args.stim_code) if args.stim_code else DEFAULT_STIM_CODE
    return (PreparationParams.model_validate(calibration.model_fit.params),
            calibration.stimulation_map(code))


def _rig_coupling(args: argparse.Namespace) -> CouplingParams:
    """The coupling whose VCM zero places the prediction's commands in the rig's travel."""
    from hilctl.virtual_env.hil import CouplingParams, SeriesElastic

    zero_m = None if args.vcm_zero_mm is None else args.vcm_zero_mm * 1e-3
    return CouplingParams(series_elastic=SeriesElastic(args.series_elastic), vcm_zero_m=zero_m)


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
    for fault in m["faults"]:
        lines.append(f"  FAILED on the rig: {fault['reason']} at {fault['tick'] * p.dt_s:.2f} s "
                     f"(tick {fault['tick']}): the rig's safety check would end the trial there")
    if out:
        lines.append(f"  wrote {out}")
    return "\n".join(lines)
