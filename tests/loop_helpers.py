"""Running the real loop against the in-process rig emulator, in lock-step on a virtual clock."""

from __future__ import annotations

import numpy as np

from hilctl.drivers.sim.faults import FaultSpec
from hilctl.drivers.sim.inprocess import LockstepRig
from hilctl.runtime.manager import LoopRuntime
from hilctl.runtime.rigs import lockstep_rig
from hilctl.runtime.rt import VirtualClock
from hilctl.runtime.safety import SafetyLimits
from hilctl.runtime.status import TrialSummary
from hilctl.virtual_env.hil import CouplingParams
from hilctl.virtual_env.metrics import trial_metrics
from hilctl.virtual_env.params import Trial
from hilctl.virtual_env.tick_record import TickRecord


class SteppedRig(LockstepRig):
    """The lock-step in-process rig, with a hook to inject bad samples at the hardware edge and
    a log of every command written to it."""

    force_override = None  # a callable(tick, force) -> force

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.writes: list[tuple[float, bool]] = []  # (setpoint_um, pulse) per write

    def read(self):
        sample = super().read()
        if self.force_override is not None:
            sample = sample._replace(force_n=self.force_override(sample.tick, sample.force_n))
        return sample

    def write(self, setpoint_um: float, enable: bool, pulse: bool,
              amplitude_mv: int | None = None) -> None:
        self.writes.append((setpoint_um, pulse))
        super().write(setpoint_um, enable, pulse, amplitude_mv)


class ListRecorder:
    """Collects what the loop would push into the shared-memory ring."""

    def __init__(self) -> None:
        self.ticks: list[tuple] = []
        self.params: list[dict] = []
        self.events: list[dict] = []
        self.end: dict | None = None
        self.drops = 0  # a list never fills

    def columns(self) -> dict[str, np.ndarray]:
        """The ticks pushed, as columns named by the tick record (phase as int8, as a file's)."""
        table = np.array(self.ticks)
        columns = {name: table[:, i] for i, name in enumerate(TickRecord._fields)}
        columns["phase"] = columns["phase"].astype(np.int8)
        return columns

    def reader_gone(self) -> str | None:
        return None  # a list in this process cannot die apart from the loop

    def push_tick(self, values: tuple) -> bool:
        self.ticks.append(values)
        return True

    def push_params(self, change: dict) -> bool:
        self.params.append(change)
        return True

    def push_event(self, event: dict) -> bool:
        self.events.append(event)
        return True

    def push_end(self, summary: dict) -> bool:
        self.end = summary
        return True


def make_runtime(limits: SafetyLimits | None = None, faults: str = "", seed: int = 0,
                 coupling: CouplingParams | None = None) -> tuple[LoopRuntime, SteppedRig]:
    coupling = coupling or CouplingParams()
    rig, _ = lockstep_rig(coupling, seed, FaultSpec.parse(faults), SteppedRig)
    runtime = LoopRuntime(rig, coupling, limits or SafetyLimits(overrun_mode="skip"),
                          realtime=False, clock=VirtualClock())
    runtime.configure()
    return runtime, rig


def stance_alternation_n(phase: np.ndarray, force_n: np.ndarray) -> np.ndarray:
    """The period-2 (Nyquist) force amplitude (F_k − 2F_k−1 + F_k−2)/4 at every tick that ends
    three ticks of stance: what the explicit virtual-tendon coupling's oscillation shows in."""
    alternating = (force_n[2:] - 2.0 * force_n[1:-1] + force_n[:-2]) / 4.0
    stance = (phase[2:] == 1) & (phase[1:-1] == 1) & (phase[:-2] == 1)
    return alternating[stance]


def stance_chatter_n(phase: np.ndarray, force_n: np.ndarray) -> float:
    """The RMS of :func:`stance_alternation_n` (0 without stance)."""
    alternation = stance_alternation_n(phase, force_n)
    return float(np.sqrt(np.mean(alternation ** 2))) if alternation.size else 0.0


def run_lockstep_trial(trial: Trial, coupling: CouplingParams, seed: int = 0
                       ) -> tuple[TrialSummary, dict[str, np.ndarray]]:
    """One trial on the lock-step rig (preparation ``seed``) with ``coupling``: its summary and
    the columns it logged."""
    runtime, _ = make_runtime(coupling=coupling, seed=seed)
    rec = ListRecorder()
    try:
        summary = runtime.run_trial(trial, rec)
    finally:
        runtime.close()
    return summary, rec.columns()


def run_split_trial(trial: Trial, coupling: CouplingParams, seed: int = 0
                    ) -> tuple[str, float, dict]:
    """:func:`run_lockstep_trial`: (status, RMS of the stance Nyquist force in N,
    docs/design/model.md §9 metrics)."""
    summary, columns = run_lockstep_trial(trial, coupling, seed)
    chatter_n = stance_chatter_n(columns["phase"], columns["force_n"])
    return (outcome(summary.status, summary.faults, trial.params.dt_s), chatter_n,
            trial_metrics(columns, trial.params, summary.status == "collapsed"))


def outcome(status: str, faults: list[dict], dt_s: float) -> str:
    """A trial's status, with its first fault and when it struck: 'failed (vcm_range at 9.40 s)'."""
    if not faults:
        return status
    return f"{status} ({faults[0]['reason']} at {faults[0]['tick'] * dt_s:.2f} s)"
