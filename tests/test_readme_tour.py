"""The README's tour, as written: every ``hilctl`` command it shows parses with the flags it
shows, and the tour runs from a new folder in the order a reader follows it.

The commands are read from the README itself, so a tour edited without its commands working
fails here. Placeholders a reader fills in (``RUN_ID``) take what the command before made; an
alternative (``--to nwb|parquet|mat|csv``) runs each way. The quick part runs in the default
suite; the protocol runs and the study (minutes each) run with ``-m slow``.
"""

from __future__ import annotations

import json
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from hilctl.cli import _command_in, build_parser

README = Path(__file__).resolve().parent.parent / "README.md"
#: The tour's commands that start a long-lived process (the operator service): their start is
#: the main job's own test (tests/test_api_lifecycle.py, test_foxglove.py), not a step here.
LONG_LIVED = ("hilctl serve",)


def tour_commands() -> list[str]:
    """Every ``hilctl ...`` in the README's tour section, its line breaks joined."""
    text = README.read_text()
    tour = text[text.index("## A tour"):text.index("\nBehind ")]
    found = re.findall(r"`(hilctl [^`]+)`", " ".join(tour.split()))
    return [c for c in found if not c.startswith(LONG_LIVED)]


def expanded(command: str) -> list[list[str]]:
    """The command's words, once per alternative of a ``a|b|c`` word."""
    words = shlex.split(command)
    runs = [[]]
    for word in words:
        options = word.split("|") if "|" in word and not word.startswith("-") else [word]
        runs = [[*run, option] for run in runs for option in options]
    return runs


def test_the_tour_shows_the_commands_this_test_runs():
    shown = tour_commands()
    assert len(shown) >= 15, shown
    written = {" ".join(w) for c in shown for w in expanded(c)}
    assert written - set(QUICK + SLOW) == set(), "tour commands no test runs"
    assert set(QUICK + SLOW) - written == set(), "commands run here that the tour no longer shows"


@pytest.mark.parametrize("words", [w for c in tour_commands() for w in expanded(c)],
                         ids=lambda w: " ".join(w))
def test_every_tour_command_parses_as_written(words):
    args = words[1:]
    build_parser(_command_in(args)).parse_args([a.replace("RUN_ID", "x") for a in args])


#: Tour commands whose end the README states is not a success, with the words that end says.
ENDS_AS_STATED = {"hilctl study run --rig lockstep": (1, "fatigue: reference twitch peak")}


def _run(words: list[str], cwd: Path, made: dict[str, str]) -> str:
    argv = [made.get(w, w) for w in words[1:]]
    done = subprocess.run([sys.executable, "-m", "hilctl.cli", *argv], cwd=cwd,
                          capture_output=True, text=True, timeout=1800, check=False)
    code, said = ENDS_AS_STATED.get(" ".join(words), (0, ""))
    assert done.returncode == code, f"{' '.join(words)}: exit {done.returncode}\n{done.stderr}"
    assert said in done.stderr and "Traceback" not in done.stderr
    return done.stdout


def _tour(commands: list[str], cwd: Path) -> None:
    made: dict[str, str] = {}
    for command in commands:
        out = _run(command.split(), cwd, made)
        if command.startswith("hilctl protocol run stimulation_calibration"):
            made["RUN_ID"] = re.search(r"^run (\S+): finished", out, re.M).group(1)
        if command.startswith("hilctl study run"):
            made["RUN_ID"] = re.search(r"^run (\S+): (finished|aborted)", out, re.M).group(1)
        if command.startswith("hilctl simulate --gain"):
            assert json.loads(out)["steady_apex_m"] > 0.0


#: In the order a reader follows the tour (each as the README writes it, an alternative each).
QUICK = [
    "hilctl simulate --gain 4 --offset 0.1 --json",
    "hilctl run --rig sim --out trial.mcap",
    "hilctl analyze trial.mcap",
    "hilctl report trial.mcap",
    "hilctl replay trial.mcap --verify",
    "hilctl export trial.mcap --to nwb",
    "hilctl export trial.mcap --to parquet",
    "hilctl export trial.mcap --to mat",
    "hilctl export trial.mcap --to csv",
    "hilctl sweep --gain 1:4:4 --offset 0.01:0.2:5 --duration-s 15 --out sweep/",
    "hilctl protocol plan gain_set",
    "hilctl study plan",
]
SLOW = [
    "hilctl protocol run stimulation_calibration --rig lockstep",
    "hilctl calibration show",
    "hilctl simulate --calibration RUN_ID",
    "hilctl protocol run gain_set --rig sim --time-scale 60",
    "hilctl study run --rig lockstep",
    "hilctl study report RUN_ID",
]


def test_the_quick_tour_runs_as_written(tmp_path):
    _tour(QUICK, tmp_path)
    assert (tmp_path / "trial.mcap").is_file() and (tmp_path / "sweep").is_dir()


@pytest.mark.slow
def test_the_long_tour_runs_as_written(tmp_path):
    _tour(SLOW, tmp_path)
