"""NWB (Neurodata Without Borders, via pynwb): a trial, or a protocol run's trials, as one
session file that DANDI accepts and ``nwbinspector`` passes.

Where each tick field goes is :data:`SERIES`, one row a field, so every field of the record is
in the file: the measurements under ``acquisition`` (force, the encoder's length, the commanded
length, the load cell's counts), the virtual leg and the controller's u in the ``behavior``
processing module, the loop's own columns in ``loop``. The stimulus pulses and the trial's
events are events tables; the trials table has a row per trial; the calibration is the
``calibration`` processing module. Every series holds the logged values unchanged (float64 as
logged, the encoder's µm with a conversion), so what pynwb reads back is the MCAP's, bit for
bit.

The ticks stream: each batch is appended to a staging HDF5 file as it is decoded, and the NWB
file's datasets are copied from it (HDF5 to HDF5, in C), so memory holds one batch. One trial
is a regular series (a starting time and the tick rate); a run's trials, apart in time, share
one series of timestamps.
"""

from __future__ import annotations

import json
import math
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import h5py
import numpy as np
from hdmf.backends.hdf5.h5_utils import H5DataIO
from pynwb import NWBHDF5IO, NWBFile, TimeSeries
from pynwb.core import DynamicTable
from pynwb.event import EventsTable
from pynwb.file import Subject

from hilctl.export.calibration import trial_calibration
from hilctl.export.session import Session
from hilctl.export.trial_stream import StreamedTrial, stream_all
from hilctl.json_values import json_safe
from hilctl.recording.trial_log import TIME_METADATA, read_trial_metadata
from hilctl.virtual_env.hil import CouplingParams
from hilctl.virtual_env.tick_record import FIELDS

SUFFIX = ".nwb"
SPECIES = "Rana pipiens"
#: An adult frog of unknown age: at least a year (ISO 8601, open upper bound).
DEFAULT_SUBJECT_AGE = "P1Y/"
_CHUNK_TICKS = 32768


@dataclass(frozen=True)
class Series:
    """One tick field as an NWB TimeSeries: where, under which name, in which unit."""

    field: str
    place: str  # "acquisition", or the processing module's name
    name: str
    unit: str
    conversion: float = 1.0


#: Every tick field, where it goes in the NWB file. The encoder's offset (its zero's muscle
#: length) and the load cell's calibration come from the rig's metadata.
SERIES: tuple[Series, ...] = (
    Series("force_n", "acquisition", "force", "N"),
    Series("encoder_um", "acquisition", "encoder_length", "m", 1e-6),
    Series("l_cmd_m", "acquisition", "commanded_length", "m"),
    Series("force_raw_counts", "acquisition", "load_cell_counts", "N"),
    Series("y_m", "behavior", "virtual_leg_height", "m"),
    Series("ydot_m_per_s", "behavior", "virtual_leg_velocity", "m/s"),
    Series("phase", "behavior", "virtual_leg_phase", "n.a."),
    Series("stim", "behavior", "controller_u", "n.a."),
    Series("activation", "behavior", "muscle_activation", "n.a."),
    Series("l_mtc_m", "behavior", "virtual_muscle_tendon_length", "m"),
    Series("l_ce_m", "behavior", "fibre_length", "m"),
    Series("tick", "loop", "tick", "n.a."),
    Series("time_s", "loop", "nominal_time", "s"),
    Series("model_time_s", "loop", "model_time", "s"),
    Series("actual_time_s", "loop", "wake_time", "s"),
    Series("lateness_us", "loop", "wake_lateness", "s", 1e-6),
    Series("tet_us", "loop", "tick_execution_time", "s", 1e-6),
    Series("pulse", "loop", "pulse_triggered", "n.a."),
    Series("pulse_amplitude_v", "loop", "pulse_amplitude", "V"),
    Series("fault_bits", "loop", "fault_bits", "n.a."),
    Series("lag_ticks", "loop", "lag_ticks", "n.a."),
)
assert {s.field for s in SERIES} == set(FIELDS), "every tick field has its place in NWB"

_MODULES = {
    "behavior": "the virtual hopping leg the muscle drives and the controller's output u "
                "(docs/design/model.md)",
    "loop": "the 2 kHz loop's own record of each tick: its times, timing, pulses and faults",
    "calibration": "the stimulation calibration the trials ran with: twitch, force-frequency "
                   "and recruitment curves, the fitted preparation model",
}
_TRIAL_COLUMNS = {
    "trial_id": "hilctl's trial id",
    "gain": "normalised feedback gain G_n",
    "offset": "stimulation offset in [0, 1]",
    "delay_ms": "reflex delay (ms)",
    "initial_height_m": "drop height (m)",
    "status": "how the trial ended (done, failed, aborted, ...)",
    "steady_apex_m": "mean apex above landing over the last hops (m); NaN without hops",
    "hop_frequency_hz": "hops per second of model time; NaN without hops",
}


def write(paths: Sequence[Path], out: Path, session: Session, data_dir: Path
          ) -> list[StreamedTrial]:
    starts = [int(read_trial_metadata(p).get(TIME_METADATA, {}).get("start_time_ns", 0))
              for p in paths]
    session_ns = min(starts)
    with (tempfile.TemporaryDirectory(dir=out.parent, prefix=".hilctl-nwb-") as staging_dir,
          h5py.File(Path(staging_dir) / "ticks.h5", "w") as staging):
        offsets_s = [(s - session_ns) / 1e9 for s in starts]

        def take(i: int, batch: dict[str, np.ndarray]) -> None:
            if len(paths) > 1:
                batch = {**batch, "timestamps": offsets_s[i] + batch["time_s"]}
            for name, values in batch.items():
                _append(staging, name, values)

        trials = stream_all(paths, take)
        nwbfile = _session(trials, session, session_ns)
        _add_series(nwbfile, staging, trials, offsets_s[0])
        _add_events(nwbfile, trials, offsets_s)
        _add_trials(nwbfile, trials, offsets_s)
        _add_calibration(nwbfile, trial_calibration(trials[0].log.metadata, data_dir))
        with NWBHDF5IO(out, "w") as io:
            io.write(nwbfile, link_data=False)
    return trials


def _append(staging: h5py.File, name: str, values: np.ndarray) -> None:
    if name not in staging:
        staging.create_dataset(name, shape=(0,), maxshape=(None,), dtype=values.dtype,
                               chunks=(_CHUNK_TICKS,))
    dataset = staging[name]
    n = dataset.shape[0]
    dataset.resize((n + len(values),))
    dataset[n:] = values


def _session(trials: list[StreamedTrial], session: Session, session_ns: int) -> NWBFile:
    first = trials[0]
    rig = first.log.metadata.get("hilctl.rig", {})
    protocol = first.log.metadata.get("hilctl.protocol")
    identifier = protocol["run_id"] if protocol and len(trials) > 1 else first.trial_id
    described = (f"protocol run {protocol['run_id']} ({protocol['protocol_name']}), "
                 f"{len(trials)} trials" if protocol and len(trials) > 1 else
                 f"trial {first.trial_id}")
    nwbfile = NWBFile(
        session_description=session.description or (
            f"hilctl hardware-in-the-loop hopping: a frog plantaris muscle on a voice-coil "
            f"motor drives a virtual hopping leg; {described}"),
        identifier=identifier,
        session_id=identifier,
        session_start_time=datetime.fromtimestamp(session_ns / 1e9, UTC),
        experimenter=[session.experimenter] if session.experimenter else None,
        lab=session.lab, institution=session.institution,
        experiment_description="positive force feedback of a muscle's own force to its "
                               "nerve stimulation, the leg simulated at 2 kHz",
        source_script=f"hilctl {first.log.metadata.get('hilctl.software', {}).get('version')}",
        source_script_file_name="hilctl export",
    )
    seed = rig.get("seed")
    subject_id = session.subject_id or (f"simulated-preparation-seed-{seed}"
                                        if seed is not None else "preparation")
    nwbfile.subject = Subject(
        subject_id=subject_id, species=SPECIES, sex="U", age=DEFAULT_SUBJECT_AGE,
        description=("a simulated preparation (hilctl rig-sim)" if rig.get("kind") in
                     ("sim", "lockstep") or not rig else "a plantaris muscle preparation"))
    for name, description in (
            ("vcm_drive", "voice-coil motor with a 1 um magnetic encoder: sets the muscle's "
                          "length"),
            ("load_cell", "strain-gauge load cell: the muscle's force"),
            ("stimulator", "nerve stimulator: pulses on the sciatic nerve")):
        nwbfile.create_device(name=name, description=description)
    return nwbfile


def _add_series(nwbfile: NWBFile, staging: h5py.File, trials: list[StreamedTrial],
                first_offset_s: float) -> None:
    units, conversions, offsets = _sensor_scaling(trials[0].log.metadata)
    regular = len(trials) == 1
    shared: TimeSeries | None = None  # the series that holds a run's timestamps
    modules: dict[str, Any] = {}
    for s in SERIES:
        if s.field not in staging:
            continue
        timing: dict[str, Any] = (
            {"starting_time": first_offset_s, "rate": 1.0 / trials[0].dt_s} if regular else
            {"timestamps": shared or H5DataIO(staging["timestamps"], link_data=False)})
        series = TimeSeries(name=s.name,
                            description=f"{s.field}: {FIELDS[s.field][1].description}",
                            data=H5DataIO(staging[s.field], link_data=False),
                            unit=units.get(s.field, s.unit),
                            conversion=conversions.get(s.field, s.conversion),
                            offset=offsets.get(s.field, 0.0), resolution=-1.0, **timing)
        shared = shared or (None if regular else series)
        if s.place == "acquisition":
            nwbfile.add_acquisition(series)
        else:
            if s.place not in modules:
                modules[s.place] = nwbfile.create_processing_module(s.place, _MODULES[s.place])
            modules[s.place].add(series)


def _sensor_scaling(metadata: dict[str, dict[str, Any]]
                    ) -> tuple[dict[str, str], dict[str, float], dict[str, float]]:
    """Units, conversions and offsets that make the raw sensor fields physical lengths and
    forces (NWB: value = data * conversion + offset): the encoder's µm are measured from the
    VCM zero (the loop's coupling), the load cell's counts by its calibration (a rig file's
    ``load_cell`` section, the lock-step emulator's plant; a rig that says none leaves them
    counts)."""
    units: dict[str, str] = {}
    conversions: dict[str, float] = {}
    offsets: dict[str, float] = {}
    coupling = metadata.get("hilctl.loop", {}).get("coupling")
    if coupling is not None:
        offsets["encoder_um"] = CouplingParams.model_validate(coupling).zero_m
    rig = metadata.get("hilctl.rig", {})
    load_cell = rig.get("load_cell") or (  # a bench's or rig-sim's section, or the emulator's
        {"offset_counts": rig["loadcell_offset_counts"], "n_per_count": rig["loadcell_n_per_count"]}
        if "loadcell_n_per_count" in rig else None)
    if load_cell and "n_per_count" in load_cell:
        n_per_count = float(load_cell["n_per_count"])
        conversions["force_raw_counts"] = n_per_count
        offsets["force_raw_counts"] = (-float(load_cell.get("offset_counts", 0)) * n_per_count
                                       - float(load_cell.get("tare_n", 0.0)))
    else:
        units["force_raw_counts"] = "counts"
    return units, conversions, offsets


def _add_events(nwbfile: NWBFile, trials: list[StreamedTrial], offsets_s: list[float]) -> None:
    pulses = EventsTable(name="stimulus_pulses",
                         description="every nerve-stimulus pulse the loop triggered: its time, "
                                     "width and amplitude",
                         source_description="the loop's pulse commands (tick fields pulse, "
                                            "pulse_amplitude_v)")
    pulses.add_column("amplitude_v", "the pulse's amplitude (V)")
    pulses.add_column("trial_id", "the trial it belongs to")
    for trial, offset_s in zip(trials, offsets_s, strict=True):
        dt = trial.dt_s
        width_s = trial.log.metadata.get("hilctl.loop", {}).get("coupling", {}).get(
            "stimulation", {}).get("pulse_width_us", float("nan")) * 1e-6
        for tick, amplitude in trial.pulses:
            pulses.add_event(timestamp=offset_s + tick * dt, duration=width_s,
                             amplitude_v=amplitude, trial_id=trial.trial_id)
    if len(pulses):  # an empty table is a best-practice violation
        nwbfile.add_events_table(pulses)
    by_kind: dict[str, list[dict[str, Any]]] = {}
    for trial, offset_s in zip(trials, offsets_s, strict=True):
        for e in trial.log.events:
            by_kind.setdefault(e["kind"], []).append(
                {"timestamp": offset_s + e["tick"] * trial.dt_s, "trial_id": trial.trial_id,
                 **_flat(e.get("detail", {}))})
    for kind, rows in by_kind.items():
        nwbfile.add_events_table(_events_table(kind, rows))


def _flat(detail: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """An event's detail as columns: nested objects' keys joined by ``_`` (NWB's tables hold
    no dictionaries), lists as JSON text."""
    flat: dict[str, Any] = {}
    for key, value in detail.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            flat |= _flat(value, f"{name}_")
        else:
            flat[name] = json.dumps(value) if isinstance(value, list) else value
    return flat


def _events_table(kind: str, rows: list[dict[str, Any]]) -> EventsTable:
    """One kind of event, a table (NWB's advice: one type of event a table), its detail's
    fields as columns: numbers as floats (NaN where a row lacks one), the rest as text."""
    table = EventsTable(name=f"events_{kind}", description=f"the trial's {kind!r} events "
                        f"(docs/reference/mcap.md, Events)",
                        source_description="the trial file's /hil/events channel")
    names = list(dict.fromkeys(k for row in rows for k in row if k != "timestamp"))
    columns = {}
    for name in names:
        values = [row.get(name) for row in rows]
        numeric = all(isinstance(v, int | float) or v is None for v in values) and any(
            v is not None for v in values)
        columns[name] = ([math.nan if v is None else float(v) for v in values] if numeric
                         else ["" if v is None else str(v) for v in values])
        table.add_column(name, "the trial it belongs to" if name == "trial_id" else
                         f"the event's {name.replace('_', ' ')}")
    for i, row in enumerate(rows):
        table.add_event(timestamp=row["timestamp"], **{n: c[i] for n, c in columns.items()})
    return table


def _add_trials(nwbfile: NWBFile, trials: list[StreamedTrial], offsets_s: list[float]) -> None:
    params = [{f"param_{k}": v for k, v in t.log.metadata["hilctl.params"].items()
               if isinstance(v, int | float) and k not in _TRIAL_COLUMNS} for t in trials]
    columns = {**_TRIAL_COLUMNS, **{name: f"the model parameter {name[6:]} "
                                    f"(docs/design/model.md)" for name in params[0]}}
    for name, description in columns.items():
        nwbfile.add_trial_column(name=name, description=description)
    for trial, offset_s, values in zip(trials, offsets_s, params, strict=True):
        row = trial.description()
        nwbfile.add_trial(start_time=offset_s, stop_time=offset_s + row.pop("duration_s"),
                          **row, **{n: float(values.get(n, math.nan)) for n in params[0]})
    # the rest of what the files say (rig, coupling, limits, guarantees): JSON, one per trial
    nwbfile.notes = json.dumps(json_safe({t.trial_id: t.log.metadata for t in trials}))


def _add_calibration(nwbfile: NWBFile, calibration: dict[str, Any] | None) -> None:
    if calibration is None:
        return
    module = nwbfile.create_processing_module("calibration", _MODULES["calibration"])
    curves = {
        "force_frequency": ("plateau force against pulse rate", ("rate_pps", "plateau_force_n",
                                                                 "ripple")),
        "recruitment": ("force against pulse amplitude", ("amplitude_v", "force_n")),
    }
    for name, (description, columns) in curves.items():
        points = [p if isinstance(p, dict) else dict(zip(columns, p, strict=False))
                  for p in calibration.get(name, [])]
        table = DynamicTable(name=name, description=f"{description} (calibration "
                             f"{calibration.get('run_id', calibration.get('calibration_id'))})")
        present = [c for c in columns if points and c in points[0]]
        for column in present:
            table.add_column(column, column.replace("_", " "))
        for p in points:
            table.add_row({c: float(p[c]) for c in present})
        if len(table):
            module.add(table)
    figures = {f"twitch_{k}": v for k, v in (calibration.get("twitch") or {}).items()}
    fit = calibration.get("model_fit") or {}
    figures |= {f"model_{k}": v for k, v in fit.get("params", {}).items()}
    if "rms_error_n" in fit:
        figures["model_rms_error_n"] = fit["rms_error_n"]
    scalars = {k: v for k, v in calibration.items()
               if isinstance(v, int | float | str) and not isinstance(v, bool)}
    table = DynamicTable(name="figures", description="the calibration's scalars: its twitch, "
                         "the fitted preparation model and how it was measured")
    table.add_column("quantity", "what the value is")
    table.add_column("value", "the value, as text (numbers as Python's repr)")
    for name, value in {**scalars, **figures}.items():
        table.add_row({"quantity": name, "value": value if isinstance(value, str) else repr(value)})
    module.add(table)
