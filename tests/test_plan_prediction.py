"""``protocol plan --rig offline`` flags the cells whose prediction ends on a rig limit, as the
rig's loop ends them (hilctl/offline/plan_check.py)."""

from __future__ import annotations

from pathlib import Path

import pytest
from loop_helpers import run_lockstep_trial

from hilctl.cli import main
from hilctl.offline.plan_check import predict_schedule
from hilctl.protocols.plan import plan_protocol
from hilctl.protocols.schema import load_protocol
from hilctl.runtime.status import TrialStatus
from hilctl.virtual_env.calibration_data import default_calibration
from hilctl.virtual_env.hil import CouplingParams
from hilctl.virtual_env.preparation import PreparationParams

#: Two cells, 4 s each: (G_n 2, offset 0.05) leaves the VCM's travel in its third hop on the
#: default preparation; (G_n 1, offset 0.1) stays inside; then the first again, cut at 1 hop
#: (before the fault) and at 3 (after it).
PROTOCOL = """\
metadata: {name: limit_cells, version: "1.0", description: cells near the VCM's travel}
defaults: {delay_ms: 20.0, initial_height_m: 1.2, duration_s: 4.0}
steps:
  - kind: set
    values: {gain: [2.0, 1.0], offset: [0.05, 0.1]}
    mode: zip
  - {kind: trial, gain: 2.0, offset: 0.05, n_hops: 1}
  - {kind: trial, gain: 2.0, offset: 0.05, n_hops: 3}
"""


@pytest.fixture
def protocol(tmp_path: Path) -> Path:
    path = tmp_path / "limit_cells.yaml"
    path.write_text(PROTOCOL)
    return path


def _cells(path: Path):
    calibration = default_calibration()
    assert calibration.model_fit is not None
    prediction = (PreparationParams.model_validate(calibration.model_fit.params),
                  calibration.stimulation_map())
    return predict_schedule(plan_protocol(load_protocol(path)), prediction, CouplingParams())


def test_the_plan_flags_the_cells_the_rigs_safety_check_stops(protocol):
    """Each cell's predicted verdict is the lock-step rig's: the same fault on the flagged cell,
    a finished trial on the other."""
    cells = _cells(protocol)
    assert [(c.step.index, c.status) for c in cells] == [
        (0, TrialStatus.FAILED), (1, TrialStatus.DONE), (2, TrialStatus.DONE),
        (3, TrialStatus.FAILED)]
    assert cells[0].faults == cells[3].faults  # one prediction, cut after the fault
    for cell in cells[:2]:
        summary, _ = run_lockstep_trial(cell.step.trial, CouplingParams())
        assert summary.status == cell.status
        assert [f["reason"] for f in summary.faults] == [f["reason"] for f in cell.faults]


def test_plan_offline_prints_each_stopped_cell_with_its_fault(protocol, capsys):
    assert main(["protocol", "plan", str(protocol), "--rig", "offline"]) == 0
    out = capsys.readouterr().out
    assert "2 of 4 trials end on a rig limit" in out
    flagged = [line.split()[1].rstrip(":") for line in out.splitlines()
               if line.startswith("  step ")]
    assert flagged == ["0", "3"]
    assert "vcm_range at 2.62 s" in out


def test_plan_without_a_rig_predicts_nothing(protocol, capsys):
    assert main(["protocol", "plan", str(protocol)]) == 0
    assert "prediction" not in capsys.readouterr().out


def test_plan_refuses_a_rig_it_cannot_predict_for(protocol, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["protocol", "plan", str(protocol), "--rig", "sim"])
    assert exit_info.value.code == 2
    assert "--rig: invalid choice: 'sim'" in capsys.readouterr().err
