"""Running the real loop against the in-process rig emulator, in lock-step on a virtual clock."""

from __future__ import annotations

from drivers.sim.faults import FaultSpec
from drivers.sim.inprocess import LockstepRig
from hilctl.loop import LoopRuntime
from hilctl.rigs import lockstep_rig
from hilctl.rt import VirtualClock
from hilctl.safety import SafetyLimits
from virtual_env.hil import CouplingParams


class SteppedRig(LockstepRig):
    """The lock-step in-process rig, with a hook to inject bad samples at the hardware edge."""

    force_override = None  # a callable(tick, force) -> force

    def read(self):
        sample = super().read()
        if self.force_override is not None:
            sample = sample._replace(force_n=self.force_override(sample.tick, sample.force_n))
        return sample


class ListRecorder:
    """Collects what the loop would push into the shared-memory ring."""

    def __init__(self) -> None:
        self.ticks: list[tuple] = []
        self.params: list[dict] = []
        self.events: list[dict] = []
        self.end: dict | None = None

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


def make_runtime(limits: SafetyLimits | None = None, faults: str = "", seed: int = 0
                 ) -> tuple[LoopRuntime, SteppedRig]:
    coupling = CouplingParams()
    rig, _ = lockstep_rig(coupling, seed, FaultSpec.parse(faults), SteppedRig)
    runtime = LoopRuntime(rig, coupling, limits or SafetyLimits(overrun_mode="skip"),
                          realtime=False, clock=VirtualClock())
    runtime.configure()
    return runtime, rig
