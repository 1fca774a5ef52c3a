"""The fast tick gives exactly the numbers of the straightforward transcription."""

import numpy as np
import pytest
from straightforward import simulate_straightforward

from hilctl.virtual_env.params import FlightMuscle, ModelParams, Trial
from hilctl.virtual_env.simulation import simulate

COLUMNS = ("tick", "phase", "y_m", "ydot_m_per_s", "force_n", "l_mtc_m", "l_ce_m", "activation",
           "stim")


@pytest.mark.parametrize("changes", [
    {},
    {"t_ext_s": 0.05},
    {"delay_ms": 0.0},
    {"gain": 4.0, "offset": 0.01},
    {"gain": 2.0, "offset": 0.0, "delay_ms": 7.5},
])
def test_simulate_matches_the_straightforward_model_bit_for_bit(changes):
    trial = Trial(params=ModelParams(**changes), duration_s=4.0)
    expected = np.array(simulate_straightforward(trial))
    series = simulate(trial)
    actual = np.column_stack([series[c] for c in COLUMNS])
    assert actual.shape == expected.shape
    assert np.array_equal(actual, expected)


def test_runs_are_deterministic():
    trial = Trial(params=ModelParams(flight_muscle=FlightMuscle.RESET), duration_s=3.0)
    a, b = simulate(trial), simulate(trial)
    for name in a.columns:
        assert np.array_equal(a[name], b[name])


@pytest.mark.parametrize("mode", list(FlightMuscle))
def test_flight_muscle_modes_run(mode):
    series = simulate(Trial(params=ModelParams(flight_muscle=mode), duration_s=3.0))
    assert not series.collapsed
    first_flight = series["phase"] == 0
    first_flight[np.argmax(series["phase"] != 0):] = False  # the initial drop only
    l_ce, activation = series["l_ce_m"][first_flight], series["activation"][first_flight]
    landing_state = (series["l_ce_m"][first_flight.sum()], series["activation"][first_flight.sum()])
    if mode == FlightMuscle.FREEZE:
        assert np.ptp(l_ce) == 0.0 and landing_state == (l_ce[0], 0.0)
    else:
        assert activation[-1] == 0.0 and np.ptp(l_ce) > 0.0
