"""The prediction answers like the trial: ``simulate --calibration`` held to the rig's limits by
the loop's own safety check (hilctl/offline/rig_check.py)."""

from __future__ import annotations

import json

import numpy as np
from loop_helpers import run_lockstep_trial

from hilctl.cli import main
from hilctl.offline.rig_check import rig_outcome, vcm_setpoints_um
from hilctl.offline.trials import run_offline
from hilctl.runtime.safety import SafetyLimits
from hilctl.runtime.status import TrialStatus
from hilctl.virtual_env.calibration_data import DEFAULT_CALIBRATION_PATH, default_calibration
from hilctl.virtual_env.hil import CouplingParams, SeriesElastic
from hilctl.virtual_env.params import ModelParams, Trial
from hilctl.virtual_env.preparation import PreparationParams
from hilctl.virtual_env.simulation import COLUMNS, TrialSeries

#: The cell the issue names: the rig ends it on vcm_range, the prediction used to report a hop.
OUT_OF_TRAVEL = Trial(params=ModelParams(gain=2.0, offset=0.05), duration_s=4.0)


def _prediction() -> tuple[PreparationParams, object]:
    calibration = default_calibration()
    return (PreparationParams.model_validate(calibration.model_fit.params),
            calibration.stimulation_map())


def _series(l_mtc_m: list[float], force_n: list[float] | None = None) -> TrialSeries:
    n = len(l_mtc_m)
    rows = [tuple({"tick": k, "l_mtc_m": l_mtc_m[k], "force_n": (force_n or [0.0] * n)[k],
                   "y_m": 1.0}.get(name, 0.0) for name in COLUMNS) for k in range(n)]
    return TrialSeries.from_rows(ModelParams(), rows, False, [])


def test_the_prediction_ends_where_the_lockstep_rig_does():
    """Same cell, same preparation: the rig's loop faults on vcm_range and so does the
    prediction, with the loop's fault name; the tick is close to the rig's."""
    summary, _ = run_lockstep_trial(OUT_OF_TRAVEL, CouplingParams())
    assert summary.status == TrialStatus.FAILED
    assert summary.faults[0]["reason"] == "vcm_range"
    result = run_offline(OUT_OF_TRAVEL, prediction=_prediction())  # type: ignore[arg-type]
    assert result.status == TrialStatus.FAILED
    assert [f["reason"] for f in result.faults] == ["vcm_range"]
    dt = OUT_OF_TRAVEL.params.dt_s
    assert abs(result.faults[0]["tick"] - summary.faults[0]["tick"]) * dt < 0.5


def test_rig_outcome_is_the_safety_checks_verdict_tick_by_tick():
    """Constructed trajectories: each limit of SafetyLimits trips at the tick the loop's check
    would trip it, on the command (next tick's length less the VCM zero)."""
    coupling = CouplingParams()
    zero = coupling.zero_m
    limits = SafetyLimits()
    inside = [zero + 1e-3] * 10
    assert rig_outcome(_series(inside), coupling, limits) == (TrialStatus.DONE, [])
    beyond = inside[:6] + [zero + limits.travel_um * 1e-6 + 1e-6] * 4
    status, faults = rig_outcome(_series(beyond), coupling, limits)
    assert status == TrialStatus.FAILED and faults[0]["reason"] == "vcm_range"
    assert faults[0]["tick"] == 5  # tick 5 commands tick 6's length
    jump = inside[:3] + [zero + 1.2e-3] * 7  # 200 µm in one tick: 0.4 m/s
    assert rig_outcome(_series(jump), coupling, limits)[0] == TrialStatus.DONE  # ≤ 0.5 m/s
    status, faults = rig_outcome(_series(jump), coupling, SafetyLimits(slew_m_per_s=0.2))
    assert (status, faults[0]["reason"], faults[0]["tick"]) == (TrialStatus.FAILED, "vcm_slew", 2)
    heavy = [0.0] * 4 + [limits.force_max_n * 1.01] + [0.0] * 5
    status, faults = rig_outcome(_series(inside, heavy), coupling, limits)
    assert (faults[0]["reason"], faults[0]["tick"]) == ("over_range", 4)


def test_virtual_tendon_commands_the_fibre():
    """With the tendon in software the VCM holds the fibre: the MTC's length less the tendon's
    at the measured force, from the virtual coupling's zero."""
    coupling = CouplingParams(series_elastic=SeriesElastic.VIRTUAL)
    series = _series([0.0345, 0.0346, 0.0347], [0.0, 0.5, 1.0])
    from hilctl.virtual_env.muscle import HillMuscle

    se = HillMuscle(ModelParams()).se_length
    expected = [(0.0346 - se(0.0) - coupling.zero_m) * 1e6,
                (0.0347 - se(0.5) - coupling.zero_m) * 1e6,
                (0.0347 - se(1.0) - coupling.zero_m) * 1e6]
    assert np.allclose(vcm_setpoints_um(series, coupling), expected, rtol=0, atol=1e-9)


def test_simulate_json_says_failed_with_the_fault(capsys):
    assert main(["simulate", "--calibration", str(DEFAULT_CALIBRATION_PATH), "--gain", "2",
                 "--offset", "0.05", "--duration-s", "4", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["status"] == "failed"
    assert out["faults"][0]["reason"] == "vcm_range" and isinstance(out["faults"][0]["tick"], int)
    assert main(["simulate", "--calibration", str(DEFAULT_CALIBRATION_PATH), "--gain", "1",
                 "--offset", "0.1", "--duration-s", "2", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["status"] == "done"
