"""Fuzzing what the first fuzz suites did not reach (issue 26, item 10): output paths, special
files named as inputs, and inputs that grow when expanded.

* Output paths: generated from parts that each stood for a defect (a directory, the user's file,
  a FIFO, a device, a live socket, ``/proc``, a name past NAME_MAX, a missing parent, a file as a
  parent) through every check of :mod:`hilctl.output_paths`: each is accepted or refused with an
  :class:`OutputPathError`, and neither deletes, changes nor creates anything.
* Special files: every reader's limit applied to generated paths among the same parts and the
  devices of ``/dev`` and ``/proc``: read within the limit or refused with an
  :class:`InputFileError`, never blocking (a FIFO among them) and never reading past the limit.
* Amplification: protocols built of nested repeats, sets, long labels and YAML aliases: refused
  with a :class:`ProtocolError` of at most MAX_LISTED_PROBLEMS lines, or planned to a schedule
  whose text stays within the bounds the schema states.

Deterministic (conftest.py's profile). The counts are printed at the end (``pytest -s``) and
quoted in docs/reliability.md.
"""

from __future__ import annotations

import os
import socket
import tempfile
from collections import Counter
from pathlib import Path

import pytest
import yaml
from cli_probe import snapshot
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hilctl.echo import MAX_ECHO_CHARS
from hilctl.input_files import (
    MAX_CALIBRATION_BYTES,
    MAX_DDF_BYTES,
    MAX_TRIAL_FILE_BYTES,
    InputFileError,
    read_input,
)
from hilctl.output_paths import OutputFile, OutputPathError, output_dir, socket_path
from hilctl.protocols.errors import MAX_LISTED_PROBLEMS
from hilctl.protocols.plan import format_schedule, plan_protocol
from hilctl.protocols.schema import (
    MAX_EXPANDED_LABEL_CHARS,
    MAX_EXPANDED_STEPS,
    MAX_PROTOCOL_BYTES,
    ProtocolError,
    parse_protocol,
)

TRIED: Counter[str] = Counter()
REFUSED: Counter[str] = Counter()
FUZZ = settings(max_examples=200, suppress_health_check=[HealthCheck.too_slow,
                                                         HealthCheck.function_scoped_fixture])


@pytest.fixture(scope="module", autouse=True)
def report_counts():
    yield
    for target in sorted(TRIED):
        print(f"\nfuzz {target}: {TRIED[target]} inputs, {REFUSED[target]} refused cleanly, "
              f"{TRIED[target] - REFUSED[target]} accepted")


@pytest.fixture(scope="module")
def scratch():
    """A directory of the things a path may run into, and a listening socket among them."""
    with tempfile.TemporaryDirectory() as folder:
        root = Path(folder)
        (root / "dir").mkdir()
        (root / "precious.txt").write_text("data\n")
        (root / "trial.mcap").write_bytes(b"\x89MCAP0\r\n" + bytes(16))
        (root / "empty").touch()
        os.mkfifo(root / "fifo")
        with open(root / "sparse", "wb") as f:
            f.truncate(MAX_TRIAL_FILE_BYTES + 1)
        listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        listener.bind(str(root / "live.sock"))
        listener.listen(1)
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as stale:
            stale.bind(str(root / "stale.sock"))
        try:
            yield root
        finally:
            listener.close()


LOCAL_PARTS = ["dir", "precious.txt", "trial.mcap", "empty", "fifo", "sparse", "live.sock",
               "stale.sock", "missing", "new.out", "n" * 256, "n" * 200, "..", "."]
ROOTS = ["/dev/null", "/dev/full", "/dev/zero", "/proc", "/proc/self/mem", "/sys/kernel",
         "/dev/urandom"]
PATHS = st.one_of(
    st.lists(st.sampled_from(LOCAL_PARTS), min_size=1, max_size=2).map(lambda p: ("local", p)),
    st.tuples(st.sampled_from(ROOTS), st.lists(st.sampled_from(["x", "new.out"]), max_size=2))
    .map(lambda t: ("absolute", [t[0], *t[1]])),
)


def _path(scratch: Path, generated) -> str:
    where, parts = generated
    return os.path.join(scratch if where == "local" else "", *parts)


OUTPUT_CHECKS = {"trial file": OutputFile(b"\x89MCAP0\r\n", "an MCAP"), "directory": output_dir,
                 "socket": socket_path}


@FUZZ
@given(st.sampled_from(sorted(OUTPUT_CHECKS)), PATHS)
def test_fuzz_output_paths(scratch, kind, generated):
    path = _path(scratch, generated)
    before = snapshot(scratch)
    try:
        OUTPUT_CHECKS[kind](path)
    except OutputPathError as exc:
        assert str(exc) and len(str(exc)) < 3 * MAX_ECHO_CHARS + 300
        refused = True
    else:
        refused = False
    assert snapshot(scratch) == before, "a check changed what stands there"
    TRIED[f"output path ({kind})"] += 1
    REFUSED[f"output path ({kind})"] += refused


READER_LIMITS = {"protocol": MAX_PROTOCOL_BYTES, "calibration": MAX_CALIBRATION_BYTES,
                 ".ddf file": MAX_DDF_BYTES}


@FUZZ
@given(st.sampled_from(sorted(READER_LIMITS)), PATHS)
def test_fuzz_special_files_as_inputs(scratch, what, generated):
    path = _path(scratch, generated)
    try:
        data = read_input(path, what, READER_LIMITS[what])
    except InputFileError as exc:
        assert str(exc).startswith(what) and len(str(exc)) < 2 * MAX_ECHO_CHARS + 200
        refused = True
    else:
        assert len(data) <= READER_LIMITS[what]
        assert os.path.isfile(path)
        refused = False
    TRIED["input file (special files)"] += 1
    REFUSED["input file (special files)"] += refused


# -- amplification ---------------------------------------------------------------------------------

LABELS = st.sampled_from([None, "a", "x" * 200, "x" * 201, "y" * 5000])
LEAVES = st.one_of(
    st.builds(lambda label: {"kind": "rest", "duration_s": 1, "label": label}, LABELS),
    st.builds(lambda label, gain: {"kind": "trial", "gain": gain, "label": label}, LABELS,
              st.sampled_from([4.0, "*big", "z" * 3000])),
)


def _nest(children):
    return st.one_of(
        st.builds(lambda count, steps, label: {"kind": "repeat", "count": count, "steps": steps,
                                               "label": label},
                  st.sampled_from([1, 10, 100, 1000]), st.lists(children, min_size=1, max_size=3),
                  LABELS),
        st.builds(lambda n, label: {"kind": "set", "label": label,
                                    "values": {"gain": [1.0 + i / 10 for i in range(n)],
                                               "offset": [0.1, 0.2]}},
                  st.sampled_from([1, 10, 100]), LABELS),
    )


AMPLIFIED = st.lists(st.recursive(LEAVES, _nest, max_leaves=8), min_size=1, max_size=3)


def _document(steps) -> str:
    """The protocol's YAML, the string ``*big`` made an alias of a 100 KiB value anchored in a
    first step (where it is refused, as each of its aliases)."""
    if "'*big'" in repr(steps):
        steps = [{"kind": "trial", "gain": "&big"}, *steps]
    text = yaml.safe_dump({"metadata": {"name": "amp", "version": "1", "description": "d"},
                           "steps": steps}, width=1 << 20)
    return text.replace("'&big'", "&big " + "b" * 100 * 1024).replace("'*big'", "*big")


@FUZZ
@given(AMPLIFIED)
def test_fuzz_protocol_amplification(steps):
    text = _document(steps)
    try:
        schedule = plan_protocol(parse_protocol(text))
    except ProtocolError as exc:
        assert len(exc.errors) <= MAX_LISTED_PROBLEMS
        assert len(str(exc)) < MAX_LISTED_PROBLEMS * (2 * MAX_ECHO_CHARS + 200)
        refused = True
    else:
        assert len(schedule.steps) <= MAX_EXPANDED_STEPS
        labels = sum(len(getattr(s, "label", None) or "") for s in schedule.steps)
        assert labels <= MAX_EXPANDED_LABEL_CHARS
        assert len(format_schedule(schedule)) < 200 * MAX_EXPANDED_STEPS + labels
        refused = False
    TRIED["protocol amplification"] += 1
    REFUSED["protocol amplification"] += refused
