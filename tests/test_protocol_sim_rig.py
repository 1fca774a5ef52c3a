"""Protocols through the real-time loop: over rig-sim's pseudo-terminals, and on the rig
emulator in lock-step (deterministic), where the shipped initial-height set is checked."""

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from hilctl.protocols.plan import PlannedTrial, plan_protocol
from hilctl.protocols.runner import JOURNAL, ProtocolRunner
from hilctl.protocols.schema import parse_protocol
from hilctl.recording.trial_log import read_trial_log
from hilctl.runs.rig_executor import LOCKSTEP, RealtimeExecutor
from hilctl.runtime.safety import SafetyLimits
from hilctl.virtual_env.hil import CouplingParams

LIBRARY_FILE = Path("protocols/library/initial_height_set.yaml")


def _run(loaded, rig: str, tmp_path, **executor):
    executor = RealtimeExecutor(rig, CouplingParams(), SafetyLimits(overrun_mode="skip"),
                                **executor)
    try:
        result = ProtocolRunner(plan_protocol(loaded), executor, tmp_path,
                                time_scale=1000.0).run()
    finally:
        executor.close()
    records = [json.loads(line) for line in (result.run_dir / JOURNAL).read_text().splitlines()]
    return result, [r for r in records if r["event"] == "step_completed"]


def test_a_protocol_runs_through_the_loop_on_rig_sim(tmp_path):
    data = yaml.safe_load(LIBRARY_FILE.read_text())
    data["defaults"]["duration_s"] = 4.0
    data["steps"][1]["values"]["initial_height_m"] = [1.1385, 1.188]
    loaded = parse_protocol(yaml.safe_dump(data), "initial_height_set-short.yaml")
    # about the run, not fault detection: a loaded machine's stalls must not abort it
    result, done = _run(loaded, "sim", tmp_path, sample_timeout_ticks=4000)
    assert result.status == "finished"
    kinds = [r["kind"] for r in done]
    assert kinds.count("trial") == 2 and kinds.count("twitch") == 2 and "rest" in kinds
    for r in done:
        if r["kind"] in ("trial", "twitch"):
            log = read_trial_log(r["mcap_path"])
            assert log.metadata["hilctl.protocol"]["protocol_sha256"] == loaded.sha256
            assert log.metadata["hilctl.trial"]["mode"] == "protocol-realtime"
            assert log.columns["tick"].tolist() == list(range(len(log.columns["tick"])))
    twitches = [r["metrics"] for r in done if r["kind"] == "twitch"]
    assert all(0.2 < t["peak_force_n"] < 1.0 and t["time_to_peak_s"] > 0 for t in twitches)


@pytest.fixture(scope="module")
def lockstep_run(tmp_path_factory):
    """The initial-height set at the default trial's offset (0.1: at the thesis's 0.01 the
    simulated preparation's landings need more than the VCM's travel) from three heights."""
    data = yaml.safe_load(LIBRARY_FILE.read_text())
    data["defaults"]["offset"] = 0.1
    data["steps"][1]["values"]["initial_height_m"] = [1.0395, 1.1385, 1.188]
    loaded = parse_protocol(yaml.safe_dump(data), "initial_height_set-0.1.yaml")
    return (*_run(loaded, LOCKSTEP, tmp_path_factory.mktemp("runs")), loaded)


def test_the_initial_height_set_on_the_rig_emulator(lockstep_run):
    result, done, loaded = lockstep_run
    assert result.status == "finished"
    heights = [s.trial.initial_height_m for s in plan_protocol(loaded).steps
               if isinstance(s, PlannedTrial)]
    trials = [r["metrics"] for r in done if r["kind"] == "trial"]
    assert len(trials) == len(heights) == 3 and not any(m["collapsed"] for m in trials)
    apexes = np.array([m["steady_apex_m"] for m in trials])
    firsts = np.array([m["apex_heights_m"][0] for m in trials])
    # the drops start far apart and end near one apex, lower from trial to trial as the
    # preparation tires (measured: steady 437, 400, 369 mm; each reference twitch lower)
    assert np.ptp(firsts) > 0.05
    assert np.ptp(apexes) < 0.2 * apexes.mean()
    assert list(apexes) == sorted(apexes, reverse=True)
    twitches = [r["metrics"]["peak_force_n"] for r in done if r["kind"] == "twitch"]
    assert twitches == sorted(twitches, reverse=True)


def test_the_lockstep_rig_is_deterministic(lockstep_run, tmp_path):
    _, done, _ = lockstep_run
    data = yaml.safe_load(LIBRARY_FILE.read_text())
    data["defaults"]["offset"] = 0.1
    data["steps"][1]["values"]["initial_height_m"] = [1.0395]
    _, again = _run(parse_protocol(yaml.safe_dump(data), "one.yaml"), LOCKSTEP, tmp_path)
    first = read_trial_log(next(r for r in done if r["kind"] == "trial")["mcap_path"])
    second = read_trial_log(next(r for r in again if r["kind"] == "trial")["mcap_path"])
    for name in ("force_n", "y_m", "stim", "pulse", "l_cmd_m"):
        assert np.array_equal(first.columns[name], second.columns[name]), name
