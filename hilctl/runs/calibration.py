"""Calibrations as data: what a stimulation-calibration run measured, kept and looked up.

A protocol run whose steps include a twitch, a force–frequency sweep and an amplitude sweep (the
shipped ``stimulation_calibration``) yields a :class:`~hilctl.virtual_env.stimulation.Calibration`:
the twitch's timing and peak, the force–frequency curve (plateau and ripple per rate), the
recruitment curve (force per amplitude) and the preparation model fitted to them. It is written
as ``calibration.json`` in the run's directory and stored in the registry; a trial names it by
run id or file (``--calibration``) and logs the stimulation map it made of it.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from hilctl.errors import UserError
from hilctl.input_files import MAX_CALIBRATION_BYTES, InputFileError, read_input
from hilctl.protocols.plan import PlannedIsometric, PlannedTrial, Schedule, expand
from hilctl.protocols.runner import Progress, RunState, StepOutcome
from hilctl.registry import Registry, now_iso
from hilctl.runtime.rigs import bench_file
from hilctl.virtual_env.calibration_data import default_calibration
from hilctl.virtual_env.params import describe_validation_error
from hilctl.virtual_env.preparation_fit import fit_preparation
from hilctl.virtual_env.stimulation import (
    Calibration,
    ForceFrequencyPoint,
    RecruitmentPoint,
    StimCode,
    StimulationMap,
    TwitchFigures,
)

CALIBRATION_FILE = "calibration.json"
#: The protocol that makes one, named in every refusal for want of a calibration.
CALIBRATION_PROTOCOL = "stimulation_calibration"


def calibration_from_run(schedule: Schedule, records: list[dict[str, Any]], run_id: str,
                         rig: str, fit: bool = True) -> Calibration | None:
    """The calibration a run's completed steps make, or None if they make none (no twitch,
    force–frequency and amplitude sweep among them). The last attempt of each step counts."""
    metrics: dict[int, dict[str, Any]] = {}
    for record in records:
        if record["event"] == "step_completed" and record.get("status") == StepOutcome.COMPLETED:
            metrics[int(record["index"])] = record.get("metrics") or {}
    twitch: TwitchFigures | None = None
    rates: list[ForceFrequencyPoint] = []
    amplitudes: list[RecruitmentPoint] = []
    amplitude_v, width_ms, recruit_rate = 10.0, 0.2, 0.0
    for step in schedule.steps:
        m = metrics.get(step.index)
        if not isinstance(step, PlannedIsometric) or m is None:
            continue
        width_ms = step.pulse_width_ms or width_ms
        if "amplitudes_v[" in step.path_of("amplitude_v"):
            force = m.get("plateau_force_n", m.get("peak_force_n", 0.0)) if step.rate_pps \
                else m.get("peak_force_n", 0.0)
            amplitudes.append(RecruitmentPoint(amplitude_v=step.amplitude_v,
                                               force_n=max(0.0, _finite(force, "force_n"))))
            recruit_rate = step.rate_pps or recruit_rate
        elif step.rate_pps and "rates_pps[" in step.path_of("rate_pps"):
            rates.append(ForceFrequencyPoint(
                rate_pps=step.rate_pps,
                plateau_force_n=max(0.0, _finite(m.get("plateau_force_n"), "plateau_force_n")),
                ripple=_finite(m.get("ripple"), "ripple")))
            amplitude_v = step.amplitude_v or amplitude_v
        elif step.kind == "twitch" and twitch is None:
            twitch = TwitchFigures(
                time_to_peak_s=_finite(m.get("time_to_peak_s"), "time_to_peak_s"),
                half_relaxation_s=_finite(m.get("half_relaxation_s"), "half_relaxation_s"),
                peak_force_n=max(0.0, _finite(m.get("peak_force_n"), "peak_force_n")),
                rise_time_s=_optional(m.get("rise_time_s")))
    if twitch is None or len(rates) < 2 or len(amplitudes) < 2:
        return None
    calibration = Calibration(
        run_id=run_id, created=now_iso(), rig=rig, pulse_width_us=round(width_ms * 1e3),
        amplitude_v=amplitude_v, twitch=twitch,
        force_frequency=sorted(rates, key=lambda p: p.rate_pps),
        recruitment=sorted(amplitudes, key=lambda p: p.amplitude_v),
        recruitment_rate_pps=recruit_rate or rates[-1].rate_pps)
    if fit:
        calibration = calibration.model_copy(update={"model_fit": fit_preparation(calibration)})
    return calibration


def uncalibrated_bench(rig: str, stimulation: StimulationMap) -> str | None:
    """Why a hopping trial on ``rig`` must not start with ``stimulation``, or None. A bench's
    preparation is not the simulated one: its trials need its own calibration (its isometric
    calibration steps do not, which is how it gets one)."""
    if bench_file(rig) is None or stimulation.calibration_id != default_calibration().run_id:
        return None
    return (f"--rig {rig}: a bench trial needs the calibration of its preparation "
            f"(--calibration RUN_ID|FILE, or [stimulation] calibration in the rig file); make "
            f"one with 'hilctl protocol run {CALIBRATION_PROTOCOL} --rig {rig}'")


def _finite(value: Any, name: str) -> float:
    if not isinstance(value, int | float) or not math.isfinite(value):
        raise UserError(f"calibration: {name} = {value!r} was not measured (the contraction did "
                        f"not reach the level); check the nerve contact and run "
                        f"{CALIBRATION_PROTOCOL} again")
    return float(value)


def _optional(value: Any) -> float | None:
    """A figure the fit can go without: None where the contraction did not give it (a journal
    written before the protocol measured it), rather than refusing the calibration."""
    return float(value) if isinstance(value, int | float) and math.isfinite(value) else None


def keep_run_calibration(schedule: Schedule, run_dir: Path, run_id: str, rig: str,
                         registry: Registry) -> tuple[Calibration, Path] | None:
    """The calibration a finished run's journal makes, saved (file and registry row), with
    its file; None if the run made none."""
    from hilctl.protocols.runner import JOURNAL, Journal

    calibration = calibration_from_run(schedule, Journal(run_dir / JOURNAL).records(), run_id,
                                       rig)
    if calibration is None:
        return None
    return calibration, save_calibration(calibration, run_dir, registry)


def save_calibration(calibration: Calibration, run_dir: Path, registry: Registry) -> Path:
    """Write ``calibration.json`` in the run directory and store it in the registry."""
    path = run_dir / CALIBRATION_FILE
    path.write_text(calibration.model_dump_json(indent=2) + "\n")
    registry.put_calibration(calibration.run_id, calibration.created,
                             calibration.model_dump(mode="json"))
    return path


def parse_calibration(data: Any, source: str) -> Calibration:
    """A calibration from decoded JSON; every problem named with its field and value."""
    try:
        return Calibration.model_validate(data)
    except ValidationError as exc:
        raise UserError(f"{source}: not a valid calibration:\n"
                        + describe_validation_error(exc, (Calibration,))) from None


def load_calibration_file(path: Path) -> Calibration:
    try:
        data = json.loads(read_input(path, "calibration", MAX_CALIBRATION_BYTES))
    except InputFileError as exc:
        raise UserError(str(exc)) from None
    except (ValueError, UnicodeDecodeError) as exc:
        raise UserError(f"{path}: not a calibration file (not JSON: {exc})") from None
    return parse_calibration(data, str(path))


def resolve_calibration(ref: str | None, data_dir: Path) -> Calibration:
    """``ref`` as a file, else a run id in ``data_dir``'s registry; None: the latest there.

    Anything but a directory standing at ``ref`` is taken as the file meant (and a FIFO or a
    device refused as such, not looked up as a run id); a directory may be a run's own."""
    if ref is not None and (_names_a_file(ref) or ref.endswith(".json")):
        return load_calibration_file(Path(ref))
    registry_path = data_dir / "registry.sqlite"
    found = None
    if registry_path.is_file():
        registry = Registry(registry_path)
        try:
            found = (registry.get_calibration(ref) if ref is not None
                     else next(iter(registry.calibrations()), None))
        finally:
            registry.close()
    if found is None:
        what = f"no calibration {ref!r}" if ref is not None else "no calibration"
        raise UserError(f"--calibration: {what} in {registry_path} (make one with 'hilctl "
                        f"protocol run {CALIBRATION_PROTOCOL} --data-dir {data_dir}')")
    return parse_calibration(found, f"calibration {found.get('run_id', ref)!r}")


def _names_a_file(ref: str) -> bool:
    return os.path.lexists(ref) and not os.path.isdir(ref)


def list_calibrations(data_dir: Path) -> list[Calibration]:
    registry_path = data_dir / "registry.sqlite"
    if not registry_path.is_file():
        return []
    registry = Registry(registry_path)
    try:
        return [parse_calibration(c, f"calibration {c.get('run_id')!r}")
                for c in registry.calibrations()]
    finally:
        registry.close()


def write_default_calibration() -> Calibration:
    """Make the default preparation's calibration again (the offline rig, seed 0) and write it
    where the simulated rigs read it: after a change to the preparation model."""
    import tempfile

    from hilctl.commands.protocol import resolve
    from hilctl.protocols.runner import JOURNAL, Journal, ProtocolRunner
    from hilctl.runs.offline_executor import OfflineExecutor
    from hilctl.virtual_env.calibration_data import DEFAULT_CALIBRATION_ID, DEFAULT_CALIBRATION_PATH

    schedule = expand(resolve(CALIBRATION_PROTOCOL))
    with tempfile.TemporaryDirectory() as runs:
        result = ProtocolRunner(schedule, OfflineExecutor(seed=0, sleep=lambda _s: None),
                                runs, time_scale=1.0).run()
        records = Journal(result.run_dir / JOURNAL).records()
    calibration = calibration_from_run(schedule, records, DEFAULT_CALIBRATION_ID, "offline")
    assert calibration is not None
    calibration = calibration.model_copy(update={"created": "2026-12-17T00:00:00+00:00"})
    DEFAULT_CALIBRATION_PATH.write_text(calibration.model_dump_json(indent=2) + "\n")
    return calibration


class CalibrationWatcher:
    """A protocol that calibrates the stimulation and then runs trials: once its last
    calibration sweep is done, the calibration is made and saved, and the run's later trials
    use it on an executor that can change its stimulation map (``use_stimulation``: the
    real-time rigs, the service's loop). ``report`` is told what was made and used, and
    ``on_calibration`` is given it (a study predicts its later trials from it)."""

    def __init__(self, schedule: Schedule, runs_dir: Path, executor: object, registry: Registry,
                 rig: str, code: StimCode, report: Callable[[str], None] = print,
                 on_calibration: Callable[[Calibration], None] | None = None) -> None:
        self.schedule, self.runs_dir, self.executor = schedule, runs_dir, executor
        self.registry, self.rig, self.code, self.report = registry, rig, code, report
        self.on_calibration = on_calibration
        sweeps = [s.index for s in schedule.steps if isinstance(s, PlannedIsometric)
                  and ("amplitudes_v[" in s.path_of("amplitude_v")
                       or "rates_pps[" in s.path_of("rate_pps"))]
        self.last_index = max(sweeps, default=None)
        self.trials_after = self.last_index is not None and any(
            isinstance(s, PlannedTrial) and s.index > self.last_index for s in schedule.steps)
        self.saved = False

    def update(self, p: Progress) -> None:
        """The runner's progress hook: acts once the last calibration sweep is done."""
        if self.saved or p.state != RunState.DONE or p.step_index != self.last_index:
            return
        calibration = self.save(self.runs_dir / p.run_id, p.run_id)
        if calibration is not None and self.on_calibration is not None:
            self.on_calibration(calibration)
        use = getattr(self.executor, "use_stimulation", None)
        if calibration is not None and self.trials_after and use is not None:
            use(calibration.stimulation_map(self.code))
            self.report(f"the run's trials use calibration {calibration.run_id} "
                        f"({self.code.value} code)")

    def save(self, run_dir: Path, run_id: str) -> Calibration | None:
        """The calibration the run's journal makes, saved (file and registry row) and reported;
        None if it made none."""
        kept = keep_run_calibration(self.schedule, run_dir, run_id, self.rig, self.registry)
        if kept is None:
            return None
        self.saved = True
        calibration, path = kept
        t, fused = calibration.twitch, calibration.force_frequency[-1]
        fit = calibration.model_fit
        self.report(f"calibration {run_id}: twitch peak {t.peak_force_n:.3f} N at "
                    f"{t.time_to_peak_s * 1e3:.1f} ms; fused {fused.plateau_force_n:.3f} N "
                    f"at {fused.rate_pps:g} pps"
                    + (f"; model fit RMS {fit.rms_error_n * 1e3:.1f} mN" if fit else "")
                    + f"; {path}")
        return calibration
