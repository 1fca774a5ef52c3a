"""The simulated CANopen bench: the plant and preparation behind a CiA 402 drive and a CiA 401
I/O module, one tick at a time, with the CANopen rig's fault injection.

The same contract as :class:`~hilctl.drivers.sim.emulator.RigEmulator` (frames in, frames out,
transport-free, deterministic for a seed), so ``hilctl rig-sim --protocol canopen`` and the
lock-step rig run it over the same ports. Within a tick: the frames that arrived are handed to
both slaves in order (an RPDO latched, a SYNC applying the latched RPDOs: the drive's target, the
I/O module's trigger and amplitude), the plant advances, and each slave sends what is due,
synchronous TPDOs sampled then in answer to that tick's SYNC. There is no serial stimulator.
"""

from __future__ import annotations

import random
import tomllib
from pathlib import Path
from typing import Any

from hilctl.drivers.sim.canopen_drive import REGISTER_GENERIC, WINDOW_OFF, Cia402Drive, PowerState
from hilctl.drivers.sim.canopen_io import Cia401Io, loadcell_calibration
from hilctl.drivers.sim.canopen_slave import CanopenSlave, Frame
from hilctl.drivers.sim.faults import FaultSpec, FrameFaults
from hilctl.drivers.sim.plant import Plant, PlantConfig
from hilctl.virtual_env.params import TICK_S

#: The shipped example bench (its rig file and EDS files), which the simulated one mirrors.
EXAMPLES = Path(__file__).resolve().parents[2] / "docs" / "examples"
EXAMPLE_RIG = EXAMPLES / "bench-canopen.toml"
DRIVE_EDS = EXAMPLES / "eds" / "generic-cia402-drive.eds"
IO_EDS = EXAMPLES / "eds" / "generic-cia401-io.eds"
DRIVE_NODE_ID, IO_NODE_ID = 1, 2
#: An error code for a fault reported by the statusword alone (CiA 301: generic error).
_GENERIC_ERROR = 0x1000
#: The encoder slip injected with the following-error window off: a lost index pulse's worth.
_SLIP_COUNTS = 10_000


def example_rig_data(can: dict[str, Any], plant: PlantConfig, **sections: dict[str, Any]
                     ) -> dict[str, Any]:
    """The example bench's rig file as a mapping, made the simulated bench's: its bus ``can``,
    its EDS paths absolute, its force read with the simulated module's calibration (as a
    bench's is from its calibration sheet), each of ``sections`` merged into the file's table
    of that name. Validate it with ``rig_config(data, rig_file=str(EXAMPLE_RIG))``."""
    data = tomllib.loads(EXAMPLE_RIG.read_text())
    canopen = data["canopen"]
    nodes = {name: {**node, "eds": str((EXAMPLE_RIG.parent / node["eds"]).resolve())}
             for name, node in canopen["nodes"].items()}
    offset_counts, n_per_count = loadcell_calibration(plant)
    force = {**canopen["signals"]["force"], "offset_counts": offset_counts,
             "n_per_count": n_per_count}
    data = {**data, "can": can, "canopen": {
        **canopen, "nodes": nodes, "signals": {**canopen["signals"], "force": force}}}
    return {**data, **{name: {**data.get(name, {}), **section}
                       for name, section in sections.items()}}


def _error_register(code: int) -> int:
    """The error register 0x1001 for an EMCY code: generic, plus the class's bit (CiA 301
    7.5.2.2: current 0x2xxx, voltage 0x3xxx, temperature 0x4xxx, communication 0x8xxx)."""
    bit = {0x2: 0x02, 0x3: 0x04, 0x4: 0x08, 0x8: 0x10}.get(code >> 12, 0)
    return REGISTER_GENERIC | bit


class CanopenEmulator:
    def __init__(self, seed: int = 0, plant: PlantConfig | None = None,
                 faults: FaultSpec | None = None, *, drive_eds: Path = DRIVE_EDS,
                 io_eds: Path = IO_EDS) -> None:
        self.faults = faults = faults or FaultSpec()
        faults.check_protocol("canopen")
        self.plant = Plant(plant or PlantConfig(), seed)
        self.drive = Cia402Drive(self.plant)
        self.io = Cia401Io(self.plant)
        self.drive_slave = CanopenSlave(DRIVE_NODE_ID, drive_eds, self.drive)
        self.drive.slave = self.drive_slave
        self.io_slave = CanopenSlave(IO_NODE_ID, io_eds, self.io)
        self.slaves = (self.drive_slave, self.io_slave)
        self.link = FrameFaults(faults, random.Random(f"{seed}:faults"))
        self.ticks = 0
        #: The tick of the first SYNC with the drive in operation enabled: the faults' zero.
        self.stream_start_tick: int | None = None
        #: Bring-up on an in-process rig: the slaves answer, the plant does not move.
        self.frozen = False
        self._fired: set[str] = set()
        self._dropout_left = 0

    @property
    def now_s(self) -> float:
        return self.ticks * TICK_S

    @property
    def driven(self) -> bool:
        """A master has the drive in operation enabled (a trial is running)."""
        return self.drive.state is PowerState.OPERATION_ENABLED

    @property
    def disconnected(self) -> bool:
        return self._due("disconnect_after_s", once=False)

    def step(self, can_in: list[Frame], stim_in: bytes) -> tuple[list[Frame], bytes]:
        """One rig tick: the frames at t_k to the slaves, the plant to t_k+1, their answers."""
        if self.disconnected:
            self.ticks += 1
            return [], b""
        for frame_id, data in can_in:
            for slave in self.slaves:
                slave.receive(frame_id, data)
        if self.frozen:
            return [frame for slave in self.slaves
                    for frame in slave.transmit(self.now_s, sample=False)], b""
        if self.stream_start_tick is None and self.driven and self.drive_slave.syncs_seen:
            self.stream_start_tick = self.ticks
        self._inject()
        self.plant.advance(TICK_S)
        self.ticks += 1
        now = self.now_s
        frames = [frame for slave in self.slaves for frame in slave.transmit(now)]
        return self.link.apply(now, frames), b""

    def freeze(self) -> None:
        """Stop the plant's clock: the master's bring-up on an in-process rig, which is not
        trial time (its SDO exchanges take however long the host takes)."""
        self.frozen = True

    def thaw(self) -> None:
        """The plant's clock runs again, the heartbeats' periods counted from here, so that
        what follows does not depend on how long bring-up took."""
        self.frozen = False
        for slave in self.slaves:
            slave.restart_heartbeat()

    def _due(self, name: str, once: bool = True) -> bool:
        """Whether the fault ``name`` (a time after the stream's start) is due now; with
        ``once``, true on the first tick it is only."""
        after_s, start = getattr(self.faults, name), self.stream_start_tick
        if after_s is None or start is None or self.ticks - start < round(after_s / TICK_S):
            return False
        if not once:
            return True
        if name in self._fired:
            return False
        self._fired.add(name)
        return True

    def _inject(self) -> None:
        faults, drive = self.faults, self.drive
        if self._due("emcy_after_s"):
            drive.fault(faults.emcy_code, _error_register(faults.emcy_code))
        if self._due("statusword_fault_after_s"):
            drive.fault(_GENERIC_ERROR, emcy=False)
        if self._due("heartbeat_stop_after_s"):
            self.drive_slave.heartbeat_enabled = False
        if self._due("following_error_after_s"):
            window = drive.window
            drive.encoder_slip = _SLIP_COUNTS if window == WINDOW_OFF else \
                min(window + 1, _SLIP_COUNTS * 100)
        if self._due("stuck_loadcell_after_s"):
            self.io.held_counts = self.io.loadcell_counts
        if self._due("tpdo_dropout_after_s"):
            self._dropout_left = faults.tpdo_dropout_ticks
        dropping = self._dropout_left > 0
        for slave in self.slaves:
            slave.tpdo_enabled = not dropping
        if dropping:
            self._dropout_left -= 1

