"""``run_realtime_trial`` takes typed options, built once from the flags by the command; no
library function takes an ``argparse.Namespace``."""

from __future__ import annotations

import ast
import json
from pathlib import Path
from typing import get_type_hints

import pytest
from pydantic import ValidationError

from hilctl.cli import build_parser, main
from hilctl.commands.run import RealtimeRunOptions, realtime_options_from_args, run_realtime_trial
from hilctl.recording.trial_log import read_trial_log
from hilctl.runtime.safety import OverrunMode
from hilctl.runtime.status import TrialStatus
from hilctl.virtual_env.hil import SeriesElastic
from hilctl.virtual_env.params import Trial

HILCTL = Path(__file__).resolve().parents[1] / "hilctl"


def test_the_flags_become_one_frozen_options_model(tmp_path):
    sock = tmp_path / "ctl.sock"
    args = build_parser().parse_args([
        "run", "--rig", "lockstep", "--seed", "3", "--faults", "", "--overrun-policy", "skip",
        "--no-phase-lock", "--no-realtime", "--keep-cpu-awake", "--sample-timeout-ticks", "400",
        "--series-elastic", "virtual", "--control-socket", str(sock)])
    options = realtime_options_from_args(args)
    assert (options.rig, options.seed, options.sample_timeout_ticks) == ("lockstep", 3, 400)
    assert (options.realtime, options.lock_phase, options.keep_cpu_awake) == (False, False, True)
    assert options.limits.overrun_mode == OverrunMode.SKIP
    assert options.coupling.series_elastic == SeriesElastic.VIRTUAL
    assert options.control_socket == sock
    defaults = realtime_options_from_args(build_parser().parse_args(["run"]))
    assert defaults == RealtimeRunOptions()  # the flags' defaults are the model's
    with pytest.raises(ValidationError):
        options.seed = 4  # type: ignore[misc]
    with pytest.raises(ValidationError, match="no_phase_lock"):
        RealtimeRunOptions(no_phase_lock=True)  # type: ignore[call-arg]


def test_run_realtime_trial_runs_the_lockstep_rig_from_typed_options(tmp_path):
    assert get_type_hints(run_realtime_trial)["options"] is RealtimeRunOptions
    options = RealtimeRunOptions(rig="lockstep", seed=1)
    trial = Trial(duration_s=0.5)
    out = tmp_path / "t.mcap"
    summary = run_realtime_trial(trial, options, out)
    assert (summary.status, summary.ticks) == (TrialStatus.DONE, 1000)
    assert read_trial_log(out).metadata["hilctl.rig"]["seed"] == 1
    alone = run_realtime_trial(trial, options, None)  # unrecorded: the bench's baseline
    assert (alone.status, alone.ticks) == (TrialStatus.DONE, 1000)


def test_the_bench_builds_its_options_from_its_flags(capsys):
    assert main(["bench", "loop", "--rig", "lockstep", "--seconds", "0.25", "--condition",
                 "alone", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert (result["condition"], result["ticks"], result["status"]) == ("alone", 500, "done")


def _namespace_takers(path: Path) -> list[str]:
    """The functions in ``path`` with a parameter annotated ``argparse.Namespace``."""
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            params = [*node.args.posonlyargs, *node.args.args, *node.args.kwonlyargs]
            if any(a.annotation is not None and "Namespace" in ast.unparse(a.annotation)
                   for a in params):
                found.append(f"{path.relative_to(HILCTL.parent)}:{node.name}")
    return found


def test_no_library_function_takes_an_argparse_namespace():
    """Only the commands (their entry points and the helpers that read their flags) do."""
    takers = [t for f in sorted(HILCTL.rglob("*.py")) if "commands" not in f.parts
              for t in _namespace_takers(f)]
    assert takers == []
