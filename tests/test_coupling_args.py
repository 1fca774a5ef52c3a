"""The coupling a command is given reaches the processes it starts, unchanged."""

from __future__ import annotations

from pathlib import Path

from hilctl.cli import build_parser
from hilctl.commands.run import coupling_from_args
from hilctl.commands.serve import loop_command
from virtual_env.calibration_data import default_calibration
from virtual_env.hil import CouplingParams
from virtual_env.stimulation import StimCode


def test_serve_hands_its_coupling_to_the_loop(tmp_path: Path) -> None:
    coupling = CouplingParams(series_elastic="virtual", virtual_coupling="implicit",
                              force_lowpass_hz=75.0, servo_lead_ms=0.5,
                              stimulation=default_calibration().stimulation_map(StimCode.RATE))
    argv = loop_command("sim", tmp_path, tmp_path / "loop.sock", coupling)
    loop_args = build_parser().parse_args(argv[argv.index("loop"):])
    assert coupling_from_args(loop_args) == coupling.model_copy(
        update={"vcm_zero_m": coupling.zero_m})


def test_serve_defaults_are_the_loop_defaults(tmp_path: Path) -> None:
    args = build_parser().parse_args(["serve", "--sim"])
    argv = loop_command("sim", tmp_path, tmp_path / "loop.sock", coupling_from_args(args))
    loop_args = build_parser().parse_args(argv[argv.index("loop"):])
    assert coupling_from_args(loop_args).stimulation == CouplingParams().stimulation
    assert coupling_from_args(loop_args).zero_m == CouplingParams().zero_m


def test_serve_hands_keep_cpu_awake_to_the_loop(tmp_path: Path) -> None:
    for keep in (False, True):
        argv = loop_command("sim", tmp_path, tmp_path / "loop.sock", CouplingParams(),
                            keep_cpu_awake=keep)
        assert build_parser().parse_args(argv[argv.index("loop"):]).keep_cpu_awake is keep
