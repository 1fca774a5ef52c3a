"""The simulated rig's physics and its SLCAN adapter, checked against what they stand for."""

from __future__ import annotations

import math
import statistics

import pytest

from hilctl.drivers.sim.inprocess import InProcessRig
from hilctl.drivers.sim.plant import Plant, PlantConfig, SeriesElastic
from hilctl.drivers.sim.slcan_adapter import SlcanAdapter

TICK_S = 0.5e-3


def _samples(seed: int) -> list[tuple]:
    rig = InProcessRig(seed=seed)
    io = rig.open()
    try:
        io.configure()
        io.activate()
        out = []
        for k in range(400):
            io.write(200.0 * math.sin(k / 40), True, k % 15 == 0)
            rig.tick()
            s = io.read()
            out.append((s.raw_counts, s.position_um, s.servo_state))
        return out
    finally:
        io.close()
        rig.close()


def test_deterministic_for_a_seed() -> None:
    assert _samples(5) == _samples(5)
    assert _samples(5) != _samples(6)


def test_servo_tracks_steps_within_travel_and_slew() -> None:
    plant = Plant(PlantConfig(), seed=0)
    plant.command(1e-3, True)
    speeds = []
    for _ in range(40):  # 20 ms ≫ 1/(150 Hz)
        plant.advance(TICK_S)
        speeds.append(abs(plant.velocity_m_per_s))
    assert plant.position_m == pytest.approx(1e-3, abs=2e-6)
    assert max(speeds) <= plant.config.servo.slew_m_per_s
    plant.command(5e-3, True)  # beyond the stop
    for _ in range(100):
        plant.advance(TICK_S)
    assert plant.position_m == pytest.approx(plant.config.travel_m)
    assert plant.encoder_counts() == 3000


def test_load_cell_offset_gain_noise_and_range() -> None:
    config = PlantConfig(loadcell_noise_n=1e-3)
    plant = Plant(config, seed=3)
    counts = [plant.loadcell_counts()[0] for _ in range(2000)]
    expected = config.loadcell_offset_counts + plant.force_n / config.loadcell_n_per_count
    assert statistics.fmean(counts) == pytest.approx(expected, abs=100)
    assert statistics.stdev(counts) * config.loadcell_n_per_count == pytest.approx(1e-3, rel=0.1)
    plant.force_n = 10.0  # beyond the ±5 N bridge
    assert plant.loadcell_counts() == ((1 << 23) - 1, True)


def test_virtual_series_elastic_reads_the_ce_force() -> None:
    plant = Plant(PlantConfig(series_elastic=SeriesElastic.VIRTUAL), seed=0)
    prep = plant.preparation
    assert prep.l_ce_m == pytest.approx(PlantConfig(series_elastic="virtual").zero_m)
    plant.command(0.0, True)
    plant.pulse(10.0, 0.2e-3)
    plant.advance(0.04)  # past the preparation's latency, near the twitch's peak
    assert 0.0 < prep.activation < 1.0
    m = plant.muscle
    want = (prep.activation * m.f_max_n * m.force_length(prep.l_ce_m)
            * m.force_velocity(plant.velocity_m_per_s))
    assert plant.force_n == pytest.approx(want)


def test_slcan_adapter_speaks_lawicel() -> None:
    adapter = SlcanAdapter()
    assert adapter.receive(b"t1002AABB\r") == ([], b"\a")  # not open yet
    frames, replies = adapter.receive(b"C\rS8\rO\rV\rt1002AABB\rT000001231FF\r")
    assert replies == b"\r\r\rV1013\rz\rZ\r"
    assert frames == [(0x100, b"\xaa\xbb"), (0x123, b"\xff")]
    assert adapter.bitrate == 1_000_000
    assert adapter.encode(0x110, b"\x01\x02") == b"t11020102\r"
    assert adapter.receive(b"S4\r") == ([], b"\a")  # bit rate only while closed
    assert adapter.receive(b"t10029AZZ\r") == ([], b"\a")  # malformed frame
