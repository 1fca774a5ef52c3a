"""A protocol run on the simulated rig through the real-time loop: every step its own MCAP,
rests time-scaled, the initial-height set's apexes, and a resume that skips what completed."""

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from hilctl.protocol_rig import RealtimeExecutor
from hilctl.safety import SafetyLimits
from hilctl.trial_log import read_trial_log
from protocols.plan import plan_protocol
from protocols.runner import JOURNAL, ProtocolRunner
from protocols.schema import parse_protocol
from virtual_env.hil import CouplingParams

LIBRARY_FILE = "protocols/library/initial_height_set.yaml"


@pytest.fixture(scope="module")
def sim_run(tmp_path_factory):
    """The shipped initial-height set, 12 s trials at three of its heights, on rig-sim."""
    data = yaml.safe_load(Path(LIBRARY_FILE).read_text())
    data["defaults"]["duration_s"] = 12.0
    data["steps"][1]["values"]["initial_height_m"] = [1.0098, 1.1385, 1.188]
    loaded = parse_protocol(yaml.safe_dump(data), "initial_height_set-short.yaml")
    schedule = plan_protocol(loaded)
    # about the run, not fault detection: a loaded machine's stalls must not abort it
    executor = RealtimeExecutor("sim", CouplingParams(), SafetyLimits(overrun_mode="skip"),
                                sample_timeout_ticks=4000)
    runs = tmp_path_factory.mktemp("runs")
    try:
        result = ProtocolRunner(schedule, executor, runs, time_scale=1000.0).run()
    finally:
        executor.close()
    records = [json.loads(line) for line in (result.run_dir / JOURNAL).read_text().splitlines()]
    return result, records, loaded


def test_every_step_ran_through_the_loop_with_its_own_file(sim_run):
    result, records, loaded = sim_run
    assert result.status == "finished"
    done = [r for r in records if r["event"] == "step_completed"]
    kinds = [r["kind"] for r in done]
    assert kinds.count("trial") == 3 and kinds.count("twitch") == 3
    for r in done:
        if r["kind"] in ("trial", "twitch"):
            log = read_trial_log(r["mcap_path"])
            assert log.metadata["hilctl.protocol"]["protocol_sha256"] == loaded.sha256
            assert log.metadata["hilctl.trial"]["mode"] == "protocol-realtime"
            assert log.columns["tick"].tolist() == list(range(len(log.columns["tick"])))
    twitches = [r["metrics"] for r in done if r["kind"] == "twitch"]
    assert all(0.2 < t["peak_force_n"] < 1.0 and t["time_to_peak_s"] > 0 for t in twitches)


def test_initial_heights_on_the_rig_settle_on_its_hopping_attractors(sim_run):
    _, records, _ = sim_run
    trials = [r["metrics"] for r in records
              if r["event"] == "step_completed" and r["kind"] == "trial"]
    apexes = [m["steady_apex_m"] for m in trials]
    firsts = [m["apex_heights_m"][0] for m in trials]
    # drops from well above landing converge on one apex, whatever the height ...
    assert abs(firsts[2] - firsts[1]) > 0.02
    assert abs(apexes[2] - apexes[1]) < 0.05 * np.mean(apexes[1:])
    # ... while the lowest drop settles on a low-hop attractor of the rate-coded stimulation
    # (README, Known limits): the rig, unlike the continuous model, is bistable here
    assert apexes[0] < 0.2 * apexes[1]
