"""The simulated CANopen rig's fault injection end to end (issue 22, item 5): each ``--faults``
entry of the slaves, through the master and the loop of a lock-step trial, ends the trial on the
tick the master sees it, with the drive quick-stopped and the fault in words; and ``--faults``
refuses what the rig of a protocol cannot show."""

from __future__ import annotations

import subprocess
import sys

import pytest

from hilctl.drivers.sim.canopen_drive import PowerState
from hilctl.drivers.sim.faults import FaultSpec
from hilctl.drivers.sim.inprocess import LockstepRig
from hilctl.runtime.manager import LoopRuntime
from hilctl.runtime.rigs import lockstep_rig
from hilctl.runtime.rt import VirtualClock
from hilctl.runtime.safety import SafetyLimits
from hilctl.virtual_env.hil import CouplingParams
from hilctl.virtual_env.params import ModelParams, Trial

TRIAL = Trial(params=ModelParams(), duration_s=1.5)
#: The faults' time, from the first SYNC with the drive enabled (in the approach, ≈ 0.36 s
#: before the trial's first tick): in the trial's first flight.
AFTER_S = 0.6


def faulted_trial(spec: str) -> tuple[dict, int, LockstepRig]:
    """A lock-step CANopen trial with ``--faults spec``: its first fault, its tick count, and
    the rig (its emulator's drive has the states it went through)."""
    coupling = CouplingParams()
    rig, _ = lockstep_rig(coupling, 0, FaultSpec.parse(spec), protocol="canopen")
    runtime = LoopRuntime(rig, coupling, SafetyLimits(overrun_mode="skip"), realtime=False,
                          clock=VirtualClock())
    try:
        runtime.configure()
        summary = runtime.run_trial(TRIAL, None)
    finally:
        runtime.close()
    assert summary.status == "failed", summary
    return summary.faults[0], summary.ticks, rig


@pytest.fixture(scope="module")
def seen() -> dict[str, tuple[dict, int, LockstepRig]]:
    specs = {
        "emcy": f"emcy_after_s={AFTER_S},emcy_code=0x2310",
        "statusword": f"statusword_fault_after_s={AFTER_S}",
        "following": f"following_error_after_s={AFTER_S}",
        "heartbeat": f"heartbeat_stop_after_s={AFTER_S}",
        "tpdo": f"tpdo_dropout_after_s={AFTER_S},tpdo_dropout_ticks=20",
    }
    return {name: faulted_trial(spec) for name, spec in specs.items()}


@pytest.mark.parametrize(("name", "words"), [
    ("emcy", "EMCY 0x2310 from node 1 (drive): continuous over-current"),
    ("statusword", "drive node 1 (drive) reports a fault: statusword 0x"),
    ("following", "EMCY 0x8611 from node 1 (drive): following error"),
    ("heartbeat", "heartbeat of node 1 (drive) missed for "),
    ("tpdo", "TPDO 1 of node 1 (drive) missing for 5 ticks (canopen.tpdo_timeout_ticks = 4)"),
])
def test_each_injected_fault_ends_the_trial_on_the_tick_it_is_seen(seen, name, words) -> None:
    fault, ticks, rig = seen[name]
    assert words in fault["detail"], fault
    assert fault["tick"] == ticks - 1 > 0, "the trial's last tick, after its first"
    drive = rig.sim.emulator.drive
    if name in ("heartbeat", "tpdo"):  # the drive was well: the master quick-stopped it
        assert PowerState.QUICK_STOP_ACTIVE in drive.states_seen
    assert drive.state is PowerState.SWITCH_ON_DISABLED, "shut down, whatever ended the trial"


def test_the_faults_are_seen_when_their_frames_say_so(seen) -> None:
    """In lock-step the slaves' answer to a tick's SYNC is read on the next tick: the EMCY, the
    faulted statusword and the following error (an EMCY) on the same tick; the missing TPDO
    tpdo_timeout_ticks + 1 ticks later; the heartbeat after its consumer time at the most."""
    tick = {name: fault["tick"] for name, (fault, _, _) in seen.items()}
    assert tick["emcy"] == tick["statusword"] == tick["following"]
    assert tick["tpdo"] == tick["emcy"] + 4
    assert tick["emcy"] < tick["heartbeat"] <= tick["emcy"] + 500  # 250 ms consumer time


@pytest.mark.parametrize(("protocol", "spec", "refusal"), [
    ("canopen", "nack=0.1", "--faults nack: a fault of the serial stimulator"),
    ("hilrig", "emcy_after_s=1", "--faults emcy_after_s: a fault of the CANopen slaves"),
])
def test_a_fault_the_protocols_rig_cannot_show_is_refused(protocol, spec, refusal) -> None:
    result = subprocess.run([sys.executable, "-m", "hilctl.cli", "run", "--rig", "lockstep",
                             "--protocol", protocol, "--faults", spec, "--duration-s", "1"],
                            capture_output=True, text=True, timeout=120, check=False)
    assert result.returncode == 2 and refusal in result.stderr, result.stderr
    assert "Traceback" not in result.stderr
