"""The long commands' progress bar: on a terminal it shows where the work is; on a pipe (a log,
``--json`` read by a script) nothing but the command's own output is written.

The terminal is a real pseudo-terminal with a window size (tqdm sizes its bar from it).
"""

from __future__ import annotations

import fcntl
import json
import os
import pty
import struct
import subprocess
import sys
import termios
from pathlib import Path

import pytest

#: A short protocol: a twitch, a rest (waited out in 2 s), a 1 s trial.
PROTOCOL = """
metadata: {name: progress_probe, version: "1.0", description: "a twitch, a rest, a trial"}
defaults: {duration_s: 1.0}
steps:
  - {kind: twitch}
  - {kind: rest, duration_s: 2.0}
  - {kind: trial}
"""
BAR = "planned s"  # the protocol bar's own words


def _hilctl(*args: str) -> list[str]:
    return [sys.executable, "-P", "-m", "hilctl.cli", *args]


def _on_a_terminal(cmd: list[str], cwd: Path) -> tuple[int, str, str]:
    """Run ``cmd`` with stderr on a 40×120 pty (stdout piped): exit status, stdout, what the
    terminal showed."""
    controller, terminal = pty.openpty()
    fcntl.ioctl(terminal, termios.TIOCSWINSZ, struct.pack("HHHH", 40, 120, 0, 0))
    try:
        proc = subprocess.Popen(cmd, cwd=cwd, stdout=subprocess.PIPE, stderr=terminal)
    finally:
        os.close(terminal)
    shown = b""
    while True:
        try:
            chunk = os.read(controller, 65536)
        except OSError:  # EIO: the process closed its end
            break
        if not chunk:
            break
        shown += chunk
    os.close(controller)
    out = proc.stdout.read() if proc.stdout else b""
    return proc.wait(timeout=120), out.decode(), shown.decode(errors="replace")


def _piped(cmd: list[str], cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=300)


@pytest.fixture
def protocol(tmp_path: Path) -> Path:
    path = tmp_path / "progress_probe.yaml"
    path.write_text(PROTOCOL)
    return path


def test_a_protocol_run_shows_its_step_the_rest_and_the_time_left_on_a_terminal(
        tmp_path, protocol):
    status, out, shown = _on_a_terminal(
        _hilctl("protocol", "run", str(protocol), "--data-dir", "data"), tmp_path)
    assert status == 0, shown
    assert "step 1/3 twitch" in shown and "step 2/3 rest" in shown and "step 3/3 trial" in shown
    assert "rest 2 s left" in shown  # the countdown, from the rest's start
    assert BAR in shown and "<" in shown  # planned seconds, elapsed<remaining
    assert "finished 100%" in shown
    assert out.startswith("run ") and ": finished; 3 steps run" in out  # stdout: the result only


def test_a_piped_protocol_run_prints_its_result_and_no_bar(tmp_path, protocol):
    done = _piped(_hilctl("protocol", "run", str(protocol), "--data-dir", "data"), tmp_path)
    assert done.returncode == 0, done.stderr
    assert done.stdout.count("\n") == 1 and ": finished; 3 steps run" in done.stdout
    assert BAR not in done.stderr and "\r" not in done.stderr and "step 1/3" not in done.stderr


@pytest.fixture(scope="module")
def trial_file(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("replay") / "trial.mcap"
    done = _piped(_hilctl("run", "--rig", "lockstep", "--duration-s", "1", "--out", str(out)),
                  out.parent)
    assert done.returncode == 0, done.stderr
    return out


def test_replay_shows_its_ticks_on_a_terminal(trial_file):
    status, out, shown = _on_a_terminal(_hilctl("replay", str(trial_file), "--verify"),
                                        trial_file.parent)
    assert status == 0, shown
    assert "replay: 100%" in shown and "2.00k/2.00k" in shown
    assert out == "2000 ticks replayed, all outputs identical\n"


def test_replay_json_on_a_pipe_is_only_the_json(trial_file):
    done = _piped(_hilctl("replay", str(trial_file), "--json"), trial_file.parent)
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout)["ticks"] == 2000
    assert "replay:" not in done.stderr and "\r" not in done.stderr


SWEEP = ("sweep", "--gain", "1,2", "--duration-s", "1", "--jobs", "1", "--no-plots",
         "--out", "cells")


def test_a_sweep_shows_its_cells_on_a_terminal(tmp_path):
    status, out, shown = _on_a_terminal(_hilctl(*SWEEP), tmp_path)
    assert status == 0, shown
    assert "sweep: 100%" in shown and "2/2" in shown
    assert out.startswith("2 cells (2 run, 0 skipped)")


def test_a_sweeps_json_on_a_pipe_is_only_the_json(tmp_path):
    done = _piped(_hilctl(*SWEEP, "--json"), tmp_path)
    assert done.returncode == 0, done.stderr
    assert len(json.loads(done.stdout)["cells"]) == 2
    assert "sweep:" not in done.stderr and "\r" not in done.stderr
