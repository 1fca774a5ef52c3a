"""Every file a command reads (issue 26, D9 and D10), named as a special file: refused by its type
before it is opened, with one message and exit 2, no traceback, nothing left behind.

``protocol plan X --limits /dev/zero`` read until the machine ran out of memory; ``replay``,
``ddf`` and ``workloop`` on ``/dev/zero`` ended in ``MemoryError``; a FIFO hung every reader for
good. :data:`INPUTS` holds every flag or positional naming a file a command reads — the parsers'
path flags that are not outputs (tests/test_hardening_paths.py holds the two lists equal, so a
new one must be added here) — and each is tried against every special file of :data:`SPECIALS`.

The cases run in one child process under a timeout (tests/cli_probe.py): a reader that blocks on
the FIFO fails its case by name instead of hanging the suite.
"""

from __future__ import annotations

import os
import socket

import pytest
from cli_probe import run_cases

#: (sub-command and flag) → its command line, ``{}`` standing for the file named.
INPUTS: dict[str, list[str]] = {
    "simulate --calibration": ["simulate", "--duration-s", "0.1", "--calibration", "{}"],
    "run --rig": ["run", "--rig", "{}", "--duration-s", "0.1"],
    "run --calibration": ["run", "--rig", "lockstep", "--duration-s", "0.1",
                          "--calibration", "{}"],
    "serve --rig": ["serve", "--rig", "{}", "--port", "1"],
    "serve --calibration": ["serve", "--sim", "--calibration", "{}", "--port", "1"],
    "protocol validate files": ["protocol", "validate", "{}"],
    "protocol plan file": ["protocol", "plan", "{}"],
    "protocol plan --limits": ["protocol", "plan", "fatigue_monitor", "--limits", "{}"],
    "protocol run file": ["protocol", "run", "{}", "--data-dir", "data"],
    "protocol run --calibration": ["protocol", "run", "fatigue_monitor", "--rig", "lockstep",
                                   "--data-dir", "data", "--calibration", "{}"],
    "protocol run --limits": ["protocol", "run", "fatigue_monitor", "--data-dir", "data",
                              "--limits", "{}"],
    "protocol plan --calibration": ["protocol", "plan", "fatigue_monitor", "--rig", "offline",
                                    "--calibration", "{}"],
    "study plan file": ["study", "plan", "{}"],
    "study plan --calibration": ["study", "plan", "fatigue_monitor", "--calibration", "{}"],
    "study plan --limits": ["study", "plan", "fatigue_monitor", "--limits", "{}"],
    "study run file": ["study", "run", "{}", "--data-dir", "data"],
    "study run --calibration": ["study", "run", "fatigue_monitor", "--data-dir", "data",
                                "--calibration", "{}"],
    "study run --limits": ["study", "run", "fatigue_monitor", "--data-dir", "data",
                           "--limits", "{}"],
    "canopen scan --rig": ["canopen", "scan", "--rig", "{}"],
    "canopen info --rig": ["canopen", "info", "1", "--rig", "{}"],
    "canopen bringup --rig": ["canopen", "bringup", "--rig", "{}"],
    "calibration show ref": ["calibration", "show", "{}"],
    "analyze trial": ["analyze", "{}"],
    "report target": ["report", "{}", "--out", "r.html"],
    "export target": ["export", "{}", "--to", "parquet", "--out", "x.parquet"],
    "replay trial": ["replay", "{}", "--verify"],
    "recover path": ["recover", "{}"],
    "ddf file": ["ddf", "{}"],
    "workloop file": ["workloop", "{}"],
    "loop --rig": ["loop", "--socket", "l.sock", "--data-dir", "data", "--rig", "{}"],
    "loop --calibration": ["loop", "--socket", "l.sock", "--data-dir", "data", "--rig", "sim",
                           "--calibration", "{}"],
    "bench loop --rig": ["bench", "loop", "--seconds", "0.1", "--rig", "{}"],
    "bench loop --calibration": ["bench", "loop", "--seconds", "0.1", "--calibration", "{}"],
}

#: special file → (its path relative to the scratch directory, or absolute; the words of the
#: refusal). The oversized file is sparse, 5 GiB: past every reader's limit (the trial files'
#: 4 GiB the highest), it takes no disk.
SPECIALS: dict[str, tuple[str, str]] = {
    "fifo": ("fifo", "is a FIFO"),
    "/dev/zero": ("/dev/zero", "is a character device"),
    "/dev/urandom": ("/dev/urandom", "is a character device"),
    "socket": ("listening.sock", "is a socket"),
    "directory": ("folder", "is a directory"),
    "/proc/self/mem": ("/proc/self/mem", "is a file of /proc or /sys"),
    "5 GiB file": ("huge.bin", "larger than"),
}
#: A directory is what these name anyway (a run's directory, a run id looked up in the registry).
DIRECTORY_ACCEPTED = {"report target", "export target", "calibration show ref",
                      "simulate --calibration",
                      "protocol plan --calibration", "study plan --calibration",
                      "study run --calibration",
                      "run --calibration", "serve --calibration", "protocol run --calibration",
                      "loop --calibration", "bench loop --calibration"}
#: No sub-command's refusal is longer (a protocol's lists its file and the problem).
MAX_REFUSAL_CHARS = 600


def cases() -> list[tuple[str, str]]:
    return [(flag, special) for flag in INPUTS for special in SPECIALS
            if not (special == "directory" and flag in DIRECTORY_ACCEPTED)]


@pytest.fixture(scope="module")
def outcomes(tmp_path_factory):
    """Every case's outcome, from one child process run in a scratch directory that holds the
    special files."""
    scratch = tmp_path_factory.mktemp("inputs")
    os.mkfifo(scratch / "fifo")
    (scratch / "folder").mkdir()
    with open(scratch / "huge.bin", "wb") as f:
        f.truncate(5 * 1024**3)
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    listener.bind(str(scratch / "listening.sock"))
    listener.listen(1)
    try:
        lines = {f"{flag} <{special}>": [a.replace("{}", SPECIALS[special][0])
                                         for a in INPUTS[flag]]
                 for flag, special in cases()}
        yield run_cases(lines, scratch)
    finally:
        listener.close()


@pytest.mark.parametrize(("flag", "special"), cases(), ids=[f"{f} <{s}>" for f, s in cases()])
def test_a_special_file_is_refused_by_its_type_with_one_message(outcomes, flag, special):
    outcome = outcomes.get(f"{flag} <{special}>")
    assert outcome is not None, "not reached: an earlier case hung"
    assert not outcome.get("hung"), f"hung reading it: {outcome}"
    assert not outcome["traceback"], outcome["err"]
    assert outcome["code"] == 2, outcome
    err = outcome["err"].strip()
    assert SPECIALS[special][1] in err, err
    assert len(err) < MAX_REFUSAL_CHARS, err
    assert outcome["touched"] == [], "a refused command left something behind"

