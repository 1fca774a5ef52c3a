"""Protocol schema, plan and CLI: shipped files, path-qualified errors, rig limits."""

from __future__ import annotations

import itertools
import textwrap
from pathlib import Path

import pytest

from hilctl.cli import main
from hilctl.commands.protocol import LIBRARY
from hilctl.protocols.plan import (
    HOP_ESTIMATE_S,
    PlannedIsometric,
    PlannedTrial,
    RigLimits,
    expand,
    format_schedule,
    plan_protocol,
)
from hilctl.protocols.schema import ProtocolError, load_protocol, parse_protocol

SHIPPED = sorted(LIBRARY.glob("*.yaml"))
HEADER = "metadata: {name: t, version: '1', description: test}\n"


def errors_of(text: str, limits: RigLimits | None = None) -> list[str]:
    with pytest.raises(ProtocolError) as info:
        plan_protocol(parse_protocol(HEADER + textwrap.dedent(text)), limits)
    return info.value.errors


def plan(text: str, limits: RigLimits | None = None):
    return plan_protocol(parse_protocol(HEADER + textwrap.dedent(text)), limits)


# -- the shipped library ---------------------------------------------------------------------------


def test_the_library_ships_the_thesis_sets_calibration_and_fatigue_monitor():
    assert {p.stem for p in SHIPPED} >= {"offset_set", "gain_set", "initial_height_set",
                                         "stimulation_calibration", "fatigue_monitor"}


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.stem)
def test_every_shipped_file_validates_and_plans_within_default_limits(path):
    schedule = plan_protocol(load_protocol(path), RigLimits())
    meta = schedule.loaded.protocol.metadata
    assert meta.name == path.stem
    assert meta.reproduces and "Wongviriyawong" in meta.reproduces
    assert schedule.total_duration_s == pytest.approx(sum(s.duration_s for s in schedule.steps))
    assert [s.index for s in schedule.steps] == list(range(len(schedule.steps)))
    assert f"{len(schedule.steps)} steps" in format_schedule(schedule)


@pytest.mark.parametrize("name, field, values", [
    ("offset_set", "offset", [0.02, 0.06, 0.10, 0.14, 0.18]),
    ("gain_set", "gain", [1.0, 2.0, 4.0, 6.0, 8.0]),
])
def test_each_experimental_set_varies_one_parameter_with_rests_and_reference_twitches(
        name, field, values):
    steps = expand(load_protocol(LIBRARY / f"{name}.yaml")).steps
    trials = [s for s in steps if isinstance(s, PlannedTrial)]
    assert [getattr(t.trial.params, field) for t in trials] == values
    others = {k: v for k, v in trials[0].trial.params.model_dump().items() if k != field}
    assert all({k: v for k, v in t.trial.params.model_dump().items() if k != field} == others
               for t in trials)
    # between consecutive trials: a 5-minute rest, then a fatigue reference twitch
    for before, after in itertools.pairwise(trials):
        between = steps[before.index + 1:after.index]
        assert [s.kind for s in between] == ["rest", "twitch"]
        assert between[0].duration_s == 300.0 and between[1].reference


def test_calibration_sweeps_the_thesis_rates_and_passes_the_120_pps_stimulator():
    schedule = plan_protocol(load_protocol(LIBRARY / "stimulation_calibration.yaml"), RigLimits())
    rates = [s.rate_pps for s in schedule.steps
             if isinstance(s, PlannedIsometric) and s.label == "tetanic fusion"]
    amplitudes = [s.amplitude_v for s in schedule.steps
                  if isinstance(s, PlannedIsometric) and s.label == "amplitude sweep"]
    assert rates == [30, 50, 70, 100, 110, 120]
    assert amplitudes == [1.5, 2, 2.5, 3, 3.5, 4, 4.5, 5, 6, 8, 10]  # up to the thesis's 5-10 V


# -- path-qualified errors -------------------------------------------------------------------------


def test_a_range_error_names_the_step_path_the_bound_and_the_value():
    errors = errors_of("""
        steps:
          - {kind: rest, duration_s: 1}
          - {kind: rest, duration_s: 1}
          - {kind: rest, duration_s: 1}
          - {kind: trial, gain: -1}
    """)
    assert errors == ["steps[3].gain: must be ≥ 0, got -1"]


def test_every_error_of_a_file_is_listed_at_once():
    errors = errors_of("""
        defaults: {mass_kg: 0, duration_s: 10}
        steps:
          - {kind: trial, offset: 1.5, gainn: 2, delay_ms: 20.3}
          - kind: set
            values: {offset: [0.1, 2.0], initial_height_m: [0.5], tau_s: [0.01]}
    """)
    assert errors == [
        "steps[0].offset: must be ≤ 1, got 1.5",
        "defaults.mass_kg: must be > 0, got 0",
        "steps[0].gainn: unknown field",
        "steps[0].delay_ms: must be a whole number of ticks (a multiple of dt = 0.5 ms), "
        "in [0, 1000], got 20.3",
        "steps[1].values.tau_s: unknown field",
        "steps[1].values.initial_height_m[0]: must be above landing_height_m = 0.99 "
        "(the hopper starts in flight), got 0.5",
        "steps[1].values.offset[1]: must be ≤ 1, got 2",
    ]


def test_structural_errors_are_path_qualified_too():
    with pytest.raises(ProtocolError) as info:
        parse_protocol(HEADER + textwrap.dedent("""
            steps:
              - {kind: hop}
              - {kind: rest, duration_s: -5}
              - {kind: repeat, count: 0, steps: [{kind: tetanus, rate_pps: 0}]}
              - {kind: set, mode: zip, values: {gain: [1, 2], offset: [0.1]}}
              - {kind: twitch, colour: red}
        """))
    assert info.value.errors == [
        "steps[0].kind: must be one of trial, rest, set, repeat, twitch, tetanus, "
        "force_frequency, amplitude, got 'hop'",
        "steps[1].duration_s: must be ≥ 0, got -5",
        "steps[2].count: must be ≥ 1, got 0",
        "steps[2].steps[0].rate_pps: must be > 0, got 0",
        "steps[3].values: zip needs lists of equal length, got gain: 2, offset: 1",
        "steps[4].colour: unknown field",
    ]


def test_an_unreadable_or_non_mapping_file_is_one_clear_error(tmp_path):
    with pytest.raises(ProtocolError, match=r"not valid YAML"):
        parse_protocol("steps: [")
    with pytest.raises(ProtocolError, match=r"must be a mapping"):
        parse_protocol("- 1\n- 2\n")
    with pytest.raises(ProtocolError, match=r"metadata: required field missing"):
        parse_protocol("steps: [{kind: rest, duration_s: 1}]")


# -- expansion -------------------------------------------------------------------------------------


def test_a_product_set_covers_every_combination_and_a_zip_pairs_them():
    product = plan("""
        steps:
          - kind: set
            duration_s: 5
            values: {gain: [1, 2], offset: [0.05, 0.1, 0.2]}
    """).steps
    assert [(s.trial.params.gain, s.trial.params.offset) for s in product] == [
        (1, 0.05), (1, 0.1), (1, 0.2), (2, 0.05), (2, 0.1), (2, 0.2)]
    zipped = plan("""
        steps:
          - kind: set
            mode: zip
            duration_s: 5
            values: {gain: [1, 2], offset: [0.05, 0.1]}
            between: [{kind: rest, duration_s: 60}]
    """).steps
    assert [s.kind for s in zipped] == ["trial", "rest", "trial"]
    assert [(s.trial.params.gain, s.trial.params.offset) for s in zipped[::2]] == [
        (1, 0.05), (2, 0.1)]


def test_layers_override_in_order_defaults_then_set_then_values():
    steps = plan("""
        defaults: {gain: 3, offset: 0.2, duration_s: 4, mass_kg: 0.0003}
        steps:
          - {kind: trial}
          - {kind: set, offset: 0.1, values: {t_ext_s: [0.5]}}
          - {kind: trial, n_hops: 4, gain: 1}
    """).steps
    p0, p1, p2 = (s.trial.params for s in steps)
    assert (p0.gain, p0.offset, p0.mass_kg) == (3, 0.2, 0.0003)
    assert (p1.gain, p1.offset, p1.t_ext_s) == (3, 0.1, 0.5)
    # n_hops at the step replaces the default duration_s, estimated per hop
    assert steps[2].n_hops == 4 and p2.gain == 1
    assert steps[2].duration_s == pytest.approx(4 * HOP_ESTIMATE_S)


def test_n_hops_trials_are_estimated_and_the_plan_says_so():
    schedule = plan("""
        steps:
          - {kind: trial, n_hops: 10, t_ext_s: 0.5}
          - {kind: rest, duration_s: 100}
    """)
    assert schedule.steps[0].duration_s == pytest.approx(10 * (HOP_ESTIMATE_S + 0.5))
    text = format_schedule(schedule)
    assert f"estimated at {HOP_ESTIMATE_S:g} s per hop" in text
    assert "120.0 s" in text  # total: 20 + 100


def test_repeat_inserts_between_only_between_passes():
    steps = plan("""
        steps:
          - kind: repeat
            count: 3
            steps: [{kind: twitch, reference: true}]
            between: [{kind: rest, duration_s: 10}]
    """).steps
    assert [s.kind for s in steps] == ["twitch", "rest", "twitch", "rest", "twitch"]


def test_the_content_hash_ignores_position_but_not_values():
    a, b, c = plan("""
        steps:
          - {kind: trial, gain: 2, duration_s: 3}
          - {kind: trial, gain: 2, duration_s: 3}
          - {kind: trial, gain: 2.5, duration_s: 3}
    """).steps
    assert a.content_hash() == b.content_hash() != c.content_hash()


# -- rig limits ------------------------------------------------------------------------------------


def test_a_protocol_beyond_the_rig_is_refused_at_plan_time_with_paths():
    errors = errors_of("""
        defaults: {amplitude_v: 12}
        abort: {force_limit_n: 8}
        steps:
          - {kind: trial, duration_s: 900, initial_height_m: 2.5}
          - {kind: force_frequency, rates_pps: [100, 150], train_s: 2}
    """, RigLimits())
    assert errors == [  # each once, though the amplitude applies to three steps
        "abort.force_limit_n: must be ≤ 5 N (the load cell's range), got 8",
        "steps[0].duration_s: must be ≤ 600 s of trial (max_trial_s), got 900",
        "steps[0].initial_height_m: must be ≤ 2 m of initial height (max_initial_height_m), "
        "got 2.5",
        "defaults.amplitude_v: must be ≤ 10 V of pulse amplitude (max_amplitude_v), got 12",
        "steps[1].train_s: must be ≤ 1 s of tetanic train (max_train_s), got 2",
        "steps[1].rates_pps[1]: must be ≤ 120 pps, the stimulator's max pulse rate "
        "(max_pulse_rate_pps), got 150",
    ]


def test_a_slower_stimulator_refuses_the_110_and_120_pps_calibration():
    loaded = load_protocol(LIBRARY / "stimulation_calibration.yaml")
    with pytest.raises(ProtocolError) as info:
        plan_protocol(loaded, RigLimits(max_pulse_rate_pps=100))
    assert info.value.errors == [
        f"steps[2].rates_pps[{i}]: must be ≤ 100 pps, the stimulator's max pulse rate "
        f"(max_pulse_rate_pps), got {rate}" for i, rate in ((4, 110), (5, 120))]


def test_an_n_hops_trial_is_checked_on_its_estimate():
    errors = errors_of("steps: [{kind: trial, n_hops: 500}]", RigLimits())
    assert errors == ["steps[0].n_hops: must be ≤ 600 s of trial (max_trial_s), "
                      "got 500 hops ≈ 750 s"]


# -- CLI -------------------------------------------------------------------------------------------


def write(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(HEADER + textwrap.dedent(text))
    return path


def test_cli_validate_lists_every_error_and_exits_non_zero(tmp_path, capsys):
    good = write(tmp_path, "good.yaml", "steps: [{kind: trial, duration_s: 2}]")
    bad = write(tmp_path, "bad.yaml", """
        steps:
          - {kind: trial, gain: -1}
          - {kind: trial, offset: 3}
    """)
    assert main(["protocol", "validate", str(good), str(bad)]) == 2
    out, err = capsys.readouterr()
    assert f"{good}: ok (1 steps" in out
    assert "steps[0].gain: must be ≥ 0, got -1" in err
    assert "steps[1].offset: must be ≤ 1, got 3" in err


def test_cli_validate_accepts_library_names(capsys):
    assert main(["protocol", "validate", "gain_set", "offset_set"]) == 0
    assert "gain_set: ok" in capsys.readouterr().out


def test_cli_plan_prints_the_schedule_and_total(capsys):
    assert main(["protocol", "plan", "initial_height_set"]) == 0
    out = capsys.readouterr().out
    assert "total: 14 steps (5 trials, 5 isometric, 4 rests)" in out
    assert "initial_height_m=1.188" in out


def test_cli_plan_refuses_beyond_the_given_limits(tmp_path, capsys):
    limits = tmp_path / "limits.yaml"
    limits.write_text("max_pulse_rate_pps: 100\n")
    assert main(["protocol", "plan", "stimulation_calibration", "--limits", str(limits)]) == 2
    assert "steps[2].rates_pps[4]: must be ≤ 100 pps" in capsys.readouterr().err


def test_cli_run_of_an_invalid_file_runs_nothing(tmp_path, capsys):
    bad = write(tmp_path, "bad.yaml", "steps: [{kind: trial, gain: -1}]")
    data = tmp_path / "data"
    assert main(["protocol", "run", str(bad), "--data-dir", str(data)]) == 2
    assert "steps[0].gain: must be ≥ 0, got -1" in capsys.readouterr().err
    assert not data.exists()


def test_cli_list_shows_every_shipped_protocol(capsys):
    assert main(["protocol", "list"]) == 0
    out = capsys.readouterr().out
    assert all(p.stem in out for p in SHIPPED)
