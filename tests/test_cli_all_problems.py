"""The CLI reports every problem of its flags at once, field errors and cross-field checks alike,
one line each, and exits 2."""

from __future__ import annotations

import argparse

import pytest

from hilctl.cli import main
from hilctl.commands.simulate import add_trial_arguments, trial_from_args
from hilctl.errors import UserError, validate_all
from hilctl.virtual_env.params import ModelParams

OFFSET = "offset = 1.5: Input should be less than or equal to 1; allowed [0, 1]"
DELAY = "delay_ms = 0.3: must be a whole number of ticks (a multiple of dt = 0.5 ms), in [0, 1000]"


def problems(*argv: str) -> list[str]:
    parser = argparse.ArgumentParser()
    add_trial_arguments(parser)
    with pytest.raises(UserError) as info:
        trial_from_args(parser.parse_args(argv))
    head, *lines = str(info.value).split("\n")
    assert head == "invalid parameters:"
    return lines


def test_a_field_error_does_not_hide_a_cross_field_one():
    assert problems("--offset", "1.5", "--delay-ms", "0.3") == [OFFSET, DELAY]


def test_model_and_trial_problems_are_listed_together_once_each():
    lines = problems("--offset", "1.5", "--delay-ms", "0.3", "--duration-s", "-1",
                     "--set", "landing_height_m=0.5", "--initial-height-m", "0.3")
    assert lines == [OFFSET, DELAY,
                     "duration_s = -1.0: Input should be greater than 0; allowed (0, 3600]",
                     "initial_height_m = 0.3: must be above landing_height_m = 0.5 (the hopper "
                     "starts in flight)"]


def test_validate_all_keeps_the_valid_fields_for_the_checks_that_follow():
    params, errors = validate_all(ModelParams, {"gain": -1.0, "offset": 0.2, "delay_ms": 0.3})
    assert params.offset == 0.2
    assert (params.gain, params.delay_ms) == (ModelParams().gain, ModelParams().delay_ms)
    assert [e.errors()[0]["loc"] for e in errors] == [("gain",), ()]


def test_hilctl_simulate_prints_one_line_per_problem_and_exits_2(capsys):
    assert main(["simulate", "--offset", "1.5", "--delay-ms", "0.3", "--duration-s", "1"]) == 2
    assert capsys.readouterr().err == f"hilctl simulate: invalid parameters:\n{OFFSET}\n{DELAY}\n"


def test_a_sweep_cell_reports_all_its_problems(tmp_path, capsys):
    assert main(["sweep", "--offset", "1.5", "--delay-ms", "0.3", "--duration-s", "1",
                 "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err == (f"hilctl sweep: cell (gain 4.0, offset 1.5, delay_ms 0.3, initial_height_m "
                   f"1.2): {OFFSET}\n{DELAY}\n")
