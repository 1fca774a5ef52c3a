"""The lock-step rig's fast path changes nothing but the time: the compiled sub-step is the
interpreted one bit for bit, the copy-free bus carries the same frames as python-can's virtual
bus, and a lock-step trial's file replays exactly (drivers/sim/plant_step.py, lockstep_bus.py)."""

from __future__ import annotations

import numpy as np
import pytest
from can import Message
from loop_helpers import run_lockstep_trial

from hilctl.analysis.replay import replay
from hilctl.cli import main
from hilctl.drivers.interfaces import ConfigurationError
from hilctl.drivers.sim.inprocess import InProcessRig
from hilctl.drivers.sim.lockstep_bus import LockstepBus, LockstepInProcessRig, lockstep_rig_class
from hilctl.drivers.sim.plant import Plant, PlantConfig
from hilctl.drivers.sim.plant_step import plant_substeps, substep_function
from hilctl.virtual_env.hil import CouplingParams, SeriesElastic
from hilctl.virtual_env.params import Trial


def _drive(plant: Plant, ticks: int = 3000, calls_per_tick: int = 1) -> np.ndarray:
    """Pulses, setpoints that hit the slew limit and the stops, the coil off, a rest; each
    0.5 ms tick advanced in ``calls_per_tick`` calls."""
    plant.command(0.0, True)
    out = []
    for k in range(ticks):
        if k % 37 == 0:
            plant.pulse(4.0 + (k % 5), 0.2e-3, 1 + k % 3)
        plant.command(((k % 300) - 150) * 25e-6, k % 700 < 600)
        for _ in range(calls_per_tick):
            plant.advance(0.5e-3 / calls_per_tick)
        if k == ticks // 2:
            plant.rest(120.0)
        out.append((plant.force_n, plant.position_m, plant.velocity_m_per_s,
                    float(plant.slew_limited), plant.preparation.fatigue_slow))
    return np.array(out)


@pytest.mark.parametrize("tendon", list(SeriesElastic))
def test_the_compiled_substep_is_the_interpreted_one_bit_for_bit(tendon):
    compiled = Plant(PlantConfig(series_elastic=tendon), seed=4)
    if compiled._step is plant_substeps:
        pytest.skip("numba is not available here: the sub-step runs interpreted")
    interpreted = Plant(PlantConfig(series_elastic=tendon), seed=4)
    interpreted._step = plant_substeps
    a, b = _drive(compiled), _drive(interpreted)
    assert a.tobytes() == b.tobytes()
    assert a[:, 0].max() > 0.1  # the preparation twitched: the comparison saw physics


@pytest.mark.parametrize("tendon", list(SeriesElastic))
def test_a_tick_in_one_call_is_its_substeps_one_by_one(tendon):
    """A tick's sub-steps run in one call up to the one a pulse arrives in: the same as one
    call per sub-step, pulses arriving in either sub-step of a tick."""
    whole = Plant(PlantConfig(series_elastic=tendon), seed=4)
    one_by_one = Plant(PlantConfig(series_elastic=tendon), seed=4)
    assert round(0.5e-3 / whole.config.substep_s) == 2
    a, b = _drive(whole), _drive(one_by_one, calls_per_tick=2)
    assert a.tobytes() == b.tobytes()
    assert whole.pulses_seen == one_by_one.pulses_seen > 0


def test_the_lockstep_bus_hands_frames_over_as_python_can_does():
    one, two = LockstepBus("t-bus"), LockstepBus("t-bus")
    try:
        one.send_frame(0x101, b"\x01\x02")
        one.send(Message(arbitration_id=0x1ABCDEF, data=b"\x03", is_extended_id=True))
        assert two.recv_frames() == [(0x101, b"\x01\x02", False), (0x1ABCDEF, b"\x03", True)]
        assert one.recv_frames() == []  # no echo of its own frames
        two.send_frame(0x202, b"\x04")
        msg = one.recv(0.0)
        assert msg is not None
        assert (msg.arbitration_id, bytes(msg.data), msg.is_extended_id) == (0x202, b"\x04",
                                                                             False)
        assert one.recv(0.0) is None
    finally:
        one.shutdown()
        two.shutdown()
    fresh = LockstepBus("t-bus")  # a closed channel keeps no frames for the next
    try:
        assert fresh.recv_frames() == []
    finally:
        fresh.shutdown()


def test_a_trial_on_the_fast_path_logs_what_the_old_path_logs(monkeypatch):
    trial = Trial(duration_s=1.0)
    coupling = CouplingParams()
    summary, fast = run_lockstep_trial(trial, coupling)
    monkeypatch.setenv("HILCTL_LOCKSTEP_BUS", "virtual")
    monkeypatch.setenv("HILCTL_RIG_STEP", "interpreted")
    monkeypatch.setattr("hilctl.drivers.sim.plant_step._SUBSTEP", None)
    assert lockstep_rig_class() is InProcessRig
    old_summary, old = run_lockstep_trial(trial, coupling)
    assert summary.status == old_summary.status == "done"
    for name in fast:
        if name not in ("wall_ns", "lateness_us", "tet_us"):  # the clock's, not the model's
            assert fast[name].tobytes() == old[name].tobytes(), name
    assert substep_function() is plant_substeps


def test_the_switches_refuse_unknown_values(monkeypatch):
    assert lockstep_rig_class() is LockstepInProcessRig
    monkeypatch.setenv("HILCTL_LOCKSTEP_BUS", "fast")
    with pytest.raises(ConfigurationError, match="HILCTL_LOCKSTEP_BUS = 'fast'"):
        lockstep_rig_class()
    monkeypatch.setenv("HILCTL_RIG_STEP", "jit")
    monkeypatch.setattr("hilctl.drivers.sim.plant_step._SUBSTEP", None)
    with pytest.raises(ConfigurationError, match="HILCTL_RIG_STEP = 'jit'"):
        substep_function()


def test_a_lockstep_trial_file_replays_exactly(tmp_path):
    out = tmp_path / "lockstep.mcap"
    assert main(["run", "--rig", "lockstep", "--duration-s", "2", "--out", str(out)]) == 0
    report = replay(out)
    assert (report.ticks, report.mismatched_ticks, report.first_mismatch_tick) == (4000, 0, None)
