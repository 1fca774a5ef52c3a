"""The configuration a command is given reaches the processes it starts, whole and unchanged."""

from __future__ import annotations

from pathlib import Path

from hilctl.cli import build_parser
from hilctl.commands.loop import loop_config
from hilctl.commands.run import coupling_from_args
from hilctl.commands.serve import loop_command, service_loop_config
from hilctl.runtime.daemon import LoopConfig
from hilctl.runtime.rigs import plant_for
from hilctl.runtime.safety import SafetyLimits
from hilctl.virtual_env.calibration_data import default_calibration
from hilctl.virtual_env.hil import CouplingParams
from hilctl.virtual_env.stimulation import StimCode


def _as_the_loop_reads_it(argv: list[str]) -> LoopConfig:
    return loop_config(build_parser().parse_args(argv[argv.index("loop"):]))


def test_serve_hands_its_whole_configuration_to_the_loop(tmp_path: Path) -> None:
    coupling = CouplingParams(series_elastic="virtual", virtual_coupling="implicit",
                              force_lowpass_hz=75.0, servo_lead_ms=0.5,
                              stimulation=default_calibration().stimulation_map(StimCode.RATE))
    config = LoopConfig(socket_path=tmp_path / "loop.sock", data_dir=tmp_path, rig="sim",
                        coupling=coupling, limits=SafetyLimits(overrun_mode="skip"), seed=3,
                        sample_timeout_ticks=4000, keep_cpu_awake=True)
    assert _as_the_loop_reads_it(loop_command(config)) == config


def test_serve_defaults_are_the_loop_defaults(tmp_path: Path) -> None:
    args = build_parser().parse_args(["serve", "--sim"])
    config = _as_the_loop_reads_it(loop_command(service_loop_config(
        args, "sim", tmp_path, tmp_path / "loop.sock")))
    flags = loop_config(build_parser().parse_args(
        ["loop", "--socket", str(tmp_path / "loop.sock"), "--data-dir", str(tmp_path)]))
    assert config == flags
    assert config.coupling.stimulation == CouplingParams().stimulation
    assert config.coupling.zero_m == CouplingParams().zero_m


def test_the_loop_hands_its_plant_to_rig_sim_whole() -> None:
    coupling = CouplingParams(series_elastic="virtual", vcm_zero_m=0.03)
    plant = plant_for(coupling)
    from hilctl.drivers.sim.plant import PlantConfig

    assert PlantConfig.model_validate_json(plant.model_dump_json()) == plant
    assert (plant.zero_m, plant.f_max_pps) == (coupling.zero_m, coupling.f_max_pps)
    assert coupling_from_args(build_parser().parse_args(["run"])).zero_m == CouplingParams().zero_m
