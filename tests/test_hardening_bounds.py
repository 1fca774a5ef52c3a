"""No input multiplies memory or time (issue 26, D1, D2, D13, D14, D15): each bound refused with
exit 2 (a 4xx on the API), one message naming the bound and its value, no traceback, no output.

Each case is the issue's reproduction: a 10 KiB label under repeat 1000 × repeat 10 (102 MB
accepted), a 100 KiB anchor behind hundreds of aliases (a 92 MB refusal), ``--n-sub 100000000``
and ``--gain 0:1:100000000`` (past 60 s), ``--time-scale 1e-320`` (OverflowError), a stimulator
whose replies are corrupted (a traceback at configure).
"""

from __future__ import annotations

import json

import pytest
from api_inprocess import AUTH, api_client

from hilctl.cli import main
from hilctl.commands.simulate import MAX_N_SUB
from hilctl.echo import MAX_ECHO_CHARS
from hilctl.offline.sweep import MAX_AXIS_VALUES, MAX_SWEEP_CELLS
from hilctl.protocols.errors import MAX_LISTED_PROBLEMS
from hilctl.protocols.runner import TIME_SCALE_RANGE
from hilctl.protocols.schema import MAX_EXPANDED_LABEL_CHARS, MAX_LABEL_CHARS
from hilctl.recording.trial_log import read_trial_log

#: The longest refusal any of these may make (the issue's were 92 and 102 MB): at most
#: MAX_LISTED_PROBLEMS problems of one cut value each, which the API's answer gives three times
#: (its ``message``, each problem's ``msg`` and ``message``).
MAX_REFUSAL_BYTES = 64_000


def protocol(steps: str) -> str:
    return (f"metadata: {{name: big, version: '1', description: amplified}}\n"
            f"steps:\n{steps}")


#: D1: repeat 1000 × repeat 10 × a rest with a 10 KiB label.
LONG_LABEL = protocol(
    "  - kind: repeat\n    count: 1000\n    steps:\n      - kind: repeat\n        count: 10\n"
    f"        steps:\n          - {{kind: rest, duration_s: 1, label: {'x' * 10240}}}\n")
#: D1 within each label's bound: 10 000 rests of a 200-character label, 2 000 000 characters.
MANY_LABELS = protocol(
    "  - kind: repeat\n    count: 1000\n    steps:\n      - kind: repeat\n        count: 10\n"
    f"        steps:\n          - {{kind: rest, duration_s: 1, label: {'x' * MAX_LABEL_CHARS}}}\n")
#: D2: one 100 KiB anchor and 299 aliases of it, each a bad value.
ALIASES = protocol(f"  - {{kind: trial, gain: &big {'y' * 100 * 1024}}}\n"
                   + "".join(f"  - {{kind: trial, gain: *big, label: step{i}}}\n"
                             for i in range(1, 300)))


def refusal(argv: list[str], capsys) -> str:
    status = main(argv)
    captured = capsys.readouterr()
    assert status == 2, captured
    assert "Traceback" not in captured.err
    assert len(captured.err.encode()) < MAX_REFUSAL_BYTES, len(captured.err)
    return captured.err


@pytest.mark.parametrize("action", ["validate", "plan"])
def test_a_long_label_under_repeats_is_refused_at_its_bound(action, tmp_path, capsys):
    path = tmp_path / "big.yaml"
    path.write_text(LONG_LABEL)
    err = refusal(["protocol", action, str(path)], capsys)
    assert f"at most {MAX_LABEL_CHARS} characters" in err


def test_labels_multiplied_by_their_repeats_are_refused_naming_the_total(tmp_path, capsys):
    path = tmp_path / "many.yaml"
    path.write_text(MANY_LABELS)
    err = refusal(["protocol", "plan", str(path)], capsys)
    assert f"2000000 characters over the planned steps; the limit is " \
           f"{MAX_EXPANDED_LABEL_CHARS} (MAX_EXPANDED_LABEL_CHARS)" in err


def test_aliases_of_a_large_value_make_a_short_refusal(tmp_path, capsys):
    path = tmp_path / "aliases.yaml"
    path.write_text(ALIASES)
    err = refusal(["protocol", "validate", str(path)], capsys)
    assert "300 error(s)" in err
    assert f"… and {300 - MAX_LISTED_PROBLEMS} more" in err
    assert f"({100 * 1024} characters)" in err  # the value is cut, its length said
    assert max(len(line) for line in err.splitlines()) < 2 * MAX_ECHO_CHARS + 200


@pytest.mark.parametrize(("text", "expected"), [
    (LONG_LABEL, f"at most {MAX_LABEL_CHARS} characters"),
    (MANY_LABELS, "(MAX_EXPANDED_LABEL_CHARS)"),
    (ALIASES, f"… and {300 - MAX_LISTED_PROBLEMS} more"),
])
def test_the_api_refuses_amplified_protocols_with_a_short_message(tmp_path, text, expected):
    with api_client(tmp_path) as client:
        r = client.post("/api/v1/protocols", json={"yaml": text}, headers=AUTH)
        assert r.status_code == 422, r.text[:500]
        assert len(r.content) < MAX_REFUSAL_BYTES, len(r.content)
        assert expected in r.json()["message"]
        assert client.get("/api/v1/protocols/big", headers=AUTH).status_code == 404


# -- D13: counts -----------------------------------------------------------------------------------


def test_sub_steps_are_bounded_naming_the_bound(capsys):
    err = refusal(["simulate", "--n-sub", "100000000", "--duration-s", "0.1"], capsys)
    assert f"--n-sub = 100000000: must be a whole number from 1 to {MAX_N_SUB} (MAX_N_SUB" in err


@pytest.mark.parametrize(("flags", "expected"), [
    (["--gain", "0:1:100000000", "--offset", "0.1"],
     f"count 100000000; the limit is {MAX_AXIS_VALUES} values per axis (MAX_AXIS_VALUES)"),
    (["--gain", ",".join(str(i) for i in range(20_000)), "--offset", "0.1"],
     f"20000 values; the limit is {MAX_AXIS_VALUES} per axis (MAX_AXIS_VALUES)"),
    (["--gain", f"0:1:{MAX_AXIS_VALUES}", "--offset", f"0:1:{MAX_AXIS_VALUES}"],
     f"the grid has {MAX_AXIS_VALUES ** 2} cells ({MAX_AXIS_VALUES} × {MAX_AXIS_VALUES} × 1 × 1);"
     f" the limit is {MAX_SWEEP_CELLS} (MAX_SWEEP_CELLS)"),
])
def test_a_sweep_grid_is_bounded_before_it_is_built(flags, expected, tmp_path, capsys):
    out = tmp_path / "sweep"
    err = refusal(["sweep", *flags, "--duration-s", "0.1", "--out", str(out)], capsys)
    assert expected in err
    assert not out.exists()


def test_the_duplicate_check_names_each_repeated_value_once(capsys, tmp_path):
    values = [str(i) for i in range(MAX_AXIS_VALUES - 2)] + ["3", "7"]
    err = refusal(["sweep", "--gain", ",".join(values), "--offset", "0.1", "--duration-s", "0.1",
                   "--out", str(tmp_path / "s")], capsys)
    assert "repeated value(s) 3.0, 7.0" in err


# -- D14, D15 --------------------------------------------------------------------------------------


@pytest.mark.parametrize("scale", ["1e-320", "0", "-1", "nan", "inf", "1e10"])
def test_a_time_scale_out_of_range_is_refused_before_the_run_starts(scale, tmp_path, capsys):
    data = tmp_path / "data"
    with pytest.raises(SystemExit) as info:
        main(["protocol", "run", "fatigue_monitor", "--rig", "offline", "--time-scale", scale,
              "--data-dir", str(data)])
    err = capsys.readouterr().err
    assert info.value.code == 2
    low, high = TIME_SCALE_RANGE
    assert f"must be from {low:g} to {high:g}" in err
    assert not data.exists()  # no run directory, no registry


def test_a_rig_that_does_not_answer_its_configuration_is_a_failed_trial(tmp_path, capsys):
    """The stimulator's replies corrupted: a failed trial of no ticks, said in the JSON and kept
    in its file (its fault event and END), not a traceback with neither."""
    out = tmp_path / "t.mcap"
    status = main(["run", "--rig", "lockstep", "--faults", "corrupt=0.5", "--duration-s", "0.1",
                   "--out", str(out), "--json"])
    captured = capsys.readouterr()
    assert status == 1
    assert "Traceback" not in captured.err
    result = json.loads(captured.out)
    assert (result["status"], result["ticks"], result["out"]) == ("failed", 0, str(out))
    [fault] = result["faults"]
    assert fault["reason"] == "rig_start" and "no reply to STATUS" in fault["detail"]
    log = read_trial_log(out)
    assert [e["detail"] for e in log.events if e["kind"] == "fault"] == [fault]
    summary = log.metadata["hilctl.summary"]
    assert (summary["status"], summary["tick"]) == ("failed", 0), summary
    assert log.problem() is None  # a whole file, finished by its recorder
