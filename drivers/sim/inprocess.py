"""The simulated rig in the test's own process, stepped by the caller: fast and deterministic."""

from __future__ import annotations

import itertools
from collections.abc import Callable

from hilctl.drivers.config import RigConfig, rig_config
from hilctl.drivers.rig import RigIO, RigSample, open_rig
from hilctl.drivers.sim.emulator import RigEmulator
from hilctl.drivers.sim.faults import FaultSpec
from hilctl.drivers.sim.memory_serial import serial_pair
from hilctl.drivers.sim.plant import PlantConfig
from hilctl.drivers.sim.ports import CanPort, MemoryBytePort, RigRunner, VirtualCanPort

_CHANNELS = itertools.count()


class InProcessRig:
    """``rig.open()`` gives the driver-side RigIO; ``rig.tick()`` runs one rig tick (0.5 ms)."""

    #: The CAN bus between the drivers and the emulator: python-can's interface name, and the
    #: emulator's port on it (drivers/sim/lockstep_bus.py has the copy-free one).
    can_interface = "virtual"
    can_port: Callable[[str], CanPort] = VirtualCanPort

    def __init__(self, seed: int = 0, faults: FaultSpec | None = None,
                 plant: PlantConfig | None = None) -> None:
        self.channel = f"hilrig-inprocess-{next(_CHANNELS)}"
        self.emulator = RigEmulator(seed, plant, faults)
        self.host_serial, device_serial = serial_pair(self.channel)
        self.runner = RigRunner(self.emulator, self.can_port(self.channel),
                                MemoryBytePort(device_serial))

    def config(self, **sections: dict) -> RigConfig:
        """The drivers' configuration for this rig; the load cell calibrated for its plant
        unless ``load_cell`` is given."""
        return rig_config({"can": {"interface": self.can_interface, "channel": self.channel},
                           "load_cell": self.emulator.plant.config.load_cell_section(),
                           **sections})

    def open(self, **sections: dict) -> RigIO:
        return open_rig(self.config(**sections), stimulator_port=self.host_serial, pump=self.tick)

    def tick(self) -> None:
        self.runner.tick()

    def close(self) -> None:
        self.runner.close()


class LockstepRig:
    """The in-process rig behind the loop's ``Rig`` interface, advanced one rig tick per read.

    Controller and emulator then alternate exactly once per tick, so a trial is deterministic
    and, with a virtual clock on the loop, runs as fast as the CPU allows. The drivers, codecs
    and wire protocols are the real ones; only the clock and the transport are in-process.
    """

    def __init__(self, rig: InProcessRig, **sections: dict) -> None:
        self.sim = rig
        self.io = rig.open(**sections)

    def configure(self) -> None:
        self.io.configure()

    def activate(self) -> None:
        self.io.activate()

    def deactivate(self) -> None:
        self.io.deactivate()

    def close(self) -> None:
        self.io.close()
        self.sim.close()

    def read(self) -> RigSample:
        self.sim.tick()
        return self.io.read()

    def drain(self) -> None:
        """Nothing arrives between reads: the in-process rig moves only when read."""

    def rest(self, duration_s: float) -> None:
        """A protocol's rest: the preparation recovers as if that much time had passed."""
        self.sim.emulator.plant.rest(duration_s)

    @property
    def link_error(self) -> str | None:
        return self.io.link_error

    def write(self, setpoint_um: float, enable: bool, pulse: bool,
              amplitude_mv: int | None = None) -> None:
        self.io.write(setpoint_um, enable, pulse, amplitude_mv)
