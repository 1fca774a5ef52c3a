"""``hilctl simulate`` as a user runs it: JSON keys, an MCAP file, clean refusals."""

import json
import subprocess
import sys

import pytest
from mcap.reader import make_reader

from hilctl.cli import main
from hilctl.recording.trial_log import read_trial_log
from hilctl.virtual_env.params import ModelParams

KEYS = {"steady_apex_m", "apex_spread_m", "apex_heights_m", "cycle", "hop_frequency_hz",
        "leg_stiffness_n_per_m", "max_compression", "collapsed", "ticks", "wall_s", "work_loop",
        "status", "faults"}
LOOP_KEYS = {"w_in_j", "w_out_j", "net_j", "lobe_absorb_j", "lobe_return_j", "hysteresis",
             "linearity_r2"}


def _run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "hilctl.cli", *args], capture_output=True,
                          text=True, check=False)


def test_json_output_has_every_key(capsys):
    assert main(["simulate", "--duration-s", "4", "--gain", "2", "--offset", "0.1", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) == KEYS and set(out["work_loop"]) == LOOP_KEYS
    assert out["ticks"] == 8000 and not out["collapsed"]
    assert len(out["apex_heights_m"]) >= 3


def test_set_overrides_a_model_parameter(capsys):
    main(["simulate", "--duration-s", "3", "--json"])
    base = json.loads(capsys.readouterr().out)
    main(["simulate", "--duration-s", "3", "--json", "--set", "mass_kg=0.0002"])
    lighter = json.loads(capsys.readouterr().out)
    assert lighter["apex_heights_m"][0] > base["apex_heights_m"][0]


def test_out_writes_an_mcap_with_every_tick_and_the_parameters(tmp_path, capsys):
    path = tmp_path / "trial.mcap"
    assert main(["simulate", "--duration-s", "2", "--delay-ms", "10", "--out", str(path)]) == 0
    assert "wrote" in capsys.readouterr().out
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        topics = {c.topic: c for c in summary.channels.values()}
        assert topics["/hil/tick"].message_encoding == "json"
        assert summary.schemas[topics["/hil/tick"].schema_id].encoding == "jsonschema"
        assert summary.statistics.channel_message_counts[topics["/hil/tick"].id] == 4000
    log = read_trial_log(path)
    assert log.columns["tick"].tolist() == list(range(4000))
    assert ModelParams.model_validate(log.metadata["hilctl.params"]).delay_ms == 10.0
    assert {e["kind"] for e in log.events} >= {"touchdown", "takeoff"}


@pytest.mark.parametrize(("args", "needle"), [
    (["--offset", "1.5"], "offset = 1.5"),
    (["--delay-ms", "0.3"], "delay_ms = 0.3"),
    (["--set", "mass_kg=-1"], "mass_kg = -1"),
    (["--set", "bogus=1"], "unknown parameter"),
    (["--set", "dt_s=0.01"], "--set dt_s=0.01: the tick period is fixed per rig"),
    (["--initial-height-m", "0.5"], "initial_height_m = 0.5"),
    (["--n-sub", "0"], "--n-sub = 0"),
])
def test_bad_input_exits_non_zero_with_a_message_and_no_traceback(args, needle):
    result = _run_cli("simulate", "--duration-s", "1", *args)
    assert result.returncode == 2
    assert needle in result.stderr
    assert "Traceback" not in result.stderr
