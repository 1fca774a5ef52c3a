"""Bounds that make a bad protocol cheap to refuse: expansion counted before it happens, YAML depth,
node count (aliases expanded) and size, on the loader, the CLI and the API."""

from __future__ import annotations

import textwrap

import pytest
from api_inprocess import AUTH, api_client

import hilctl.protocols.plan
from hilctl.cli import main
from hilctl.commands.protocol import LIBRARY
from hilctl.protocols.plan import expand
from hilctl.protocols.schema import (
    MAX_EXPANDED_STEPS,
    MAX_PROTOCOL_BYTES,
    MAX_STEP_DEPTH,
    MAX_YAML_DEPTH,
    ProtocolError,
    expanded_step_count,
    load_protocol,
    parse_protocol,
)

HEADER = "metadata: {name: t, version: '1', description: test}\n"
TWO_NESTED_REPEATS = HEADER + textwrap.dedent("""
    steps:
      - kind: repeat
        count: 1000
        steps:
          - kind: repeat
            count: 1000
            steps: [{kind: trial, duration_s: 1}]
""")
DEEP_YAML = HEADER + "steps: " + "[" * 1000 + "]" * 1000


def refusal(text: str | bytes) -> str:
    with pytest.raises(ProtocolError) as info:
        parse_protocol(text)
    return "\n".join(info.value.errors)


def nested_repeats(levels: int) -> str:
    """``levels`` levels of steps: ``levels - 1`` repeats around one rest."""
    step = "{kind: rest, duration_s: 1}"
    for _ in range(levels - 1):
        step = f"{{kind: repeat, count: 1, steps: [{step}]}}"
    return HEADER + f"steps: [{step}]\n"


@pytest.fixture
def no_expansion(monkeypatch):
    """Fail the test if any trial is resolved: the refusal must come before expansion."""
    def resolve(*args, **kwargs):
        raise AssertionError("a trial was expanded")

    monkeypatch.setattr(hilctl.protocols.plan, "resolve_trial", resolve)


def test_a_nested_repeat_bomb_is_refused_before_expansion_naming_the_limit(no_expansion):
    message = refusal(TWO_NESTED_REPEATS)
    assert f"steps: expands to 1000000 planned steps; the limit is {MAX_EXPANDED_STEPS}" in message


def test_three_levels_of_repeats_are_counted_not_walked(no_expansion):
    text = TWO_NESTED_REPEATS.replace("steps: [{kind: trial, duration_s: 1}]", textwrap.indent(
        "steps:\n  - {kind: repeat, count: 1000, steps: [{kind: trial, duration_s: 1}]}", " " * 8
    ).lstrip())
    assert "expands to 1000000000 planned steps" in refusal(text)


def test_a_product_set_bomb_is_refused_too(no_expansion):
    values = ", ".join(f"{name}: [{', '.join(str(i / 100) for i in range(1, 31))}]"
                       for name in ("gain", "offset", "t_ext_s"))
    text = HEADER + f"steps: [{{kind: set, values: {{{values}}}}}]\n"
    assert "expands to 27000 planned steps" in refusal(text)


@pytest.mark.parametrize("path", sorted(LIBRARY.glob("*.yaml")), ids=lambda p: p.stem)
def test_the_count_is_exactly_what_expansion_makes_for_the_library(path):
    loaded = load_protocol(path)
    assert expanded_step_count(loaded.protocol.steps) == len(expand(loaded).steps)


def test_the_count_is_exact_for_betweens_zips_and_rests():
    loaded = parse_protocol(HEADER + textwrap.dedent("""
        steps:
          - kind: repeat
            count: 3
            between: [{kind: rest, duration_s: 1}, {kind: twitch}]
            steps:
              - {kind: set, mode: zip, values: {gain: [1, 2], offset: [0.1, 0.2]},
                 between: [{kind: rest, duration_s: 2}]}
              - {kind: force_frequency, rates_pps: [10, 20, 30], rest_s: 0}
              - {kind: amplitude, amplitudes_v: [1, 2], rest_s: 5}
    """))
    assert expanded_step_count(loaded.protocol.steps) == len(expand(loaded).steps) == 31


def test_steps_nested_past_the_depth_limit_are_refused_and_at_it_accepted():
    parse_protocol(nested_repeats(MAX_STEP_DEPTH))
    message = refusal(nested_repeats(MAX_STEP_DEPTH + 1))
    assert (f"steps: nested {MAX_STEP_DEPTH + 1} levels deep (repeat and set steps hold steps); "
            f"the limit is {MAX_STEP_DEPTH} levels") in message


def test_yaml_nested_1000_deep_is_one_clear_error():
    assert refusal(DEEP_YAML) == f"(file): YAML nested more than {MAX_YAML_DEPTH} deep " \
                                 "(MAX_YAML_DEPTH)"


def test_an_alias_bomb_is_refused_by_its_expanded_node_count():
    lines = ["a0: &a0 [1, 2, 3, 4, 5, 6, 7, 8, 9, 10]"]
    lines += [f"a{i}: &a{i} [{', '.join([f'*a{i - 1}'] * 10)}]" for i in range(1, 9)]
    assert "more than 100000 YAML nodes, aliases expanded" in refusal("\n".join(lines))


def test_a_recursive_alias_is_refused():
    assert "an alias refers to the collection that contains it" in refusal("a: &a [*a]")


def test_a_file_over_the_size_limit_is_refused_unread(tmp_path):
    path = tmp_path / "big.yaml"
    path.write_text(HEADER + "# " + "x" * MAX_PROTOCOL_BYTES + "\nsteps: [{kind: rest}]\n")
    with pytest.raises(ProtocolError, match=f"larger than {MAX_PROTOCOL_BYTES} bytes"):
        load_protocol(path)


def test_a_binary_file_is_a_clean_yaml_error():
    assert refusal(b"\x89PNG\r\n\x1a\n\x00\x80\xff").startswith("not valid YAML")


@pytest.mark.parametrize("text", [DEEP_YAML, TWO_NESTED_REPEATS], ids=["deep", "bomb"])
def test_the_cli_exits_2_with_the_limit_named(tmp_path, capsys, text):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    assert main(["protocol", "validate", str(path)]) == 2
    err = capsys.readouterr().err
    assert "MAX_YAML_DEPTH" in err or "MAX_EXPANDED_STEPS" in err
    assert "Traceback" not in err


@pytest.mark.parametrize("text", [DEEP_YAML, TWO_NESTED_REPEATS], ids=["deep", "bomb"])
def test_the_api_answers_422_with_the_limit_named(tmp_path, text):
    with api_client(tmp_path) as c:
        r = c.post("/api/v1/protocols", json={"yaml": text}, headers=AUTH)
    assert r.status_code == 422, r.text
    assert "MAX_YAML_DEPTH" in r.json()["message"] or "MAX_EXPANDED_STEPS" in r.json()["message"]


def test_a_limits_file_nested_1000_deep_is_one_clear_error(tmp_path, capsys):
    path = tmp_path / "limits.yaml"
    path.write_text("max_trial_s: " + "[" * 1000 + "]" * 1000)
    assert main(["protocol", "plan", "gain_set", "--limits", str(path)]) == 2
    assert f"--limits {path}: 1 error(s):\n  (file): YAML nested more than {MAX_YAML_DEPTH} deep" \
        in capsys.readouterr().err
