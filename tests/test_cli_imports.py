"""``hilctl`` loads only what the command it runs needs: help and version load none of the heavy
libraries, and a command's parser built alone is the one the full parser holds."""

import json
import subprocess
import sys

import pytest

from hilctl.cli import COMMANDS, build_parser
from hilctl.commands.simulate import TRIAL_DEFAULTS
from hilctl.offline import sweep_engine
from hilctl.virtual_env.params import ModelParams, Trial

#: Libraries that take 0.05-2 s each to import here.
HEAVY = ("pydantic", "numpy", "numba", "scipy", "matplotlib", "fastapi", "uvicorn", "mcap",
         "hilctl.api", "importlib.metadata", "pandas", "pyarrow", "pynwb", "h5py", "foxglove")

_PROBE = """
import contextlib, io, json, sys
from hilctl.cli import main
with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
    try:
        main(json.loads(sys.argv[1]))
    except SystemExit:
        pass
print(json.dumps(sorted(sys.modules)))
"""


def _loaded_after(argv: list[str]) -> set[str]:
    out = subprocess.run([sys.executable, "-c", _PROBE, json.dumps(argv)], capture_output=True,
                         text=True, check=True).stdout
    return set(json.loads(out))


def _heavy(loaded: set[str]) -> set[str]:
    return {m for m in HEAVY if m in loaded or any(x.startswith(m + ".") for x in loaded)}


@pytest.mark.parametrize("argv", [["--help"], ["simulate", "--help"], ["sweep", "--help"],
                                  ["export", "--help"], ["bogus"]])
def test_help_loads_no_heavy_library(argv):
    loaded = _loaded_after(argv)
    assert "argparse" in loaded  # the probe saw the command's modules
    assert _heavy(loaded) == set()


def test_version_reads_the_metadata_only_when_asked():
    assert _heavy(_loaded_after(["--version"])) == {"importlib.metadata"}


def test_the_probe_sees_a_heavy_import():
    assert {"pydantic", "numpy"} <= _heavy(
        _loaded_after(["simulate", "--duration-s", "0.01", "--json"]))


def test_simulate_on_the_kernel_built_ahead_of_time_never_imports_numba():
    if sweep_engine.load_kernel() != sweep_engine.KernelKind.AHEAD_OF_TIME:
        pytest.skip("the kernel could not be built ahead of time here")
    loaded = _loaded_after(["simulate", "--duration-s", "0.01", "--json"])
    assert "numba" not in loaded and "llvmlite" not in loaded


def test_a_sweep_without_plots_loads_no_matplotlib(tmp_path):
    loaded = _loaded_after(["sweep", "--gain", "1", "--offset", "0.1", "--duration-s", "0.05",
                            "--jobs", "1", "--no-plots", "--out", str(tmp_path)])
    assert (tmp_path / "cells.csv").exists()
    assert "matplotlib" not in loaded


def test_the_flags_defaults_are_the_models():
    params, trial = ModelParams(), Trial()
    models = {"gain": params.gain, "offset": params.offset, "delay_ms": params.delay_ms,
              "t_ext_s": params.t_ext_s, "initial_height_m": trial.initial_height_m,
              "duration_s": trial.duration_s}
    assert models == TRIAL_DEFAULTS


@pytest.mark.parametrize("argv", [["simulate", "--gain", "2", "--json"],
                                  ["sweep", "--out", "x", "--jobs", "1"],
                                  ["run", "--rig", "sim", "--duration-s", "1"],
                                  ["protocol", "list"]])
def test_a_command_parsed_alone_is_parsed_as_by_the_full_parser(argv):
    alone = vars(build_parser(argv[0]).parse_args(argv))
    full = vars(build_parser().parse_args(argv))
    assert alone == full


def test_every_command_has_a_parser():
    for name in COMMANDS:
        with pytest.raises(SystemExit) as exit_:
            build_parser(name).parse_args([name, "--help"])
        assert exit_.value.code == 0


def test_import_hilctl_loads_no_heavy_library():
    out = subprocess.run([sys.executable, "-c", "import hilctl, json, sys; "
                          "hilctl.open_trial; print(json.dumps(sorted(sys.modules)))"],
                         capture_output=True, text=True, check=True).stdout
    assert {"pydantic", "numpy"} <= _heavy(set(json.loads(out)))  # the probe sees the import
    out = subprocess.run([sys.executable, "-c", "import hilctl, json, sys; "
                          "print(json.dumps(sorted(sys.modules)))"],
                         capture_output=True, text=True, check=True).stdout
    assert _heavy(set(json.loads(out))) == set()
