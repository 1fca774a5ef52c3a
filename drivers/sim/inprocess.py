"""The simulated rig in the test's own process, stepped by the caller: fast and deterministic."""

from __future__ import annotations

import contextlib
import itertools
import threading
import time
from collections.abc import Callable, Iterator

from hilctl.drivers.config import RigConfig, rig_config
from hilctl.drivers.rig import RigIO, RigSample, open_rig
from hilctl.drivers.sim.canopen_emulator import EXAMPLE_RIG, CanopenEmulator, example_rig_data
from hilctl.drivers.sim.emulator import DEFAULT_PROTOCOL, RigEmulator, SimProtocol
from hilctl.drivers.sim.faults import FaultSpec
from hilctl.drivers.sim.memory_serial import MemorySerial, serial_pair
from hilctl.drivers.sim.plant import PlantConfig
from hilctl.drivers.sim.ports import CanPort, MemoryBytePort, RigRunner, VirtualCanPort

_CHANNELS = itertools.count()


class InProcessRig:
    """``rig.open()`` gives the driver-side RigIO; ``rig.tick()`` runs one rig tick (0.5 ms).

    ``protocol`` ``canopen`` puts the plant behind the simulated CANopen slaves, the drivers'
    configuration then the example CANopen bench's on this rig's virtual bus."""

    #: The CAN bus between the drivers and the emulator: python-can's interface name, and the
    #: emulator's port on it (drivers/sim/lockstep_bus.py has the copy-free one).
    can_interface = "virtual"
    can_port: Callable[[str], CanPort] = VirtualCanPort

    def __init__(self, seed: int = 0, faults: FaultSpec | None = None,
                 plant: PlantConfig | None = None,
                 protocol: SimProtocol = DEFAULT_PROTOCOL) -> None:
        self.channel = f"hilrig-inprocess-{next(_CHANNELS)}"
        self.protocol = protocol
        self._tick_lock = threading.Lock()
        self.host_serial: MemorySerial | None = None
        self.emulator: RigEmulator | CanopenEmulator
        if protocol == "canopen":
            # the CANopen master's bring-up reads the bus from the canopen library's notifier
            # thread: it needs python-can's thread-safe virtual bus, whatever the class says
            self.can_interface = "virtual"
            self.emulator = CanopenEmulator(seed, plant, faults)
            self.runner: RigRunner = RigRunner(self.emulator, VirtualCanPort(self.channel), None)
        else:
            self.emulator = RigEmulator(seed, plant, faults)
            self.host_serial, device_serial = serial_pair(self.channel)
            self.runner = RigRunner(self.emulator, self.can_port(self.channel),
                                    MemoryBytePort(device_serial))

    def config(self, **sections: dict) -> RigConfig:
        """The drivers' configuration for this rig; the load cell calibrated for its plant
        unless ``load_cell`` is given."""
        can = {"interface": self.can_interface, "channel": self.channel}
        plant = self.emulator.plant.config
        if self.protocol == "canopen":
            return rig_config(example_rig_data(can, plant, **sections), rig_file=str(EXAMPLE_RIG))
        return rig_config({"can": can, "load_cell": plant.load_cell_section(), **sections})

    def open(self, **sections: dict) -> RigIO:
        return open_rig(self.config(**sections), stimulator_port=self.host_serial, pump=self.tick)

    def tick(self) -> None:
        with self._tick_lock:
            self.runner.tick()

    @contextlib.contextmanager
    def serving(self) -> Iterator[None]:
        """The CANopen rig's slaves answering on their own while a lifecycle call runs: the
        master's bring-up and shutdown wait on the library's SDO client and heartbeats, which
        no pump reaches. The plant is frozen meanwhile (bring-up is not trial time), so that a
        trial does not depend on how long the host took. Today's rig needs none of it."""
        emulator = self.emulator
        if not isinstance(emulator, CanopenEmulator):
            yield
            return
        stop = threading.Event()

        def serve() -> None:
            while not stop.is_set():
                self.tick()
                time.sleep(0)  # let the master's thread run between ticks

        emulator.freeze()
        thread = threading.Thread(target=serve, name="canopen-slaves", daemon=True)
        thread.start()
        try:
            yield
        finally:
            stop.set()
            thread.join()
            emulator.thaw()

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
        with self.sim.serving():
            self.io.configure()

    def activate(self) -> None:
        with self.sim.serving():
            self.io.activate()

    def deactivate(self) -> None:
        with self.sim.serving():
            self.io.deactivate()

    def close(self) -> None:
        with self.sim.serving():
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

    @property
    def device_error(self) -> str | None:
        return self.io.device_error

    def write(self, setpoint_um: float, enable: bool, pulse: bool,
              amplitude_mv: int | None = None) -> None:
        self.io.write(setpoint_um, enable, pulse, amplitude_mv)
