"""Issue 22's acceptance: hilctl drives CANopen devices it did not write.

A CiA 402 drive and a CiA 401 I/O module built on the ``canopen`` library's LocalNode from the
shipped EDS files (:mod:`canopen_devices`, nothing of hilctl's simulator), behind an SLCAN adapter
on a pseudo-terminal; ``hilctl run --rig FILE`` with ``docs/examples/bench-canopen.toml`` changed
in its channel and EDS paths only. What the devices saw at each SYNC is held against what the
trial logged at each tick.

The trials here are short (4 s, a failure's 3 s) to keep the suite fast; a 15 s trial was run
by hand with these helpers (``run_trial(..., 15.0)``, 2026-12-25, the 2-vCPU machine at a load
of 10): done, 30 000 ticks, 30 732 SYNCs each after its one target, mode 8 and operation enabled
until shutdown, 383 pulses and 383 trigger edges. The sensor budget is the simulated rig's
(``--sample-timeout-ticks 100``): a pty's bytes are moved by a kernel worker at normal priority,
with tails of several ms on a shared machine (SYNC to TPDO p99 9 ticks, at most 45, in that
run), which a USB adapter does not have.
"""

from __future__ import annotations

import contextlib
import json
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from canopen_devices import DRIVE_EDS, EMCY_CODE, IO_EDS, Devices, Failure

from hilctl.analysis.replay import replay
from hilctl.drivers.interfaces import Fault
from hilctl.recording.trial_log import TrialLog, read_trial_log
from hilctl.runtime.safety import FATAL_DRIVER_FAULTS
from hilctl.virtual_env.calibration_data import DEFAULT_CALIBRATION_PATH
from hilctl.virtual_env.hil import CouplingParams

EXAMPLE = Path(__file__).resolve().parents[1] / "docs" / "examples" / "bench-canopen.toml"
QUICK_STOP = 0x0002
#: The failures happen this many SYNCs after NMT start: well into the trial (its approach takes
#: ≈ 730 ticks), before its end.
FAIL_AT_SYNC = 2000


def bench_file(tmp_path: Path, channel: str) -> Path:
    """The example rig file with its channel (the adapter's pty) and EDS paths changed."""
    text = EXAMPLE.read_text()
    for old, new in (('interface = "socketcan"', 'interface = "slcan"'),
                     ('channel = "can0"', f'channel = "{channel}"'),
                     ('"eds/generic-cia402-drive.eds"', f'"{DRIVE_EDS}"'),
                     ('"eds/generic-cia401-io.eds"', f'"{IO_EDS}"')):
        assert old in text, old
        text = text.replace(old, new)
    path = tmp_path / "bench.toml"
    path.write_text(text)
    return path


def calibration_file(tmp_path: Path) -> Path:
    """This bench's stimulation calibration: the default preparation's figures under a run id
    of its own (a bench trial refuses the simulated preparation's)."""
    data = json.loads(DEFAULT_CALIBRATION_PATH.read_text())
    path = tmp_path / "calibration.json"
    path.write_text(json.dumps({**data, "run_id": "acceptance-bench"}))
    return path


@contextlib.contextmanager
def devices(failure: Failure | None = None) -> Iterator[Devices]:
    bench = Devices(failure, FAIL_AT_SYNC)
    try:
        yield bench
    finally:
        bench.close()


def run_trial(tmp_path: Path, bench: Devices, duration_s: float) -> tuple[dict, TrialLog]:
    out = tmp_path / "trial.mcap"
    result = subprocess.run(
        [sys.executable, "-m", "hilctl.cli", "run", "--rig",
         str(bench_file(tmp_path, bench.path)), "--calibration", str(calibration_file(tmp_path)),
         "--duration-s", str(duration_s), "--sample-timeout-ticks", "100",
         "--overrun-policy", "skip", "--out", str(out), "--json"],
        capture_output=True, text=True, timeout=300, check=False)
    assert result.stdout.strip(), result.stderr[-2000:]
    return json.loads(result.stdout), read_trial_log(out)


def sync_of_tick(bench: Devices, log: TrialLog, ticks: int) -> int:
    """The index of the SYNC that carried trial tick 0's target: the one offset at which the
    devices' targets are the trial's commands, VCM positions in counts, for its first
    ``ticks`` ticks (the rig file's 1 µm per count)."""
    coupling = CouplingParams.model_validate(log.metadata["hilctl.loop"]["coupling"])
    expected = np.rint((log.columns["l_cmd_m"][:ticks] - coupling.zero_m) * 1e6)
    seen = np.asarray(bench.log.targets)
    offsets = [k for k in range(len(seen) - ticks + 1)
               if np.array_equal(seen[k:k + ticks], expected)]
    assert len(offsets) == 1, f"the trial's commands found at SYNCs {offsets[:5]}"
    return offsets[0]


def test_a_trial_on_devices_hilctl_did_not_write_runs_to_done(tmp_path):
    with devices() as bench:
        summary, log = run_trial(tmp_path, bench, 4.0)
    assert (summary["status"], summary["faults"], summary["ticks"]) == ("done", [], 8000), summary
    seen = bench.log
    assert bench.bus.realtime is not None and bench.bus.errors == 0
    # one SYNC per tick, each after its target: the trial's every tick at consecutive SYNCs
    assert set(seen.target_frames) == {1}
    first = sync_of_tick(bench, log, 8000)
    # mode 8 and operation enabled from NMT start to the trial's end, then quick stop and
    # disable voltage at shutdown (after the held tick that makes the outputs safe)
    end = first + 8000
    assert all(seen.enabled_csp[:end + 1])
    assert seen.states == [(0, "ready to switch on"), (0, "switched on"),
                           (0, "operation enabled"), (end + 1, "quick stop active"),
                           (end + 2, "switch on disabled")]
    assert seen.triggers == int(log.columns["pulse"].sum()) > 0, "each pulse one trigger edge"
    assert np.ptp(log.columns["force_n"]) > 1.0, "the load answered the drive's position"
    report = replay(tmp_path / "trial.mcap")
    assert (report.ticks, report.mismatched_ticks) == (8000, 0)


@pytest.mark.parametrize(("failure", "words"), [
    ("emcy", f"EMCY 0x{EMCY_CODE:04X} from node 1 (drive): continuous over-current"),
    ("heartbeat", "heartbeat of node 1 (drive) missed"),
    ("fault", "drive node 1 (drive) reports a fault: statusword 0x0218 (fault)"),
])
def test_a_failing_device_ends_the_trial_on_the_tick_it_is_seen(tmp_path, failure, words):
    """An EMCY, a heartbeat that stops, a statusword fault: the trial ends on the tick the master
    sees it, the drive quick-stopped by that tick's own SYNC, the fault named in words."""
    with devices(failure) as bench:
        summary, log = run_trial(tmp_path, bench, 3.0)
    seen = bench.log
    assert summary["status"] == "failed" and seen.failed_at_sync == FAIL_AT_SYNC
    (fault,) = summary["faults"]
    assert words in fault["detail"], fault
    ticks = log.columns["tick"]
    fault_tick = int(ticks[-1])
    assert fault["tick"] == fault_tick, "the trial ended on the tick the fault was seen"
    ending = int(FATAL_DRIVER_FAULTS | Fault.DRIVE_FAULT)  # not LATE, a mere count
    bits = log.columns["fault_bits"].astype(np.int64) & ending
    assert bits[-1] and not bits[:-1].any()
    assert [e["tick"] for e in log.events if e["kind"] == "fault"] == [fault_tick]
    # the fault tick's SYNC (the first the trial did not send a command with) is the quick
    # stop's, and it follows the SYNC at which the drive failed
    quick_stop = next(sync for sync, word in seen.controlwords if word == QUICK_STOP)
    assert quick_stop == sync_of_tick(bench, log, fault_tick) + fault_tick > FAIL_AT_SYNC
    if failure != "fault":  # a drive in fault has no quick stop to enter
        assert (quick_stop, "quick stop active") in seen.states
    assert seen.states[-1][1] == "switch on disabled"

