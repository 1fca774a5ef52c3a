"""What every trial file says of itself: its trial's id and its true mode, and where it sits on
the time axis (a protocol run's files one after the other, never overlapping); and that
``hilctl run`` says where it wrote."""

from __future__ import annotations

import itertools
import json
import re
from pathlib import Path

import pytest
from mcap.reader import make_reader

from hilctl.cli import main
from hilctl.protocols.runner import JOURNAL
from hilctl.recording.trial_log import read_trial_log
from hilctl.registry import Registry

#: Two trials with a rest of 300 s between them: waited out in 0.3 s (--time-scale 1000), so
#: stamped from the wall clock the second trial would start inside the first's 1.5 s.
PROTOCOL = """
metadata: {name: timeline_probe, version: "1.0", description: "twitch, trial, rest, trial"}
defaults: {duration_s: 1.5}
steps:
  - {kind: twitch}
  - {kind: trial}
  - {kind: rest, duration_s: 300.0}
  - {kind: trial}
"""


def _span_ns(path: Path) -> tuple[int, int]:
    with path.open("rb") as f:
        stats = make_reader(f).get_summary().statistics
    return stats.message_start_time, stats.message_end_time


def _metadata(path: Path) -> dict[str, dict]:
    with path.open("rb") as f:
        return {m.name: {k: json.loads(v) for k, v in m.metadata.items()}
                for m in make_reader(f).iter_metadata()}


def _run_protocol(tmp_path: Path, rig: str) -> tuple[list[Path], list[dict]]:
    protocol = tmp_path / "timeline_probe.yaml"
    protocol.write_text(PROTOCOL)
    assert main(["protocol", "run", str(protocol), "--rig", rig, "--time-scale", "1000",
                 "--data-dir", str(tmp_path)]) == 0
    run_dir = next((tmp_path / "protocol_runs").iterdir())
    records = [json.loads(line) for line in (run_dir / JOURNAL).read_text().splitlines()]
    files = [Path(r["mcap_path"]) for r in records
             if r["event"] == "step_completed" and r["mcap_path"]]
    registry = Registry(tmp_path / "registry.sqlite")
    try:
        rows = [registry.get(f"{run_dir.name}-{r['index']:03d}-a1") for r in records
                if r["event"] == "step_completed" and r["mcap_path"]]
    finally:
        registry.close()
    return files, rows


@pytest.mark.parametrize(("rig", "mode"), [("offline", "protocol-offline"),
                                           ("lockstep", "protocol-lockstep")])
def test_a_protocol_runs_files_name_their_trial_and_mode_and_follow_each_other(
        tmp_path, rig, mode):
    files, rows = _run_protocol(tmp_path, rig)
    assert len(files) == 3
    for path, row in zip(files, rows, strict=True):
        trial = _metadata(path)["hilctl.trial"]
        assert row is not None and trial["trial_id"] == row["id"]  # the registry's id
        assert trial["mode"] == mode
    spans = [_span_ns(p) for p in files]
    for (_, end), (start, _) in itertools.pairwise(spans):
        assert end < start  # no overlap
    # the rest's 300 s of model time lies between the two trials, not the 0.3 s waited
    assert spans[2][0] - spans[1][1] >= 300e9


def test_run_names_its_trial_and_says_where_it_wrote(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["run", "--rig", "lockstep", "--duration-s", "0.5"]) == 0
    out = capsys.readouterr().out
    written = re.search(r"wrote (\S+\.mcap)", out)
    assert written is not None, out
    path = Path(written.group(1))
    assert path.is_absolute() and path.parent == tmp_path and path.is_file()
    trial = read_trial_log(path).metadata["hilctl.trial"]
    assert trial["mode"] == "lockstep" and re.fullmatch(r"[0-9a-f]{32}", trial["trial_id"])

    assert main(["run", "--rig", "lockstep", "--duration-s", "0.5", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert Path(result["out"]).is_file() and Path(result["out"]) != path


def test_a_simulated_trial_file_names_its_trial(tmp_path):
    out = tmp_path / "sim.mcap"
    assert main(["simulate", "--duration-s", "1", "--out", str(out)]) == 0
    trial = read_trial_log(out).metadata["hilctl.trial"]
    assert trial["mode"] == "simulate" and re.fullmatch(r"[0-9a-f]{32}", trial["trial_id"])
