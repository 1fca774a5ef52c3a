"""The ``.ddf`` importer and ``hilctl ddf``, against workloopR's published figures for its example
files and against the calibration table applied by hand to the raw volts."""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from hilctl.analysis.aurora import read_ddf
from hilctl.cli import main
from hilctl.errors import UserError

DATA = Path(__file__).resolve().parent / "data" / "workloopR"

# Column sums of read_ddf's Time, Position, Force, Stim (workloopR tests/testthat/test-read-ddf.R)
WORKLOOPR_SUMS = {
    "workloop.ddf": (526.339, 1622.828, 3267965.800, 48.0),
    "tetanus.ddf": (2813.625, 4448.732, 2210595.621, 44.0),
    "twitch.ddf": (800.6001, -24008.8626, 950311.5720, 2.0),
}


def raw_volts(path: Path) -> tuple[list[str], np.ndarray]:
    """The data section as written, read independently of the importer."""
    lines = path.read_text().splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("Sample\t"))
    return lines[start].split("\t"), np.loadtxt(lines[start + 1:], delimiter="\t")


@pytest.mark.parametrize("name", sorted(WORKLOOPR_SUMS))
def test_columns_sum_to_workloopr_figures(name):
    rec = read_ddf(DATA / name)
    sums = (rec.time_s.sum(), rec.position_mm.sum(), rec.force_mn.sum(), rec.stim.sum())
    assert sums == pytest.approx(WORKLOOPR_SUMS[name], rel=1e-6)


@pytest.mark.parametrize(("name", "experiment", "n_samples", "pulses", "trains"), [
    ("workloop.ddf", "workloop", 3244, 4, 6),  # a 4-pulse train in each of 6 cycles
    ("twitch.ddf", "twitch", 4001, 1, 1),
    ("tetanus.ddf", "tetanus", 7501, 22, 1),  # floor(275 Hz * 0.081 s)
])
def test_experiment_kind_size_and_stimulus(name, experiment, n_samples, pulses, trains):
    rec = read_ddf(DATA / name)
    assert rec.experiment == experiment
    assert rec.n_samples == n_samples
    assert rec.sample_rate_hz == 10000.0
    assert rec.stimulus_pulses() == pulses
    assert int(rec.stim.sum()) == 2 * pulses * trains  # each 0.2 ms pulse spans two 0.1 ms samples


def test_header_calibration_and_protocol_of_the_work_loop():
    rec = read_ddf(DATA / "workloop.ddf")
    assert rec.version == "DMCv5.3 Data File"
    assert rec.header["Reference Area"] == "NaN sq. mm"
    names = [c.name for c in rec.calibration]
    assert names == ["AI0", "AI1", "AI2", "AI3", "AI4", "AI5", "AI6", "AI7", "AO0", "AO1"]
    force = rec.calibration_of("AI1")
    assert (force.units, force.scale_units_per_v, force.offset_v) == ("mN", 500.0, 0.0)
    assert rec.calibration_of("AI3").units == ""
    assert [s.action for s in rec.protocol] == ["Stimulus-Train", "Sine Wave",
                                                 "Stimulus-Train", "Stop"]
    assert rec.stimulus() == {"offset_s": 0.012, "frequency_hz": 300.0, "width_ms": 0.2,
                              "pulses": 4.0, "cycle_frequency_hz": 28.0}
    assert rec.sine_wave() == {"frequency_hz": 28.0, "amplitude_mm": 3.15, "total_cycles": 6.0}
    # fix_GR's documented example: raw maxima before the gear-ratio correction
    assert rec.force_mn.max() == pytest.approx(2796.289, abs=1e-3)
    assert rec.position_mm.max() == pytest.approx(3.664524, abs=1e-6)


def test_engineering_units_follow_the_calibration_table(tmp_path):
    """Scale and offset changed in the header change the data exactly as (V + offset) * scale."""
    source = DATA / "twitch.ddf"
    text = source.read_text()
    text = text.replace("Scale (units/V)\t1.000000\t500.000000",
                        "Scale (units/V)\t2.500000\t250.000000")
    text = text.replace("Offset (volts)\t0.000000\t0.000000",
                        "Offset (volts)\t0.100000\t-0.050000")
    text = text.replace("Units\tmm\tmN", "Units\tum\tN")
    edited = tmp_path / "edited.ddf"
    edited.write_text(text)
    rec = read_ddf(edited)
    columns, volts = raw_volts(source)
    np.testing.assert_allclose(rec.position_mm, (volts[:, columns.index("AI0")] + 0.1) * 2.5)
    np.testing.assert_allclose(rec.force_mn, (volts[:, columns.index("AI1")] - 0.05) * 250.0)
    np.testing.assert_array_equal(rec.stim, volts[:, columns.index("Stim")])
    assert rec.calibration_of("AI0").units == "um"


def test_ddf_json_reports_twitch_timing():
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(["ddf", str(DATA / "twitch.ddf"), "--json"]) == 0
    summary = json.loads(out.getvalue())
    assert summary["experiment"] == "twitch"
    assert summary["n_samples"] == 4001
    assert summary["channels"][1] == {"name": "AI1", "units": "mN", "scale_units_per_v": 500.0,
                                      "offset_v": 0.0, "tads": 0.0}
    timing = summary["isometric_timing"]
    assert timing["time_stim_s"] == pytest.approx(0.1002)
    assert timing["force_peak_mn"] == pytest.approx(412.4495)
    assert timing["time_to_peak_s"] == pytest.approx(0.1141 - 0.1002)
    assert [p["percent"] for p in timing["rising"]] == [10.0, 90.0]
    assert [p["percent"] for p in timing["relaxing"]] == [90.0, 50.0]


def test_ddf_out_writes_one_mcap_message_per_sample(tmp_path, capsys):
    target = tmp_path / "tetanus.mcap"
    assert main(["ddf", str(DATA / "tetanus.ddf"), "--out", str(target)]) == 0
    assert str(target) in capsys.readouterr().out
    rec = read_ddf(DATA / "tetanus.ddf")
    with target.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary.statistics.message_count == rec.n_samples
        (schema,) = summary.schemas.values()
        assert schema.encoding == "jsonschema"
        messages = [(m.log_time, json.loads(m.data)) for _, _, m in reader.iter_messages()]
        (meta,) = list(reader.iter_metadata())
    times_ns = np.array([t for t, _ in messages])
    assert np.all(np.diff(times_ns) == 100_000)  # 10 kHz
    force = np.array([d["force_mn"] for _, d in messages])
    np.testing.assert_array_equal(force, rec.force_mn)
    assert set(messages[0][1]) == {"time_s", "position_mm", "force_mn", "stim",
                                   "ai2_ttl", "ao0_mm", "ao1_mn"}
    assert meta.name == "ddf"
    assert json.loads(meta.metadata["calibration"])[1]["scale_units_per_v"] == 500.0
    assert json.loads(meta.metadata["protocol"])[0]["action"] == "Stimulus-Tetanus"


def _truncate_before(marker: str):
    def edit(text: str) -> str:
        return text[: text.index(marker)]
    return edit


@pytest.mark.parametrize(("edit", "message"), [
    (lambda t: "Hello\n" + t, "not an Aurora Scientific DMC data file"),
    (_truncate_before("Test Data"), "file ends before the test data section"),
    (_truncate_before("Protocol Array"), "file ends before the protocol array section"),
    (lambda t: t.replace("Sample Frequency (Hz): 10000", "Sample Frequency (Hz): fast"),
     "Sample Frequency (Hz) is 'fast'"),
    (lambda t: t.replace("Stimulus-Twitch", "Stimulus-Burst"),
     "stimulator action is 'Stimulus-Burst'"),
    (lambda t: t.replace("Scale (units/V)\t1.000000", "Scale (units/V)\tone"),
     "calibration scale of channel AI0 is 'one'"),
    (lambda t: t.replace("0\t-6.004655", "0\tNaNx", 1), "test data is not numeric"),
    (lambda t: t.replace("Channel\tAI0\tAI1", "Channel\tAI0\tAIx"),
     "calibration table has no channel AI1"),
    (lambda t: t.replace("\tStim\n", "\tTrigger\n"), "test data lacks column(s) Stim"),
])
def test_corrupt_files_give_one_clear_line(tmp_path, capsys, edit, message):
    bad = tmp_path / "bad.ddf"
    bad.write_text(edit((DATA / "twitch.ddf").read_text()))
    with pytest.raises(UserError, match=message.replace("(", r"\(").replace(")", r"\)")):
        read_ddf(bad)
    assert main(["ddf", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err and message in err


def test_missing_file_and_unwritable_output(tmp_path, capsys):
    assert main(["ddf", str(tmp_path / "absent.ddf")]) == 2
    assert "absent.ddf': no such file" in capsys.readouterr().err
    with pytest.raises(SystemExit) as refused:  # the output path is checked with the flags
        main(["ddf", str(DATA / "twitch.ddf"), "--out", str(tmp_path / "no" / "x.mcap")])
    assert refused.value.code == 2
    assert "does not exist" in capsys.readouterr().err
