"""A ``.ddf`` with non-finite numbers (NaN, inf, overflowing exponents) is one clear error naming
where, never a crash in the analysis that follows; ``hilctl ddf`` exits 2."""

from __future__ import annotations

from pathlib import Path

import pytest

from hilctl.analysis.aurora import read_ddf
from hilctl.cli import main
from hilctl.errors import UserError

TWITCH = Path(__file__).resolve().parent / "data" / "workloopR" / "twitch.ddf"
FIRST_ROW = "0\t-6.004655\t0.446521"


def _edited(tmp_path: Path, old: str, new: str) -> Path:
    text = TWITCH.read_text()
    assert old in text
    path = tmp_path / "bad.ddf"
    path.write_text(text.replace(old, new, 1))
    return path


@pytest.mark.parametrize(("cell", "shown"), [("NaN", "nan"), ("nan", "nan"), ("inf", "inf"),
                                             ("-Infinity", "-inf"), ("1e999", "inf")])
def test_a_non_finite_force_cell_names_its_line_row_and_column(tmp_path, cell, shown):
    path = _edited(tmp_path, FIRST_ROW, f"0\t-6.004655\t{cell}")
    with pytest.raises(UserError) as info:
        read_ddf(path)
    assert str(info.value) == (f"{path}: test data line 24 (sample row 1), column AI1 is {shown}; "
                               "expected a finite number of volts")


def test_every_non_finite_cell_is_counted(tmp_path):
    path = _edited(tmp_path, FIRST_ROW, "0\tnan\tnan")
    with pytest.raises(UserError, match=r"column AI0 is nan; .*\(and 1 more non-finite cells\)"):
        read_ddf(path)


def test_a_non_finite_calibration_scale_is_refused(tmp_path):
    path = _edited(tmp_path, "Scale (units/V)\t1.000000", "Scale (units/V)\tnan")
    with pytest.raises(UserError, match="calibration scale of channel AI0 is 'nan'; expected a "
                                        "finite number"):
        read_ddf(path)


def test_a_non_finite_protocol_parameter_is_refused(tmp_path):
    text = TWITCH.read_text()
    step = next(line for line in text.splitlines() if "Stimulus-Twitch" in line)
    path = _edited(tmp_path, step, step.replace(step.split("\t")[0], "inf", 1))
    with pytest.raises(UserError, match="has a non-finite number; expected finite wait_s"):
        read_ddf(path)


def test_hilctl_ddf_exits_2_with_one_line(tmp_path, capsys):
    path = _edited(tmp_path, FIRST_ROW, "0\t-6.004655\tNaN")
    assert main(["ddf", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "column AI1 is nan" in err and "Traceback" not in err
