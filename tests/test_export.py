"""``hilctl export`` and the notebook API: each format read back by its own tool equals the
MCAP's columns bit for bit, NWB passes nwbinspector (a trial and a protocol run), the notebook
numbers are ``hilctl analyze``'s, and bad input is one message, exit 2, and nothing written."""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import scipy.io
import yaml
from mcap.writer import Writer
from nwbinspector import Importance, inspect_nwbfile
from pynwb import NWBHDF5IO
from test_fuzz_mcap import write_realtime_trial

import hilctl
import hilctl.errors
import hilctl.export
from hilctl.cli import main
from hilctl.drivers.sensor_calibration import LoadCellCalibration
from hilctl.export.nwb import SERIES, _sensor_scaling
from hilctl.export.trial_stream import record_dtype
from hilctl.json_values import json_safe
from hilctl.recording.trial_log import read_trial_log
from hilctl.virtual_env.hil import CouplingParams
from hilctl.virtual_env.tick_record import FIELDS

BAD = (Importance.CRITICAL, Importance.BEST_PRACTICE_VIOLATION)


@pytest.fixture(scope="module")
def trial(tmp_path_factory) -> Path:
    return write_realtime_trial(tmp_path_factory.mktemp("trial") / "rt.mcap")


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    """A protocol run on the lock-step rig: a reference twitch and two short trials."""
    data = tmp_path_factory.mktemp("data")
    protocol = data / "two_gains.yaml"
    protocol.write_text(yaml.safe_dump({
        "metadata": {"name": "two_gains", "version": "1", "description": "export test"},
        "defaults": {"offset": 0.1, "initial_height_m": 1.2, "duration_s": 0.4},
        "steps": [{"kind": "twitch", "reference": True},
                  {"kind": "set", "values": {"gain": [2.0, 4.0]}}]}))
    assert main(["protocol", "run", str(protocol), "--rig", "lockstep",
                 "--data-dir", str(data)]) == 0
    (run,) = (data / "protocol_runs").iterdir()
    return run


def _bits(values) -> np.ndarray:
    """Values compared as their bytes: NaN equals NaN, -0.0 differs from 0.0."""
    values = np.asarray(values)
    return values.view(np.uint64 if values.dtype.itemsize == 8 else np.uint8)


def _assert_columns_equal(read: dict[str, np.ndarray], log_columns: dict[str, np.ndarray]):
    assert list(read) == [n for n in FIELDS if n in log_columns]
    for name, values in log_columns.items():
        expected = values.astype(record_dtype(name))
        assert read[name].dtype == expected.dtype, name
        assert np.array_equal(_bits(read[name]), _bits(expected)), name


def test_parquet_round_trip(trial, tmp_path):
    out = tmp_path / "t.parquet"
    assert main(["export", str(trial), "--to", "parquet", "--out", str(out),
                 "--lab", "Herr"]) == 0
    log = read_trial_log(trial)
    table = pq.read_table(out)
    _assert_columns_equal({n: table[n].to_numpy() for n in table.column_names}, log.columns)
    meta = {k.decode(): v.decode() for k, v in pq.read_metadata(out).metadata.items()}
    assert json.loads(meta["hilctl.events"]) == log.events
    assert json.loads(meta["hilctl.session"]) == {"lab": "Herr"}
    assert json.loads(meta["hilctl.metadata"])["hilctl.params"] == log.metadata["hilctl.params"]
    assert table.schema.field("force_n").metadata[b"description"].decode() == (
        FIELDS["force_n"][1].description)


def test_mat_round_trip(trial, tmp_path):
    out = tmp_path / "t.mat"
    assert main(["export", str(trial), "--to", "mat", "--out", str(out)]) == 0
    log = read_trial_log(trial)
    struct = scipy.io.loadmat(out, simplify_cells=True)["trials"]
    assert isinstance(struct, dict)  # one trial: the cell array's one struct
    _assert_columns_equal({n: np.asarray(struct[n]) for n in FIELDS if n in struct},
                          log.columns)
    assert struct["params"]["gain"] == log.metadata["hilctl.params"]["gain"]
    assert json.loads(struct["events_json"]) == log.events


def test_csv_round_trip(trial, tmp_path):
    out = tmp_path / "csv"
    assert main(["export", str(trial), "--to", "csv", "--out", str(out)]) == 0
    log = read_trial_log(trial)
    with (out / "rt.csv").open() as f:
        rows = list(csv.reader(f))
    header, body = rows[0], rows[1:]
    assert header == [n for n in FIELDS if n in log.columns]  # names with their units
    read = {n: np.array([(int if FIELDS[n][0] is int else float)(r[i]) for r in body],
                        dtype=record_dtype(n)) for i, n in enumerate(header)}
    _assert_columns_equal(read, log.columns)
    with (out / "rt.events.csv").open() as f:
        events = list(csv.DictReader(f))
    assert [e["kind"] for e in events] == [e["kind"] for e in log.events]


def _inspect(path: Path) -> list[str]:
    return [f"{m.importance.name} {m.check_function_name}: {m.message}"
            for m in inspect_nwbfile(nwbfile_path=path) if m.importance in BAD]


def test_nwb_round_trip_and_inspector(trial, tmp_path):
    out = tmp_path / "t.nwb"
    assert main(["export", str(trial), "--to", "nwb", "--out", str(out),
                 "--experimenter", "Wongviriyawong, Chanat", "--lab", "Herr",
                 "--institution", "MIT"]) == 0
    assert _inspect(out) == []
    log = read_trial_log(trial)
    with NWBHDF5IO(out, "r") as io:
        f = io.read()
        # a file without a trial id (None in its metadata) is named by its file's stem
        assert f.identifier == (log.metadata["hilctl.trial"].get("trial_id") or "rt")
        assert f.subject.species == "Rana pipiens"
        assert f.session_start_time.timestamp() * 1e9 == pytest.approx(
            log.metadata["hilctl.time"]["start_time_ns"], abs=1e3)
        assert {"vcm_drive", "load_cell", "stimulator"} <= set(f.devices)
        assert f.acquisition["force"].unit == "N"
        assert f.acquisition["force"].rate == 1.0 / log.metadata["hilctl.params"]["dt_s"]
        encoder = f.acquisition["encoder_length"]
        assert encoder.conversion == 1e-6
        assert encoder.offset == CouplingParams.model_validate(
            log.metadata["hilctl.loop"]["coupling"]).zero_m  # the µm are from the VCM zero
        # this file's rig description names no load cell: its counts stay counts
        assert f.acquisition["load_cell_counts"].unit == "counts"
        for s in SERIES:
            where = f.acquisition if s.place == "acquisition" else f.processing[s.place]
            data = where[s.name].data[:]
            expected = log.columns[s.field].astype(record_dtype(s.field))
            assert np.array_equal(_bits(data), _bits(expected)), s.field
        pulses = f.events["stimulus_pulses"].to_dataframe()
        fired = np.flatnonzero(log.columns["pulse"])
        assert len(pulses) == len(fired) > 0
        assert np.array_equal(pulses["amplitude_v"], log.columns["pulse_amplitude_v"][fired])
        (row,) = f.trials.to_dataframe().to_dict("records")
        analysis = hilctl.open_trial(trial).analyze()
        assert row["steady_apex_m"] == analysis["steady_apex_m"] or np.isnan(
            row["steady_apex_m"])
        assert row["gain"] == log.metadata["hilctl.params"]["gain"]
        assert "force_frequency" in f.processing["calibration"].data_interfaces


def test_a_protocol_run_is_one_nwb_file_with_a_row_per_trial(run_dir, tmp_path):
    out = tmp_path / "run.nwb"
    assert main(["export", str(run_dir), "--to", "nwb", "--out", str(out)]) == 0
    assert _inspect(out) == []
    trials = sorted(p for p in run_dir.glob("*.mcap") if "twitch" not in p.name)
    logs = [read_trial_log(p) for p in trials]
    with NWBHDF5IO(out, "r") as io:
        f = io.read()
        assert f.identifier == run_dir.name
        table = f.trials.to_dataframe()
        assert list(table["gain"]) == [2.0, 4.0]
        force = f.acquisition["force"]
        assert np.array_equal(_bits(force.data[:]),
                              _bits(np.concatenate([g.columns["force_n"] for g in logs])))
        assert len(force.timestamps[:]) == len(force.data[:])
        counts = f.acquisition["load_cell_counts"]  # scaled by the emulator's load cell
        assert counts.unit == "N"
        assert np.allclose(counts.data[:] * counts.conversion + counts.offset, force.data[:],
                           rtol=0, atol=1e-12)
        second = force.timestamps[len(logs[0].columns["tick"])]
        assert second == table["start_time"].iloc[1] > table["stop_time"].iloc[0]


def test_open_trial_gives_analyze_numbers_and_tables(trial, capsys):
    capsys.readouterr()
    assert main(["analyze", str(trial), "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    t = hilctl.open_trial(trial)
    assert json_safe(t.analyze()) == {k: v for k, v in printed.items()
                                      if k not in ("wall_s", "plots")}
    log = read_trial_log(trial)
    assert t.ticks.index.name == "time_s"
    assert np.array_equal(_bits(t.ticks.index.to_numpy()), _bits(log.columns["time_s"]))
    assert list(t.ticks.columns) == [n for n in FIELDS if n in log.columns and n != "time_s"]
    assert list(t.events["kind"]) == [e["kind"] for e in log.events]
    assert list(t.pulses["tick"]) == list(np.flatnonzero(log.columns["pulse"]))
    assert t.params == log.metadata["hilctl.params"]
    assert t.calibration is not None and t.calibration["run_id"] == "default-preparation"


def test_open_run_has_a_row_per_trial(run_dir):
    run = hilctl.open_run(run_dir.name, data_dir=run_dir.parent.parent)
    assert len(run) == 2
    assert list(run.table["gain"]) == [2.0, 4.0]
    assert list(run.table.index) == [t.trial_id for t in run]


def _foreign(path: Path) -> Path:
    with path.open("wb") as f:
        w = Writer(f)
        w.start()
        schema = w.register_schema("x", "jsonschema", b"{}")
        channel = w.register_channel("/other", "json", schema)
        w.add_message(channel, log_time=0, publish_time=0, data=b"{}")
        w.finish()
    return path


def _cut(trial: Path, path: Path) -> Path:
    path.write_bytes(trial.read_bytes()[:len(trial.read_bytes()) * 2 // 3])
    return path


def _flipped(trial: Path, path: Path) -> Path:
    data = bytearray(trial.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    return path


@pytest.mark.parametrize("to", ["nwb", "parquet", "mat", "csv"])
@pytest.mark.parametrize("make", [_foreign, _cut, _flipped])
def test_a_bad_file_is_refused_and_leaves_nothing(trial, tmp_path, capsys, make, to):
    src = tmp_path / "in"
    src.mkdir()
    bad = make(trial, src / "bad.mcap") if make is not _foreign else make(src / "bad.mcap")
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    capsys.readouterr()
    assert main(["export", str(bad), "--to", to, "--out", str(out_dir / "x")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("hilctl export: ") and "\n" not in err and "Traceback" not in err
    assert list(out_dir.iterdir()) == []


@pytest.mark.parametrize("argv,names", [
    (["no-such-run", "--data-dir", "{tmp}"], "no-such-run"),
    (["{trial}", "--out", "{tmp}/not-a-dir.txt/x.nwb"], "not-a-dir.txt"),
])
def test_a_missing_run_or_an_unwritable_path_is_one_message(trial, tmp_path, capsys, argv,
                                                            names):
    (tmp_path / "not-a-dir.txt").write_text("a file")
    before = sorted(tmp_path.rglob("*"))
    args = [a.format(tmp=tmp_path, trial=trial) for a in argv]
    capsys.readouterr()
    try:
        status = main(["export", *args, "--to", "nwb"])
    except SystemExit as exit_:  # a flag refused as it is read (argparse's one line)
        status = exit_.code
    assert status == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert names in err and "Traceback" not in err
    assert sorted(tmp_path.rglob("*")) == before


def test_what_an_export_did_not_make_is_never_replaced(trial, tmp_path, capsys):
    precious = tmp_path / "notes"
    precious.mkdir()
    (precious / "notes.txt").write_text("data\n")
    (tmp_path / "notes.nwb").write_text("data\n")
    for out in (precious, tmp_path / "notes.nwb"):
        with pytest.raises(SystemExit) as exit_:
            main(["export", str(trial), "--to", "csv", "--out", str(out)])
        assert exit_.value.code == 2
        assert "refusing to" in capsys.readouterr().err
        with pytest.raises(hilctl.errors.UserError, match="refusing to"):
            hilctl.export.export(trial, "csv", out)
    assert (precious / "notes.txt").read_text() == (tmp_path / "notes.nwb").read_text()


def test_a_run_export_replaces_an_older_one_whole(run_dir, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(run_dir, run)
    out = tmp_path / "pq"
    for _ in range(2):
        assert main(["export", str(run), "--to", "parquet", "--out", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == sorted(
        p.with_suffix(".parquet").name for p in run.glob("*trial*.mcap"))


def test_nwb_scales_the_load_cells_counts_by_the_rigs_calibration():
    """On a rig with a load cell, NWB's data · conversion + offset is the calibrated force."""
    calibration = LoadCellCalibration(offset_counts=12_345, n_per_count=5.0 / (1 << 23),
                                      tare_n=0.01)
    units, conversions, offsets = _sensor_scaling(
        {"hilctl.rig": {"load_cell": calibration.model_dump(mode="json")}})
    assert "force_raw_counts" not in units  # the series' own unit, N
    for counts in (0, 12_345, 400_000):
        assert counts * conversions["force_raw_counts"] + offsets["force_raw_counts"] == (
            pytest.approx(calibration.force_n(counts), abs=1e-12))
