"""``hilctl study``: the thesis's campaign as one run, each trial predicted before it runs.

``plan`` predicts every trial of a study protocol (default ``thesis_study``) and its fatigue
budget, running nothing; ``run`` runs it on a rig as ``protocol run`` does, with the prediction
shown and journaled beside each trial, and the trials predicted to end on a rig limit left out
unless ``--force`` (:mod:`hilctl.runs.study`).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from hilctl.commands.protocol import (
    DEFAULT_DATA_DIR,
    add_run_arguments,
    load_limits,
    resolve,
    run_schedule,
)
from hilctl.commands.run import add_coupling_arguments, coupling_from_args
from hilctl.echo import echo
from hilctl.errors import UserError
from hilctl.input_files import input_dir
from hilctl.output_paths import report_file
from hilctl.protocols.plan import PlannedTrial, Schedule, plan_protocol
from hilctl.protocols.runner import TrialExecutor
from hilctl.runs.study import PredictingExecutor, Predictor, StudyPlan, plan_study
from hilctl.runtime.safety import SafetyLimits
from hilctl.virtual_env.stimulation import DEFAULT_STIM_CODE, Calibration, StimCode

DEFAULT_STUDY = "thesis_study"


def configure(p: argparse.ArgumentParser) -> None:
    p.description = __doc__.splitlines()[0]
    sub = p.add_subparsers(dest="action", required=True, metavar="ACTION")

    plan = sub.add_parser("plan", help="predict every trial and the fatigue budget; runs nothing")
    plan.add_argument("file", nargs="?", default=DEFAULT_STUDY, metavar="FILE",
                      help="a study protocol (default %(default)s)")
    plan.add_argument("--data-dir", type=input_dir, default=str(DEFAULT_DATA_DIR), metavar="DIR",
                      help="where --calibration RUN_ID is looked up (default %(default)s)")
    plan.add_argument("--limits", type=Path, metavar="YAML",
                      help="rig limits (RigLimits fields) to check the plan against")
    plan.add_argument("--force", action="store_true",
                      help="count the trials predicted to end on a rig limit as run")
    plan.add_argument("--json", action="store_true", help="the plan as one JSON object")
    add_coupling_arguments(plan)
    plan.set_defaults(run=run_plan, rig="sim")

    run = sub.add_parser("run", help="run the study on a rig, resumable")
    run.add_argument("file", nargs="?", default=DEFAULT_STUDY, metavar="FILE",
                     help="a study protocol (default %(default)s)")
    run.add_argument("--force", action="store_true",
                     help="run the trials predicted to end on a rig limit too")
    add_run_arguments(run)
    run.set_defaults(run=run_run, parser=run)

    report = sub.add_parser("report", help="the study's HTML report: figures and hypotheses")
    report.add_argument("study_run", type=input_dir, metavar="RUN_ID|RUN_DIR",
                        help="a study run: its directory, or its id under the data directory")
    report.add_argument("--out", type=report_file, metavar="REPORT.html",
                        help="where to write it (default RUN_DIR/study-report.html)")
    report.add_argument("--data-dir", type=input_dir, default=str(DEFAULT_DATA_DIR), metavar="DIR",
                        help="where RUN_ID is looked up (default %(default)s)")
    report.set_defaults(run=run_report)


def _predictor(args: argparse.Namespace) -> Predictor:
    """The prediction before the study's own calibration: ``--calibration``'s, else the
    default preparation's (the simulated rigs')."""
    from hilctl.runs.calibration import resolve_calibration
    from hilctl.virtual_env.calibration_data import default_calibration

    calibration = (resolve_calibration(args.calibration, args.data_dir)
                   if args.calibration is not None else default_calibration())
    return Predictor.from_calibration(calibration, StimCode(args.stim_code or DEFAULT_STIM_CODE),
                                      coupling_from_args(args), SafetyLimits())


def _plan(args: argparse.Namespace, schedule: Schedule, predictor: Predictor) -> StudyPlan:
    from tqdm import tqdm

    with tqdm(total=sum(1 for s in schedule.steps if s.kind == "trial"), unit="trial",
              desc="predicting", disable=None, leave=False) as bar:
        def advanced(_done: int, _total: int) -> None:
            bar.update(1)

        return plan_study(schedule, predictor, args.force, advanced)


def format_plan(schedule: Schedule, plan: StudyPlan) -> str:
    lines = [f"study {schedule.loaded.protocol.metadata.name}: {len(plan.predictions)} trials, "
             f"predicted from calibration "
             f"{next(iter(plan.predictions.values())).calibration_id}"
             if plan.predictions else "study: no trials"]
    for step in schedule.steps:
        prediction = plan.predictions.get(step.index)
        if prediction is not None and isinstance(step, PlannedTrial):
            mark = "SKIP" if prediction.limit is not None else "    "
            p, y0 = step.trial.params, step.trial.initial_height_m
            lines.append(f"  {mark} step {step.index:3d} {step.label or '':<20} G_n {p.gain:<4g}"
                         f" offset {p.offset:<5g} y0 {y0:<6g} m  {prediction.text()}")
    if plan.not_run:
        lines.append(f"{len(plan.not_run)} trial(s) predicted to end on a rig limit: not run "
                     f"without --force")
    lines.append(plan.budget.text())
    return "\n".join(lines)


def run_plan(args: argparse.Namespace) -> int:
    schedule = plan_protocol(resolve(args.file), load_limits(args.limits))
    plan = _plan(args, schedule, _predictor(args))
    if args.json:
        json.dump({"protocol": schedule.loaded.protocol.metadata.name,
                   "trials": [{"index": i, **p.summary(), "not_run": p.limit}
                              for i, p in plan.predictions.items()],
                   "fatigue_budget": plan.budget.summary()}, sys.stdout)
        print()
    else:
        print(format_plan(schedule, plan))
    return 0


def run_run(args: argparse.Namespace) -> int:
    schedule = plan_protocol(resolve(args.file), load_limits(args.limits))
    predictor = _predictor(args)
    print(format_plan(schedule, _plan(args, schedule, predictor)))
    executors: list[PredictingExecutor] = []

    def wrap(inner: TrialExecutor) -> TrialExecutor:
        executors.append(PredictingExecutor(inner, predictor, force=args.force))
        return executors[0]

    def on_calibration(calibration: Calibration) -> None:
        if calibration.model_fit is not None:
            executors[0].use_calibration(calibration)

    return run_schedule(args, schedule, wrap=wrap, on_calibration=on_calibration,
                        command=("study", "run"))


def run_report(args: argparse.Namespace) -> int:
    from hilctl.analysis.study_report import build_study_report
    from hilctl.protocols.runner import JOURNAL
    from hilctl.runs.calibration import CALIBRATION_FILE, load_calibration_file
    from hilctl.virtual_env.calibration_data import default_calibration

    run_dir = args.study_run
    if not (run_dir / JOURNAL).is_file() and len(run_dir.parts) == 1:
        run_dir = args.data_dir / "protocol_runs" / run_dir
    if not (run_dir / JOURNAL).is_file():
        raise UserError(f"RUN_ID|RUN_DIR {echo(str(args.study_run))}: not a study run (no "
                        f"{JOURNAL} there, nor under {args.data_dir / 'protocol_runs'})")
    own = run_dir / CALIBRATION_FILE
    calibration = load_calibration_file(own) if own.is_file() else default_calibration()
    out = args.out or report_file(str(run_dir / "study-report.html"))
    out.write_text(build_study_report(run_dir, calibration))
    print(f"wrote {out}")
    return 0
