"""Fuzzing the trial-file readers: real trial files, truncated and bit-flipped, through
``hilctl replay``, ``analyze`` and ``recover`` (the CLI, in this process). Every file is read, or
refused with one message and exit 2 — never an uncaught exception; a cut or damaged file is never
replayed or scored as if whole; what ``recover`` rebuilds reads back as intact.

Two base files: a real-time trial (the loop on the lock-step rig, recorded by the recorder through
the ring: several chunks, metadata, events, the END summary) and an offline ``simulate`` file.
Deterministic (conftest.py's ``deterministic`` profile) and bounded in examples; the counts are
printed at the end of the module (``pytest -s``) and quoted in the README's Reliability section.
"""

from __future__ import annotations

import contextlib
import io
import json
import tempfile
from collections import Counter
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from loop_helpers import make_runtime
from test_ring import tick_values

from hilctl.cli import main
from hilctl.offline.trials import write_offline_log
from hilctl.recording import trial_log
from hilctl.recording.recorder import Recorder
from hilctl.recording.ring import TickRing
from hilctl.recording.trial_log import read_trial_log
from hilctl.virtual_env.params import ModelParams, Trial
from hilctl.virtual_env.simulation import simulate

TRIED: Counter[str] = Counter()
REFUSED: Counter[str] = Counter()
FUZZ = settings(max_examples=200, suppress_health_check=[HealthCheck.too_slow], database=None)
TRIAL = Trial(params=ModelParams(), duration_s=0.4)
#: The base files' time base: fixed, so the same bytes are fuzzed on every run.
START_TIME_NS = 1_700_000_000_000_000_000


@pytest.fixture(scope="module", autouse=True)
def report_counts():
    yield
    for target in sorted(TRIED):
        print(f"\nfuzz {target}: {TRIED[target]} files, {REFUSED[target]} refused cleanly, "
              f"{TRIED[target] - REFUSED[target]} read")


def write_realtime_trial(out: Path) -> Path:
    """A real-time trial's file, written as ``hilctl run`` writes one (the loop on the lock-step
    rig, recorded through the ring), stamped from START_TIME_NS."""
    runtime, _ = make_runtime()
    try:
        metadata = runtime.trial_metadata(TRIAL, {"kind": "lockstep"}, "realtime")
        with TickRing.create(capacity=2**12) as ring:
            recorder = Recorder(ring, out, metadata, TRIAL.params.dt_s, START_TIME_NS,
                                flush_every_ticks=100)
            runtime.run_trial(TRIAL, ring)
            while not recorder.ended and recorder.poll():
                pass
            recorder.close()
    finally:
        runtime.close()
    return out


def _offline_file(folder: Path) -> bytes:
    out = folder / "offline.mcap"
    with pytest.MonkeyPatch.context() as patch:  # simulate's time base is the wall clock
        patch.setattr(trial_log, "time_ns", lambda: START_TIME_NS)
        write_offline_log(out, TRIAL, simulate(TRIAL), "offline")
    return out.read_bytes()


@pytest.fixture(scope="module")
def originals():
    with tempfile.TemporaryDirectory() as folder:
        scratch = Path(folder)
        yield scratch, {"realtime": write_realtime_trial(scratch / "realtime.mcap").read_bytes(),
                        "offline": _offline_file(scratch)}


def _cli(*argv: str) -> tuple[int, str]:
    """Run ``hilctl ARGV`` here: (exit status, stderr). Any exception it lets out fails."""
    err = io.StringIO()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
        status = main(list(argv))
    return status, err.getvalue()


def _clean(status: int, stderr: str, command: str) -> bool:
    """Read (0, or 1: replay found differences) or refused with one message (2); True if
    refused."""
    assert status in (0, 1, 2), (command, status, stderr)
    assert "Traceback" not in stderr, stderr
    if status == 2:
        assert stderr.startswith(f"hilctl {command}: ") and stderr.strip(), stderr
    return status == 2


def _check_file(path: Path, whole: bool, base: str) -> None:
    """replay and analyze ``path``, then recover it and read back what was rebuilt."""
    log_problem = None
    with contextlib.suppress(ValueError):
        log_problem = read_trial_log(path).problem()
    for command in ("replay", "analyze"):
        status, stderr = _cli(command, str(path))
        refused = _clean(status, stderr, command)
        TRIED[f"{command} ({base})"] += 1
        REFUSED[f"{command} ({base})"] += refused
        if log_problem is not None:  # damaged or cut short: never replayed or scored
            assert refused and log_problem.split(":")[0] in stderr, (command, stderr)
        assert whole or refused or status in (0, 1)
    fixed = path.with_name(path.name + ".fixed.mcap")
    status, stderr = _cli("recover", str(path), "--out", str(fixed))
    TRIED[f"recover ({base})"] += 1
    REFUSED[f"recover ({base})"] += _clean(status, stderr, "recover")
    if status == 0 and fixed.exists():
        assert read_trial_log(fixed).problem() is None, "what recover rebuilt reads as intact"
        for command in ("replay", "analyze"):
            _clean(*_cli(command, str(fixed)), command)
        fixed.unlink()


_DAMAGE = st.tuples(st.sampled_from(["realtime", "offline"]),
                    st.sampled_from(["cut", "flip", "flips", "cut+flip"]), st.integers(0, 2**31))


def _mutate(data: bytes, how: str, seed: int) -> bytes:
    """``data`` cut at a point, or with one or a few bits flipped, chosen from ``seed``."""
    out = bytearray(data)
    positions = [(seed * (i + 1) * 2654435761) % (8 * len(data)) for i in range(4)]
    if how in ("flip", "cut+flip"):
        out[positions[0] // 8] ^= 1 << positions[0] % 8
    elif how == "flips":
        for p in positions:
            out[p // 8] ^= 1 << p % 8
    if how in ("cut", "cut+flip"):
        del out[seed % len(data):]
    return bytes(out)


def test_damaged_trial_files_are_read_or_refused_cleanly(originals):
    scratch, files = originals

    @FUZZ
    @given(_DAMAGE)
    def check(case):
        base, how, seed = case
        data = _mutate(files[base], how, seed)
        path = scratch / f"{base}-damaged.mcap"
        path.write_bytes(data)
        _check_file(path, data == files[base], base)

    check()
    assert sum(TRIED.values()) > 0


@pytest.mark.parametrize("base", ["realtime", "offline"])
def test_a_file_cut_short_is_incomplete_from_its_last_tick(originals, base):
    """The issue's case: a file cut to its first part replayed as complete, exit 0."""
    scratch, files = originals
    path = scratch / f"{base}-cut.mcap"
    path.write_bytes(files[base][:len(files[base]) // 2])
    log = read_trial_log(path)
    last = int(log.columns["tick"][-1])
    for command in ("replay", "analyze"):
        status, stderr = _cli(command, str(path))
        assert status == 2, stderr
        assert f"incomplete: the file ends after tick {last} ({last + 1} of the trial's " \
               f"{TRIAL.ticks} ticks)" in stderr and "run 'hilctl recover'" in stderr, stderr
    status, stderr = _cli("recover", str(path))
    assert status == 0
    assert read_trial_log(path).problem() is None
    assert "recovered by 'hilctl recover'" in (read_trial_log(path).partial() or "")


def test_a_damaged_chunk_in_a_whole_file_is_found_and_recovered(originals):
    """A bit flipped inside a chunk of a file its writer finished: the footer and index are fine,
    so only the chunk's CRC shows it. replay names the chunk and the last intact tick; recover
    rebuilds the intact part (not 'complete; left alone') and says how much of the trial it kept."""
    scratch, files = originals
    data = bytearray(files["realtime"])
    data[len(data) // 2] ^= 0x10
    path = scratch / "flipped.mcap"
    path.write_bytes(bytes(data))
    status, stderr = _cli("replay", str(path))
    assert status == 2 and "damaged: the chunk record at byte " in stderr, stderr
    assert "intact up to tick " in stderr and "run 'hilctl recover'" in stderr, stderr
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(["recover", str(path)]) == 0
    kept = read_trial_log(path)
    assert kept.problem() is None
    assert f"recovered {len(kept.columns['tick'])} of the trial's {TRIAL.ticks} ticks" in (
        out.getvalue())
    status, _ = _cli("replay", str(path))
    assert status == 0


def test_analyze_and_report_say_a_recovered_file_is_not_the_whole_trial(originals):
    scratch, files = originals
    path = scratch / "recovered.mcap"
    path.write_bytes(files["realtime"][:len(files["realtime"]) * 2 // 3])
    assert _cli("recover", str(path))[0] == 0
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(["analyze", str(path), "--json"]) == 0
        assert main(["report", str(path)]) == 0
    summary = json.loads(out.getvalue().splitlines()[0])
    assert summary["complete"] is False
    assert summary["note"].startswith("recovered by 'hilctl recover': it holds tick ")
    html = path.with_suffix(".html").read_text()
    assert "Not the whole trial: recovered by &#x27;hilctl recover&#x27;" in html


def test_a_file_with_ticks_lost_inside_is_not_scored_or_sent_to_recover(tmp_path):
    """The issue's service trial: ticks the ring refused left gaps (7,988 of 42,031), yet the
    file was scored and replay sent the operator to 'recover', which found the file complete."""
    path = tmp_path / "gaps.mcap"
    with TickRing.create(capacity=16) as ring:
        recorder = Recorder(ring, path, {"hilctl.params": TRIAL.params.model_dump(mode="json"),
                                         "hilctl.trial": {"duration_s": TRIAL.duration_s,
                                                          "initial_height_m": 1.0}})
        for k in range(20):  # the last 8 refused: nobody drains the ring
            ring.push_tick(tick_values(k))
        recorder.poll()
        for k in range(20, 30):
            ring.push_tick(tick_values(k))
        ring.push_end({"ticks": 30})
        recorder.run()
    for command in ("analyze", "replay"):
        status, stderr = _cli(command, str(path))
        assert status == 2, stderr
        assert "incomplete: 8 ticks are missing inside the file, the first gap after tick 11" \
            in stderr and "recover" not in stderr, stderr
