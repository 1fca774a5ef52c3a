"""Restarting the service keeps the registry; a trial a crash interrupted is marked and its file
recovered; only files inside the data directory are ever served."""

from __future__ import annotations

import shutil
import socket
import subprocess
import sys

from api_harness import Server

from hilctl.recording.trial_log import TICK_FIELDS, TICK_TOPIC, TrialLogWriter, read_trial_log
from hilctl.registry import CRASH_ERROR, Registry
from hilctl.virtual_env.params import Trial

CRASHED = "c" * 32
OUTSIDE = "d" * 32
PROTOCOL = """
metadata: {name: kept_across_restarts, version: "1.0", description: restart probe}
steps: [{kind: trial, duration_s: 1.0}]
"""


def _abandon_trial_file(path, n_ticks=20000):
    """What a killed recorder leaves: complete chunks, no summary, no footer."""
    writer = TrialLogWriter(path, 0.0005)
    for k in range(n_ticks):
        writer.write(TICK_TOPIC, k, dict.fromkeys(TICK_FIELDS, 0.0) | {"tick": k, "phase": 0})
    writer._file.flush()
    shutil.copy(path, path.with_suffix(".left"))
    writer.close()
    shutil.move(path.with_suffix(".left"), path)


def test_restart_keeps_registry_and_recovers_crashed_trial(tmp_path):
    with Server(tmp_path) as first, first.client(headers=first.auth) as c:
        assert c.post("/protocols", json={"yaml": PROTOCOL}).status_code == 201

    # the service "crashed" during a trial: the row says running, the file has no footer
    mcap = tmp_path / "trials" / f"{CRASHED}.mcap"
    mcap.parent.mkdir(exist_ok=True)
    _abandon_trial_file(mcap)
    secret = tmp_path.parent / "outside.mcap"
    shutil.copy(mcap, secret)
    reg = Registry(tmp_path / "registry.sqlite")
    params = Trial().model_dump(mode="json")
    reg.create_trial(CRASHED, params)
    reg.mark_running(CRASHED, str(mcap), 0)
    reg.create_trial(OUTSIDE, params)
    reg.mark_running(OUTSIDE, str(secret), 0)
    reg.finish(OUTSIDE, "done")
    reg.close()

    with Server(tmp_path) as second, second.client() as c:
        page = c.get("/trials").json()
        crashed = c.get(f"/trials/{CRASHED}").json()
        download = c.get(f"/trials/{CRASHED}/mcap")
        outside = c.get(f"/trials/{OUTSIDE}/mcap")
        kept = c.get("/protocols/kept_across_restarts")

    assert page["total"] == 2
    assert crashed["status"] == "failed"
    assert crashed["error"].startswith(CRASH_ERROR) and "MCAP recovered" in crashed["error"]
    assert download.status_code == 200
    assert download.content.startswith(b"\x89MCAP0\r\n")
    (tmp_path / "downloaded.mcap").write_bytes(download.content)
    assert len(read_trial_log(tmp_path / "downloaded.mcap").columns["tick"]) > 0
    assert outside.status_code == 404  # registered, but outside the data directory
    assert kept.status_code == 200


def test_a_port_in_use_is_one_clear_error_before_any_loop_starts(tmp_path):
    with socket.create_server(("127.0.0.1", 0)) as taken:
        port = taken.getsockname()[1]
        result = subprocess.run(
            [sys.executable, "-m", "hilctl.cli", "serve", "--sim", "--port", str(port),
             "--data-dir", str(tmp_path)], capture_output=True, text=True, timeout=120)
    assert result.returncode == 2, result
    assert (f"hilctl serve: --host 127.0.0.1 --port {port}: cannot listen there "
            "(Address already in use)") in result.stderr
    assert not (tmp_path / "loop.sock").exists()  # no loop, no rig-sim was started
