"""The thesis's HIL split (docs/design/model.md §8) on the rig emulator: the instability, and its
remedies.

The tendon lives in software and the rig's fibre is commanded to ``l_mtc − l_se(F)``. Fed with the
raw load-cell force this explicit coupling oscillates at the Nyquist rate (1 kHz); the force
low-pass and the implicit coupling must stop that and hop like the physical-tendon rig and like
``hilctl simulate``. Deterministic: the loop runs in lock-step with the emulator on a virtual clock.
"""

from __future__ import annotations

import pytest
from loop_helpers import run_lockstep_trial, run_split_trial

from hilctl.drivers.sim.plant import Plant, PlantConfig
from hilctl.offline.trials import run_offline
from hilctl.runtime.safety import SafetyLimits
from hilctl.virtual_env.calibration_data import default_calibration
from hilctl.virtual_env.hil import CouplingParams, HilController
from hilctl.virtual_env.metrics import trial_metrics
from hilctl.virtual_env.params import ModelParams, Trial
from hilctl.virtual_env.preparation import PreparationParams, draw_preparation
from hilctl.virtual_env.servo import ServoParams
from hilctl.virtual_env.simulation import PulsedPreparation, simulate
from hilctl.virtual_env.stimulation import NO_TRAIN, StimCode, StimulationCode

TRIAL = Trial(params=ModelParams(gain=4.0, offset=0.1), duration_s=6.0)


def predicted_apex_m(trial: Trial) -> float:
    """``hilctl simulate --calibration`` of the default preparation: the fitted muscle."""
    cal = default_calibration()
    prediction = (PreparationParams.model_validate(cal.model_fit.params), cal.stimulation_map())
    return run_offline(trial, prediction=prediction).metrics["steady_apex_m"]


def run_split(**coupling_fields) -> tuple[str, float, float]:
    """(status, 1 kHz force in stance as an RMS in N, steady apex in m)."""
    status, chatter_n, metrics = run_split_trial(TRIAL, CouplingParams(**coupling_fields))
    return status, chatter_n, metrics["steady_apex_m"]


@pytest.fixture(scope="module")
def physical() -> tuple[str, float, float]:
    return run_split(series_elastic="physical")


def test_the_explicit_split_oscillates_at_the_nyquist_rate(physical) -> None:
    _, chatter_n, _ = run_split(series_elastic="virtual")
    assert chatter_n > 0.1  # measured 0.15 N
    assert chatter_n > 20 * physical[1]


@pytest.mark.parametrize("remedy", [{"force_lowpass_hz": 100.0},
                                    {"virtual_coupling": "implicit"}], ids=["lowpass", "implicit"])
def test_a_remedy_hops_like_the_physical_tendon_and_the_model(remedy, physical) -> None:
    status, chatter_n, apex_m = run_split(series_elastic="virtual", **remedy)
    assert status == "done"
    assert chatter_n < 0.05  # measured 0.017 N for both; 0.15 N unremedied
    assert apex_m == pytest.approx(physical[2], rel=0.10)
    assert apex_m == pytest.approx(predicted_apex_m(TRIAL), rel=0.10)


def test_the_physical_tendon_hops_as_the_fitted_preparation_predicts(physical) -> None:
    status, _, apex_m = physical
    assert status == "done"
    assert apex_m == pytest.approx(predicted_apex_m(TRIAL), rel=0.10)


def test_the_implicit_command_balances_fibre_and_tendon() -> None:
    """Each tick's v solves F + c (v − v_last) = F_se(l_mtc⁺ − x_enc − v dt); with no stretched
    solution the fibre is parked with the tendon just slack."""
    coupling = CouplingParams(series_elastic="virtual", virtual_coupling="implicit",
                              vcm_zero_m=0.0265)
    hil = HilController(TRIAL.params, coupling)
    m, s = hil.muscle, hil.initial_state(TRIAL)
    for force_n, position_um in [(0.3, -1500.0), (0.8, -1400.0), (0.5, -1300.0), (1.1, -1600.0)]:
        v_last = s.ce_velocity_m_per_s
        s, out = hil.update(s, force_n, position_um)
        x_m, v = coupling.zero_m + position_um * 1e-6, s.ce_velocity_m_per_s
        c = (max(s.activation_est, m.a_min) * m.f_max_n * m.force_length(x_m)
             * m.force_velocity_slope(v_last))
        assert force_n + c * (v - v_last) == pytest.approx(
            m.se_force(out.tick.l_mtc_cmd_m - x_m - v * m.dt_s), rel=1e-9)
        assert out.l_cmd_m == x_m + v * m.dt_s  # no servo lead by default
    s, out = hil.update(s, 0.0, 2500.0)  # fibre far beyond the tendon's slack length, no force
    assert out.l_cmd_m == pytest.approx(out.tick.l_mtc_cmd_m - m.l_slack_m, abs=1e-15)



def test_the_prediction_moves_the_muscle_as_the_rigs_drive_does() -> None:
    """Between two setpoints the prediction's muscle takes the path the plant's VCM servo gives
    it, not a straight line (which put the prediction 4–12 % below the rig's apex): the same
    setpoints and pulses, the same force at every tick."""
    prep, dt_s = draw_preparation(2), TRIAL.params.dt_s
    zero_m = PlantConfig().zero_m
    plant = Plant(PlantConfig(preparation=prep), seed=0)
    stimulation = default_calibration().stimulation_map()
    predicted = PulsedPreparation(TRIAL.params, zero_m, prep, stimulation, ServoParams())
    code, phase = StimulationCode(stimulation, dt_s), NO_TRAIN
    for k in range(300):  # a stance's stretch within the travel, stimulated from its 10th tick
        target_m, stim = 8e-6 * k, (0.5 if k >= 10 else 0.0)
        phase, fire, amplitude_mv = code.pulse(phase, stim)
        if fire:
            plant.pulse(amplitude_mv * 1e-3, stimulation.pulse_width_us * 1e-6)
        plant.command(target_m, True)
        plant.advance(dt_s)
        predicted.write(zero_m + target_m, stim)
        assert predicted.read() == pytest.approx(plant.force_n, rel=1e-9, abs=1e-12)
    assert plant.force_n > 0.1  # stretched and stimulated: the comparison means something


def test_the_true_preparation_predicts_the_lockstep_trial() -> None:
    """With the preparation's own parameters (no fit) the prediction is the HIL trial's apex:
    nothing between the tick and the muscle is left out of it."""
    _, _, metrics = run_split_trial(TRIAL, CouplingParams(), seed=2)
    series = simulate(TRIAL, draw_preparation(2), CouplingParams().stimulation)
    predicted = trial_metrics(series.columns, TRIAL.params, series.collapsed)["steady_apex_m"]
    assert metrics["steady_apex_m"] == pytest.approx(predicted, rel=0.01)  # 4 % apart before


@pytest.mark.parametrize("code", list(StimCode))
def test_the_virtual_tendons_fibre_keeps_clear_of_both_ends_of_the_travel(code) -> None:
    """The fibre is shortest in flight, where the still-active muscle stretches the tendon at
    its full force, and that length moves with the force's noise: the default VCM zero must
    leave it room. At 27.05 mm it came within 40 µm of the stop (a real-time trial's first
    flight could end on ``vcm_range``); at 26.95 mm the short end keeps 0.13 mm and the long
    end, reached in the deepest stances, 0.7 mm."""
    coupling = CouplingParams(series_elastic="virtual", virtual_coupling="implicit",
                              stimulation=default_calibration().stimulation_map(code))
    summary, columns = run_lockstep_trial(TRIAL, coupling)
    assert summary.status == "done", summary.faults
    command_um = (columns["l_cmd_m"] - coupling.zero_m) * 1e6
    travel_um = SafetyLimits().travel_um
    assert travel_um - command_um.max() > 100.0 and travel_um + command_um.min() > 100.0
