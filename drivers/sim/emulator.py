"""The rig emulator: plant, CAN node and stimulator behind fault injection, one tick at a time.

Transport-free on purpose: it takes the frames and bytes that arrived and returns what the rig
sends back, so the same code runs under ``hilctl rig-sim`` (SLCAN and serial on pseudo-terminals,
its own 2 kHz clock) and in-process (python-can ``virtual`` bus, in-memory serial, stepped by a
test). Deterministic for a seed: the same inputs at the same ticks give the same outputs.
"""

from __future__ import annotations

import random
from typing import Literal

from hilctl.drivers.sim.can_node import RigCanNode
from hilctl.drivers.sim.canopen_emulator import CanopenEmulator
from hilctl.drivers.sim.faults import FaultSpec, FrameFaults, corrupt_bytes
from hilctl.drivers.sim.plant import Plant, PlantConfig
from hilctl.drivers.sim.stim_node import StimNode
from hilctl.virtual_env.params import TICK_S


class RigEmulator:
    def __init__(self, seed: int = 0, plant: PlantConfig | None = None,
                 faults: FaultSpec | None = None) -> None:
        self.faults = faults = faults or FaultSpec()
        faults.check_protocol("hilrig")
        self.plant = Plant(plant or PlantConfig(), seed)
        self._rng = random.Random(f"{seed}:faults")
        self.can_node = RigCanNode(self.plant)
        self.can_node.stuck_after_s = self.faults.stuck_loadcell_after_s
        self.stim_node = StimNode(self.plant, self._rng, self.faults.nack)
        self.link = FrameFaults(self.faults, self._rng)
        self.ticks = 0

    @property
    def now_s(self) -> float:
        return self.ticks * TICK_S

    @property
    def driven(self) -> bool:
        """A master is driving the rig (a trial is running)."""
        return self.can_node.driven

    @property
    def disconnected(self) -> bool:
        start, after = self.can_node.stream_start_s, self.faults.disconnect_after_s
        return start is not None and after is not None and self.now_s - start >= after

    def step(self, can_in: list[tuple[int, bytes]], stim_in: bytes
             ) -> tuple[list[tuple[int, bytes]], bytes]:
        """One rig tick: take inputs at t_k, advance the plant to t_k+1, return the rig's output."""
        if self.disconnected:
            self.ticks += 1
            return [], b""
        now = self.now_s
        for frame_id, data in can_in:
            self.can_node.receive(frame_id, data, now)
        stim_out = corrupt_bytes(self.stim_node.receive(stim_in), self.faults.corrupt, self._rng)
        self.plant.advance(TICK_S)
        self.ticks += 1
        return self.link.apply(self.now_s, self.can_node.tick(self.now_s)), stim_out


#: ``--protocol``: what the simulated rig speaks: hilctl's own frames (the DBC and the serial
#: stimulator) or CANopen (a CiA 402 drive and a CiA 401 I/O module).
SimProtocol = Literal["hilrig", "canopen"]
PROTOCOLS: tuple[SimProtocol, ...] = ("hilrig", "canopen")
DEFAULT_PROTOCOL: SimProtocol = "hilrig"


def emulator_for(protocol: SimProtocol, seed: int = 0, plant: PlantConfig | None = None,
                 faults: FaultSpec | None = None) -> RigEmulator | CanopenEmulator:
    """The emulator of ``protocol`` over the same plant and preparation; ValueError names a
    fault the protocol's rig cannot show."""
    if protocol == "canopen":
        return CanopenEmulator(seed, plant, faults)
    return RigEmulator(seed, plant, faults)
