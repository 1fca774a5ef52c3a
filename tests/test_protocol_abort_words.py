"""A protocol run the rig ends on a fault says which fault, in words, where it stops: the
operator reads why from the abort line, not from the trial's file."""

from __future__ import annotations

from hilctl.cli import main

OUT_OF_TRAVEL = """
metadata: {name: out_of_travel, version: "1.0", description: "a cell the rig stops"}
defaults: {delay_ms: 20.0, initial_height_m: 1.2, duration_s: 4.0}
steps:
  - {kind: trial, gain: 2.0, offset: 0.05}
"""


def test_the_abort_names_the_fault_in_words(tmp_path, capsys):
    protocol = tmp_path / "p.yaml"
    protocol.write_text(OUT_OF_TRAVEL)
    assert main(["protocol", "run", str(protocol), "--rig", "lockstep",
                 "--data-dir", str(tmp_path)]) == 1
    aborted = next(line for line in capsys.readouterr().err.splitlines()
                   if line.startswith("aborted:"))
    assert aborted.startswith("aborted: step 0 (steps[0]): the rig faulted: vcm_range")
    assert " at tick " in aborted
