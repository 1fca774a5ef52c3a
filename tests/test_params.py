"""Parameters: Table C.1 defaults and refusals that name the field, the value and the range."""

import math

import pytest
from pydantic import ValidationError

from hilctl.virtual_env.params import ModelParams, Trial, describe_validation_error, with_overrides


def _message(**changes) -> str:
    with pytest.raises(ValidationError) as err:
        ModelParams(**changes)
    return describe_validation_error(err.value)


def test_defaults_follow_table_c1_and_model_choices():
    p = ModelParams()
    assert (p.f_max_n, p.l_opt_m, p.l_slack_m, p.segment_length_m) == (1.5, 0.028, 0.007, 0.5)
    assert (p.moment_arm_m, p.fl_width, p.fv_n, p.fv_k) == (0.0028, 0.56, 1.5, 4.85)
    assert p.eps_ref == 0.04
    assert p.fl_c == math.log(0.05)
    assert p.mass_kg == pytest.approx(2.727e-4, rel=1e-3)
    assert p.v_max_m_per_s == pytest.approx(5 * p.l_opt_m)
    assert p.l_ref == pytest.approx(0.035)
    assert p.delay_ticks == 40


def test_negative_mass_is_refused_with_field_value_and_range():
    msg = _message(mass_kg=-1.0)
    assert "mass_kg" in msg and "-1.0" in msg and "(0, 10000]" in msg


def test_nan_is_refused():
    msg = _message(gain=float("nan"))
    assert "gain" in msg and "nan" in msg and "finite" in msg


@pytest.mark.parametrize("offset", [-0.1, 1.01])
def test_offset_outside_unit_interval_is_refused(offset):
    msg = _message(offset=offset)
    assert "offset" in msg and repr(offset) in msg and "[0, 1]" in msg


def test_delay_must_be_whole_ticks():
    msg = _message(delay_ms=20.2)
    assert "delay_ms = 20.2" in msg and "whole number of ticks" in msg
    assert ModelParams(delay_ms=20.5).delay_ticks == 41


def test_unknown_parameter_is_refused():
    with pytest.raises(ValidationError) as err:
        with_overrides(ModelParams(), no_such_thing=1.0)
    assert "no_such_thing" in describe_validation_error(err.value)


def test_trial_must_start_above_landing():
    with pytest.raises(ValidationError) as err:
        Trial(initial_height_m=0.9)
    assert "initial_height_m = 0.9" in describe_validation_error(err.value)


def test_params_are_frozen():
    with pytest.raises(ValidationError):
        ModelParams().gain = 2.0  # type: ignore[misc]
