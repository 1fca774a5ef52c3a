"""``hilctl protocol``: list, validate, plan and run experiment protocols (``protocols/``).

``FILE`` is a path, or the name of a shipped protocol (``hilctl protocol list``). Invalid files
list every problem with its path in the file and run nothing.
"""

from __future__ import annotations

import argparse
import shlex
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

from pydantic import ValidationError

import hilctl.protocols
from hilctl.commands.run import add_coupling_arguments, coupling_from_args
from hilctl.echo import echo
from hilctl.errors import UserError
from hilctl.input_files import input_dir, read_input
from hilctl.output_paths import output_dir
from hilctl.protocols.errors import ProtocolInputError
from hilctl.protocols.plan import (
    RigLimits,
    Schedule,
    expand,
    format_duration,
    format_schedule,
    plan_protocol,
)
from hilctl.protocols.runner import (
    Progress,
    ProtocolRunner,
    RunState,
    TrialExecutor,
    check_time_scale,
)
from hilctl.protocols.schema import (
    MAX_PROTOCOL_BYTES,
    LoadedProtocol,
    ProtocolError,
    describe_errors,
    load_protocol,
    load_yaml,
)
from hilctl.registry import RecordStatus, Registry
from hilctl.runs.calibration import CalibrationWatcher
from hilctl.runs.registered_executor import RegisteredExecutor
from hilctl.runtime.rigs import DEFAULT_SIM_PROTOCOL, SIM_PROTOCOLS
from hilctl.runtime.status import record_of_run
from hilctl.virtual_env.stimulation import DEFAULT_STIM_CODE, Calibration, StimCode

LIBRARY = Path(hilctl.protocols.__file__).resolve().parent / "library"
DEFAULT_DATA_DIR = Path("data")  # as the service's data_dir: protocol_runs/, registry.sqlite


def _offline(args: argparse.Namespace) -> TrialExecutor:
    from hilctl.runs.offline_executor import OfflineExecutor

    return OfflineExecutor(seed=args.seed)


def _realtime(args: argparse.Namespace) -> TrialExecutor:
    from hilctl.runs.rig_executor import RealtimeExecutor
    from hilctl.runtime.safety import SafetyLimits

    return RealtimeExecutor(args.rig, coupling_from_args(args),
                            SafetyLimits(overrun_mode="skip"), args.seed, protocol=args.protocol)


def _executor(args: argparse.Namespace) -> TrialExecutor:
    """``offline`` (the pure model), ``sim`` (hilctl rig-sim), ``lockstep`` (the rig emulator
    in-process, deterministic) or a bench's CONFIG.toml."""
    if args.rig == "offline":
        return _offline(args)
    # anything standing at RIG is the rig file loader's to read or refuse by its type
    if args.rig in ("sim", "lockstep") or Path(args.rig).exists():
        return _realtime(args)
    raise UserError(f"--rig {args.rig}: unknown rig; choose offline, sim, lockstep or a "
                    f"CONFIG.toml file")


def configure(p: argparse.ArgumentParser) -> None:
    p.description = __doc__.splitlines()[0]
    sub = p.add_subparsers(dest="action", required=True, metavar="ACTION")

    ls = sub.add_parser("list", help="the shipped protocol library")
    ls.set_defaults(run=run_list)

    val = sub.add_parser("validate", help="check files; list every error with its path")
    val.add_argument("files", nargs="+", metavar="FILE")
    val.set_defaults(run=run_validate)

    plan = sub.add_parser("plan", help="print the schedule and its total duration; runs nothing")
    plan.add_argument("file", metavar="FILE")
    plan.add_argument("--rig", choices=["offline"], default=None,
                      help="offline: also predict each trial on the calibration's fitted "
                           "preparation and flag those the rig's safety check would stop (VCM "
                           "travel, slew, load-cell range)")
    plan.add_argument("--data-dir", type=input_dir, default=str(DEFAULT_DATA_DIR), metavar="DIR",
                      help="where --calibration RUN_ID is looked up (default %(default)s)")
    add_coupling_arguments(plan)
    _add_limits(plan)
    plan.set_defaults(run=run_plan)

    run = sub.add_parser("run", help="run a protocol, one MCAP per trial, resumable")
    run.add_argument("file", metavar="FILE")
    add_run_arguments(run)
    run.set_defaults(run=run_run, parser=run)


def add_run_arguments(run: argparse.ArgumentParser) -> None:
    """The rig, rests, resume, data and coupling options of a run (``protocol run``, ``study
    run``)."""
    run.add_argument("--rig", default="offline", metavar="RIG",
                     help="offline (the pure model), sim (hilctl rig-sim), lockstep (the rig "
                          "emulator in-process) or a bench CONFIG.toml (default %(default)s)")
    run.add_argument("--time-scale", type=_time_scale, default=1.0, metavar="K",
                     help="wait each rest out in 1/K of its time: a simulated preparation still "
                          "recovers for the whole rest (lockstep waits not at all); on a bench, "
                          "K > 1 needs --allow-short-rests (default %(default)s)")
    run.add_argument("--allow-short-rests", action="store_true",
                     help="on a bench, let --time-scale cut the tissue's rests short (recorded "
                          "in the run's journal)")
    run.add_argument("--resume", metavar="RUN_ID", help="continue a run; completed steps skip")
    run.add_argument("--data-dir", type=output_dir, default=str(DEFAULT_DATA_DIR), metavar="DIR",
                     help="run directories go to DIR/protocol_runs, registry rows to "
                          "DIR/registry.sqlite (default %(default)s)")
    run.add_argument("--seed", type=int, default=0, help="simulation noise seed (default 0)")
    run.add_argument("--protocol", choices=SIM_PROTOCOLS, default=DEFAULT_SIM_PROTOCOL,
                     help="what the simulated rig (sim, lockstep) speaks: hilctl's own frames, "
                          "or CANopen slaves (default %(default)s)")
    add_coupling_arguments(run)
    _add_limits(run)


def _time_scale(text: str) -> float:
    """``--time-scale``'s type: a number within the runner's range, checked before the run's
    directory and registry are made."""
    try:
        return check_time_scale(float(text))
    except ValueError as exc:  # a ProtocolInputError, or not a number at all
        message = str(exc) if isinstance(exc, ProtocolInputError) else f"{echo(text)}: not a number"
        raise argparse.ArgumentTypeError(message) from None


def _add_limits(p: argparse.ArgumentParser) -> None:
    p.add_argument("--limits", type=Path, metavar="YAML",
                   help="rig limits (RigLimits fields) to check the plan against")


# -- actions ---------------------------------------------------------------------------------------


def run_list(args: argparse.Namespace) -> int:
    for path in sorted(LIBRARY.glob("*.yaml")):
        schedule = expand(load_protocol(path))
        meta = schedule.loaded.protocol.metadata
        print(f"{meta.name:<26} v{meta.version:<5} {len(schedule.steps):>3} steps  "
              f"{format_duration(schedule.total_duration_s):>14}")
        if meta.reproduces:
            print(f"    reproduces: {meta.reproduces}")
    return 0


def run_validate(args: argparse.Namespace) -> int:
    failed = 0
    for name in args.files:
        try:
            schedule = expand(resolve(name))
        except (UserError, ProtocolInputError) as exc:  # ProtocolError lists every problem
            print(exc, file=sys.stderr)
            failed += 1
            continue
        print(f"{name}: ok ({len(schedule.steps)} steps, "
              f"{format_duration(schedule.total_duration_s)})")
    return 2 if failed else 0


def run_plan(args: argparse.Namespace) -> int:
    schedule = plan_protocol(resolve(args.file), load_limits(args.limits))
    print(format_schedule(schedule))
    if args.rig == "offline":
        print(_predicted_plan(schedule, args))
    return 0


def _predicted_plan(schedule: Schedule, args: argparse.Namespace) -> str:
    """``plan --rig offline``'s prediction section: the trials the rig would stop."""
    from hilctl.offline.plan_check import format_predictions, predict_schedule
    from hilctl.runs.calibration import resolve_calibration
    from hilctl.virtual_env.calibration_data import default_calibration
    from hilctl.virtual_env.preparation import PreparationParams

    calibration = (default_calibration() if args.calibration is None
                   else resolve_calibration(args.calibration, args.data_dir))
    if calibration.model_fit is None:
        raise UserError(f"--calibration {args.calibration}: it has no model fit to predict with")
    coupling = coupling_from_args(args)
    preparation = PreparationParams.model_validate(calibration.model_fit.params)
    cells = predict_schedule(schedule, (preparation, coupling.stimulation), coupling)
    what = (f"calibration {args.calibration or 'the default preparation'}, "
            f"{coupling.series_elastic.value} tendon, VCM zero {coupling.zero_m * 1e3:.2f} mm")
    return format_predictions(cells, what)


def run_run(args: argparse.Namespace) -> int:
    return run_schedule(args, plan_protocol(resolve(args.file), load_limits(args.limits)))


def run_schedule(args: argparse.Namespace, schedule: Schedule,
                 wrap: Callable[[TrialExecutor], TrialExecutor] | None = None,
                 on_calibration: Callable[[Calibration], None] | None = None,
                 command: tuple[str, ...] = ("protocol", "run")) -> int:
    """Run ``schedule`` on ``args.rig`` as ``hilctl protocol run`` does; ``wrap`` puts an
    executor around the rig's (a study's predictions), ``on_calibration`` is given the run's
    calibration once made, and ``command`` is what the resume hint repeats."""
    inner = _executor(args)
    registry = Registry(args.data_dir / "registry.sqlite")
    executor: TrialExecutor = RegisteredExecutor(inner, registry)
    if wrap is not None:
        executor = wrap(executor)
    watcher = CalibrationWatcher(schedule, args.data_dir / "protocol_runs", inner, registry,
                                 args.rig, StimCode(args.stim_code or DEFAULT_STIM_CODE),
                                 on_calibration=on_calibration)
    try:
        with _ProgressBar(schedule, args.time_scale) as bar:
            def progress(p: Progress) -> None:
                bar.update(p)
                watcher.update(p)

            runner = ProtocolRunner(schedule, executor, args.data_dir / "protocol_runs",
                                    time_scale=args.time_scale,
                                    allow_short_rests=args.allow_short_rests,
                                    on_progress=progress)
            try:
                result = runner.run(resume=args.resume)
            except BaseException as exc:
                if runner.progress is not None:
                    _close_run(registry, schedule, runner.progress.run_id, RecordStatus.FAILED,
                               f"{type(exc).__name__}: {exc}")
                raise
        _close_run(registry, schedule, result.run_id, record_of_run(result.status),
                   result.reason or None)
        if result.status == RunState.FINISHED and not watcher.saved:
            watcher.save(result.run_dir, result.run_id)
    finally:
        registry.close()
        close = getattr(inner, "close", None)
        if close is not None:  # a real-time rig: stop rig-sim, release the loop
            close()
    print(f"run {result.run_id}: {result.status}; {len(result.ran)} steps run, "
          f"{len(result.skipped)} skipped; {result.run_dir}")
    if result.status == RunState.ABORTED:
        print(f"aborted: {result.reason}\nresume with: "
              f"{shlex.join(resume_argv(args, result.run_id, command))}", file=sys.stderr)
        return 1
    return 0


# -- helpers ---------------------------------------------------------------------------------------


def resume_argv(args: argparse.Namespace, run_id: str,
                command: tuple[str, ...] = ("protocol", "run")) -> list[str]:
    """The command that continues run ``run_id``: every flag the run was started with that is
    not its default (the rig, the time scale, the preparation, the coupling), then
    ``--resume``."""
    argv = ["hilctl", *command, args.file]
    for action in args.parser._actions:
        value = getattr(args, action.dest, None)
        if not action.option_strings or action.dest in ("help", "resume") \
                or value == action.default:
            continue
        flag = action.option_strings[-1]
        argv += [flag] if isinstance(action, argparse._StoreTrueAction) else [flag, str(value)]
    return [*argv, "--resume", run_id]


def _close_run(registry: Registry, schedule: Schedule, run_id: str, status: RecordStatus,
               error: str | None) -> None:
    if registry.get_protocol_run(run_id) is None:  # a run of rests only has no step rows
        registry.create_protocol_run(run_id, schedule.loaded.protocol.metadata.name,
                                     schedule.loaded.sha256)
    registry.set_protocol_run(run_id, status, error)


def resolve(name: str) -> LoadedProtocol:
    """A file path, or the name of a shipped protocol."""
    path = Path(name)
    if not path.exists() and (LIBRARY / f"{name}.yaml").exists():
        path = LIBRARY / f"{name}.yaml"
    return load_protocol(path)


def load_limits(path: Path | None) -> RigLimits:
    if path is None:
        return RigLimits()
    try:
        data = load_yaml(read_input(path, "--limits", MAX_PROTOCOL_BYTES), f"--limits {path}")
        return RigLimits.model_validate(data or {})
    except ValidationError as exc:
        raise ProtocolError(str(path), describe_errors(exc)) from exc


class _ProgressBar:
    """The run's bar over its planned seconds: step i of n and its kind, the trial or the rest's
    countdown, and the time left (tqdm's estimate). A ticker thread redraws it every second, so
    a rest counts down and a long trial moves between the runner's reports; on a pipe it is
    not shown at all."""

    def __init__(self, schedule: Schedule, time_scale: float) -> None:
        from hilctl.commands.progress import terminal_bar

        self._schedule, self._time_scale = schedule, time_scale
        self._bar = terminal_bar(
            total=round(schedule.total_duration_s, 1), unit="s",
            bar_format="{desc} {percentage:3.0f}%|{bar}| {n:.0f}/{total:.0f} planned s "
                       "[{elapsed}<{remaining}]{postfix}")
        self._lock = threading.Lock()
        self._now: Progress | None = None
        self._since = time.monotonic()
        self._stop = threading.Event()
        self._ticker = threading.Thread(target=self._tick, name="progress", daemon=True)
        if not self._bar.disable:
            self._ticker.start()

    def update(self, p: Progress) -> None:
        with self._lock:
            self._now, self._since = p, time.monotonic()
            self._draw()

    def _draw(self) -> None:
        p = self._now
        if p is None:
            return
        if p.state in (RunState.FINISHED, RunState.ABORTED):
            self._bar.set_description_str(p.state, refresh=False)
            self._bar.set_postfix_str(p.message, refresh=False)
            self._bar.n = round(p.planned_done_s, 1)
            self._bar.refresh()
            return
        step = self._schedule.steps[p.step_index]
        self._bar.set_description_str(f"step {p.step_index + 1}/{p.n_steps} {p.kind}",
                                      refresh=False)
        done_s = p.planned_done_s
        if p.state == RunState.RUNNING:
            elapsed_s = time.monotonic() - self._since
            if p.kind == "rest":
                wait_s = step.duration_s / self._time_scale
                self._bar.set_postfix_str(f"rest {max(0.0, wait_s - elapsed_s):.0f} s left",
                                          refresh=False)
                done_s += min(step.duration_s, elapsed_s * self._time_scale)
            else:
                what = getattr(step, "label", None) or step.source
                self._bar.set_postfix_str(f"{what}, {elapsed_s:.0f} s in", refresh=False)
        self._bar.n = round(done_s, 1)
        self._bar.refresh()

    def _tick(self) -> None:
        while not self._stop.wait(1.0):
            with self._lock:
                self._draw()

    def __enter__(self) -> _ProgressBar:
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        if self._ticker.is_alive():
            self._ticker.join()
        self._bar.close()
