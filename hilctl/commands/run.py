"""``hilctl run``: one trial at 2 kHz on the simulated rig or a bench, recorded to MCAP."""

from __future__ import annotations

import argparse
import json
import time
import uuid
from functools import partial
from pathlib import Path

from pydantic import Field, ValidationError

from hilctl.commands.simulate import add_trial_arguments, trial_from_args
from hilctl.drivers.config import StimulationConfig, load_rig_config
from hilctl.drivers.interfaces import DriverError
from hilctl.drivers.rig import open_rig
from hilctl.drivers.sim.faults import FaultSpec
from hilctl.errors import RigStartError, UserError
from hilctl.output_paths import socket_path, trial_file
from hilctl.runtime.command_handlers import serve_command
from hilctl.runtime.command_socket import CommandServer
from hilctl.runtime.daemon import LoopSettings
from hilctl.runtime.hop_trend import trend_words
from hilctl.runtime.interfaces import RecordSink
from hilctl.runtime.manager import LoopRuntime
from hilctl.runtime.recorded import run_recorded
from hilctl.runtime.rigs import (
    DEFAULT_SIM_PROTOCOL,
    DEFAULT_SIM_TRANSPORT,
    LOCKSTEP,
    SIM_PROTOCOLS,
    SIM_TRANSPORTS,
    bench_file,
    lockstep_rig,
    rig_configuration,
)
from hilctl.runtime.rt import VirtualClock
from hilctl.runtime.safety import (
    OverrunMode,
    SafetyLimits,
    fault_text,
    with_fault_words,
    without_words,
)
from hilctl.runtime.status import TrialStatus, TrialSummary
from hilctl.runtime.timing import TickTimes
from hilctl.virtual_env.calibration_data import default_calibration
from hilctl.virtual_env.hil import (
    CouplingParams,
    SeriesElastic,
    VirtualCoupling,
    vcm_zero_defaults_mm,
)
from hilctl.virtual_env.params import Trial, describe_validation_error
from hilctl.virtual_env.stimulation import DEFAULT_STIM_CODE, StimCode, StimulationMap


def configure(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Run one trial at 2 kHz on the simulated rig (--rig sim starts hilctl "
        "rig-sim) or a bench (--rig CONFIG.toml), recorded to one MCAP file.")
    add_trial_arguments(p)
    add_rig_arguments(p)
    p.add_argument("--out", type=trial_file, metavar="TRIAL.mcap",
                   help="the trial's file (default hilctl-trial-<time>.mcap here)")
    p.add_argument("--control-socket", type=socket_path, metavar="PATH",
                   help="accept live commands (set_params, estop, stop_trial, status) here")
    p.add_argument("--json", action="store_true", help="print the timing summary as JSON")
    p.set_defaults(run=run)


def add_coupling_arguments(p: argparse.ArgumentParser) -> None:
    """How controller outputs become rig commands (:class:`CouplingParams`)."""
    p.add_argument("--series-elastic", choices=[m.value for m in SeriesElastic],
                   default=SeriesElastic.PHYSICAL.value,
                   help="tendon on the rig (physical) or in software (virtual, the thesis split)")
    p.add_argument("--virtual-coupling", choices=[m.value for m in VirtualCoupling],
                   default=VirtualCoupling.EXPLICIT.value,
                   help="virtual tendon: l_se of the force (explicit) or the implicit solve "
                        "(docs/design/model.md §8; default %(default)s)")
    p.add_argument("--force-lowpass-hz", type=float, default=0.0, metavar="HZ",
                   help="low-pass on the force feeding the explicit virtual tendon (0 = off)")
    p.add_argument("--servo-lead-ms", type=float, default=CouplingParams().servo_lead_ms,
                   metavar="MS", help="implicit coupling's lead for the servo lag "
                                      "(default %(default)g)")
    p.add_argument("--vcm-zero-mm", type=float, default=None, metavar="MM",
                   help=f"muscle length at VCM position 0 (default {vcm_zero_defaults_mm()})")
    p.add_argument("--stim-code", choices=[c.value for c in StimCode], default=None,
                   help="how u becomes pulses: rate (frequency, linearised by the calibration's "
                        "force-frequency curve) or recruitment (fused rate, amplitude through "
                        f"its recruitment curve); default the rig file's [stimulation] code, "
                        f"else {DEFAULT_STIM_CODE.value}")
    p.add_argument("--calibration", metavar="RUN_ID|FILE",
                   help="the preparation's stimulation calibration (a run id in --data-dir's "
                        "registry, or a calibration.json); default on a simulated rig: its "
                        "default preparation's")
    p.add_argument("--stimulation-map", help=argparse.SUPPRESS)  # a parent's map, whole


def coupling_argv(coupling: CouplingParams) -> list[str]:
    """The command-line form of ``coupling``, for the processes a command starts."""
    return ["--series-elastic", coupling.series_elastic.value,
            "--virtual-coupling", coupling.virtual_coupling.value,
            "--force-lowpass-hz", repr(coupling.force_lowpass_hz),
            "--servo-lead-ms", repr(coupling.servo_lead_ms),
            "--vcm-zero-mm", repr(coupling.zero_m * 1e3),
            "--stimulation-map", coupling.stimulation.model_dump_json()]


def add_rig_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rig", default="sim", metavar="sim|lockstep|CONFIG.toml",
                   help="'sim' starts the simulated rig (real time); 'lockstep' runs it in this "
                        "process on a virtual clock (deterministic, faster than real time); "
                        "otherwise a bench configuration file")
    p.add_argument("--seed", type=int, default=0,
                   help="the simulated rig's preparation and noise (default 0: the default "
                        "preparation)")
    p.add_argument("--faults", default="", metavar="SPEC", help="simulated rig's fault injection")
    p.add_argument("--sim-transport", choices=SIM_TRANSPORTS, default=DEFAULT_SIM_TRANSPORT,
                   help="what carries the simulated rig's links: pseudo-terminals, loopback "
                        "TCP or Unix sockets (default %(default)s; docs/reference/rig-sim.md)")
    p.add_argument("--protocol", choices=SIM_PROTOCOLS, default=DEFAULT_SIM_PROTOCOL,
                   help="what the simulated rig (sim, lockstep) speaks: hilctl's own frames, or "
                        "CANopen slaves (a CiA 402 drive, a CiA 401 I/O module) (default "
                        "%(default)s)")
    add_coupling_arguments(p)
    p.add_argument("--overrun-policy", choices=[m.value for m in OverrunMode],
                   default=OverrunMode.ALLOW.value, help="what a missed deadline does")
    p.add_argument("--allowed-overruns", type=int, default=SafetyLimits().allowed_overruns,
                   help="overruns allowed per window with --overrun-policy allow")
    p.add_argument("--sample-timeout-ticks", type=int, default=None, metavar="N",
                   help="ticks without a load-cell sample before a sensor fault "
                        "(default: the rig configuration's; 100 on the simulated rig)")
    p.add_argument("--no-realtime", action="store_true",
                   help="do not ask for SCHED_FIFO, affinity and mlockall")
    add_loop_timing_arguments(p)


#: The real-time loop's timing switches: (flag, ``args`` attribute, help).
_LOOP_TIMING_FLAGS = (
    ("--no-phase-lock", "no_phase_lock",
     "do not lock the tick's phase onto the rig's sample clock before a trial"),
    ("--keep-cpu-awake", "keep_cpu_awake",
     "during a trial, keep the loop's CPU (and the simulated rig's) from idling: a SCHED_IDLE "
     "spinner; for VM guests whose idle vCPUs wake late"),
    ("--share-cpu", "share_cpu",
     "during a trial, let other tasks run on the loop's CPU (by default they are moved off it "
     "for the trial and back after, as 'tuna --isolate' does; docs/reliability.md)"),
)


def add_loop_timing_arguments(p: argparse.ArgumentParser) -> None:
    for flag, _, help_text in _LOOP_TIMING_FLAGS:
        p.add_argument(flag, action="store_true", help=help_text)


def loop_timing_argv(args: argparse.Namespace) -> list[str]:
    """The timing switches set in ``args``, for a ``hilctl run`` a command starts."""
    return [flag for flag, attr, _ in _LOOP_TIMING_FLAGS if getattr(args, attr)]


def coupling_from_args(args: argparse.Namespace) -> CouplingParams:
    return CouplingParams(
        series_elastic=args.series_elastic, virtual_coupling=args.virtual_coupling,
        force_lowpass_hz=args.force_lowpass_hz, servo_lead_ms=args.servo_lead_ms,
        vcm_zero_m=None if args.vcm_zero_mm is None else args.vcm_zero_mm * 1e-3,
        stimulation=stimulation_from_args(args))


def stimulation_from_args(args: argparse.Namespace) -> StimulationMap:
    """The map a trial's stimulation code uses: a parent's (whole), the named calibration's,
    or the default preparation's."""
    if getattr(args, "stimulation_map", None):
        try:
            return StimulationMap.model_validate_json(args.stimulation_map)
        except ValidationError as exc:
            raise UserError(describe_validation_error(exc, (StimulationMap,))) from None
    section = _rig_stimulation(getattr(args, "rig", "sim"))
    code = StimCode(args.stim_code or section.code or DEFAULT_STIM_CODE)
    calibration = args.calibration or section.calibration
    if calibration is None:
        return default_calibration().stimulation_map(code)
    from hilctl.runs.calibration import resolve_calibration

    data_dir = Path(getattr(args, "data_dir", None) or "data")
    return resolve_calibration(calibration, data_dir).stimulation_map(code)


def _rig_stimulation(rig: str | None) -> StimulationConfig:
    """The ``[stimulation]`` section of a bench's rig file (empty for the simulated rigs)."""
    path = bench_file(rig)
    return StimulationConfig() if path is None else load_rig_config(path).stimulation


def require_calibration(rig: str, coupling: CouplingParams) -> None:
    """A bench's preparation is not the simulated one: its trials need its own calibration."""
    from hilctl.runs.calibration import uncalibrated_bench

    problem = uncalibrated_bench(rig, coupling.stimulation)
    if problem is not None:
        raise UserError(problem)


def limits_from_args(args: argparse.Namespace) -> SafetyLimits:
    return SafetyLimits(overrun_mode=args.overrun_policy, allowed_overruns=args.allowed_overruns)


class RealtimeRunOptions(LoopSettings):
    """How :func:`run_realtime_trial` runs a trial: the rig and the loop, and the optional
    command socket of a single trial. Built once from the flags
    (:func:`realtime_options_from_args`)."""

    control_socket: Path | None = Field(None, description="accept live commands here")


def loop_settings_from_args(args: argparse.Namespace) -> LoopSettings:
    """The rig and loop flags that ``hilctl run``, ``hilctl bench loop`` and ``hilctl loop``
    share."""
    return LoopSettings(
        rig=args.rig, coupling=coupling_from_args(args), limits=limits_from_args(args),
        seed=args.seed, faults=args.faults, realtime=not args.no_realtime,
        sample_timeout_ticks=args.sample_timeout_ticks, lock_phase=not args.no_phase_lock,
        keep_cpu_awake=args.keep_cpu_awake, shield_cpu=not args.share_cpu,
        sim_transport=args.sim_transport, sim_protocol=args.protocol)


def realtime_options_from_args(args: argparse.Namespace) -> RealtimeRunOptions:
    """The options of ``hilctl run`` (and ``hilctl bench loop``) from its parsed flags."""
    return RealtimeRunOptions(
        **dict(loop_settings_from_args(args)),
        control_socket=Path(args.control_socket) if args.control_socket else None)


def run_realtime_trial(trial: Trial, options: RealtimeRunOptions, out: Path | None
                       ) -> TrialSummary:
    """Start the rig, the loop and the recorder; run ``trial``; stop everything.

    ``out=None`` runs the loop alone, unrecorded (the benchmark's baseline condition).
    """
    coupling, limits = options.coupling, options.limits
    require_calibration(options.rig, coupling)
    if options.rig == LOCKSTEP:
        return _run_lockstep_trial(trial, options, out)
    with rig_configuration(options.rig, coupling, options.seed, options.faults,
                           options.sample_timeout_ticks, options.keep_cpu_awake,
                           options.sim_transport, options.sim_protocol) as (config, rig_meta):
        try:
            rig = open_rig(config)
        except DriverError as exc:
            raise UserError(str(exc)) from None
        runtime = LoopRuntime(rig, coupling, limits, trial.params.dt_s,
                              realtime=options.realtime, lock_phase=options.lock_phase,
                              keep_cpu_awake=options.keep_cpu_awake,
                              shield_cpu=options.shield_cpu)
        server = None
        try:
            try:
                configure_rig(runtime)
            except RigStartError as exc:
                if out is None:
                    raise
                return record_start_failure(runtime, trial, rig_meta, "realtime", out, exc)
            if options.control_socket is not None:
                server = CommandServer(options.control_socket, partial(serve_command, runtime))
                runtime.idle_hook = server.poll
            if out is None:
                return runtime.run_trial(trial, None)
            metadata = _named_metadata(runtime, trial, rig_meta, "realtime")
            summary = run_recorded(out, metadata, trial.params.dt_s,
                                   partial(runtime.run_trial, trial))
        finally:
            if server is not None:
                server.close()
            runtime.close()
    return summary


def configure_rig(runtime: LoopRuntime) -> None:
    """Configure the rig, a device that does not answer being a :class:`RigStartError`: a
    stimulator whose link corrupts its replies ended ``hilctl run`` in a traceback."""
    try:
        runtime.configure()
    except DriverError as exc:
        raise RigStartError(f"the rig did not start: {exc}; no tick ran") from None


def record_start_failure(runtime: LoopRuntime, trial: Trial, rig_meta: dict, mode: str,
                         out: Path, error: RigStartError) -> TrialSummary:
    """The trial file of a trial whose rig did not start: its metadata, a ``fault`` event at
    tick 0 (``rig_start``, naming the device that did not answer) and the END of a failed trial
    of no ticks. The attempt is kept like any trial: the file says what was tried and why it
    did not run."""
    fault = with_fault_words({"tick": 0, "reason": "rig_start", "driver_faults": 0,
                              "detail": str(error)})

    def record(sink: RecordSink) -> TrialSummary:
        sink.push_event({"tick": 0, "kind": "fault", "detail": without_words(fault)})  # the
        # file's writer puts the words back (a ring slot has no room for them)
        sink.push_end({"tick": 0, "status": TrialStatus.FAILED.value, "overruns": 0,
                       "faults": 1, "ring_drops": 0})
        return TrialSummary(faults=[fault], status=TrialStatus.FAILED,
                            timing=TickTimes(0).summary())

    return run_recorded(out, _named_metadata(runtime, trial, rig_meta, mode), trial.params.dt_s,
                        record)


def _named_metadata(runtime: LoopRuntime, trial: Trial, rig_meta: dict, mode: str
                    ) -> dict[str, dict]:
    """The trial file's metadata, with a fresh trial id: no registry names a CLI trial, and
    every file must be told apart from every other (docs/reference/mcap.md)."""
    metadata = runtime.trial_metadata(trial, rig_meta, mode)
    metadata["hilctl.trial"]["trial_id"] = uuid.uuid4().hex
    return metadata


def _run_lockstep_trial(trial: Trial, options: RealtimeRunOptions, out: Path | None
                        ) -> TrialSummary:
    """The rig emulator in this process, one rig tick per loop tick on a virtual clock: the
    same drivers, codecs and loop as ``--rig sim``, deterministic and faster than real time
    (rehearsal, studies)."""
    try:
        faults = FaultSpec.parse(options.faults)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    rig, rig_meta = lockstep_rig(options.coupling, options.seed, faults,
                                 protocol=options.sim_protocol)
    runtime = LoopRuntime(rig, options.coupling, options.limits, trial.params.dt_s,
                          realtime=False, clock=VirtualClock())
    try:
        try:
            configure_rig(runtime)
        except RigStartError as exc:
            if out is None:
                raise
            return record_start_failure(runtime, trial, rig_meta, "lockstep", out, exc)
        if out is None:
            return runtime.run_trial(trial, None)
        metadata = _named_metadata(runtime, trial, rig_meta, "lockstep")
        return run_recorded(out, metadata, trial.params.dt_s, partial(runtime.run_trial, trial),
                            lockstep=True)
    finally:
        runtime.close()


def run(args: argparse.Namespace) -> int:
    trial = trial_from_args(args)
    out = args.out or trial_file(time.strftime("hilctl-trial-%Y%m%d-%H%M%S.mcap"))
    summary = run_realtime_trial(trial, realtime_options_from_args(args), out)
    result = summary.as_json(str(out))
    if args.json:
        print(json.dumps(result))
    else:
        late, tet = result["lateness_us"], result["tet_us"]
        print(f"{summary.status}: {summary.ticks} ticks, {summary.overruns} overruns, "
              f"{summary.ring_drops} ring drops\n"
              + "".join(f"  fault at tick {f['tick']}: {fault_text(f)}\n" for f in summary.faults)
              + (f"  hops        {trend_words(summary.hop_trend)}\n" if summary.hop_trend else "")
              + f"  lateness µs p50 {late['p50']:.1f} p99 {late['p99']:.1f} "
              f"p99.9 {late['p999']:.1f} max {late['max']:.1f}\n"
              f"  TET µs      p50 {tet['p50']:.1f} p99 {tet['p99']:.1f} "
              f"p99.9 {tet['p999']:.1f} max {tet['max']:.1f}\n"
              f"  wrote {out.resolve()}")
        for fault in summary.faults:
            print(f"  fault at tick {fault['tick']}: {fault['reason']}"
                  + (f": {fault['detail']}" if "detail" in fault else ""))
            if "recover" in fault:
                print(f"  {fault['file']}: run `{fault['recover']}`")
    return 0 if summary.status in (TrialStatus.DONE, TrialStatus.COLLAPSED) else 1
