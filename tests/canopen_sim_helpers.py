"""A CANopen master for the simulated slaves' tests: the ``canopen`` library's own RemoteNode
(SDO client, PDO maps, NMT) on a network whose every frame steps the emulator one tick, so that a
blocking SDO exchange completes in the caller's thread, deterministically."""

from __future__ import annotations

import canopen

from hilctl.drivers.sim.canopen_emulator import DRIVE_EDS, IO_EDS, CanopenEmulator

SYNC = 0x080


class SteppedNetwork(canopen.Network):
    """Each frame sent is one emulator tick; what the slaves answer is fed straight back."""

    def __init__(self, emulator: CanopenEmulator) -> None:
        super().__init__()
        self.emulator = emulator
        self.received: list[tuple[int, bytes]] = []

    def send_message(self, can_id: int, data: bytes, remote: bool = False) -> None:
        self.step([(can_id, bytes(data))])

    def step(self, frames: list[tuple[int, bytes]]) -> list[tuple[int, bytes]]:
        out, _ = self.emulator.step(frames, b"")
        self.received += out
        for frame_id, data in out:
            self.notify(frame_id, bytearray(data), 0.0)
        return out


def master(emulator: CanopenEmulator) -> tuple[SteppedNetwork, canopen.RemoteNode,
                                               canopen.RemoteNode]:
    network = SteppedNetwork(emulator)
    drive = network.add_node(canopen.RemoteNode(1, str(DRIVE_EDS)))
    io = network.add_node(canopen.RemoteNode(2, str(IO_EDS)))
    return network, drive, io


def map_pdo(pdo_map: canopen.pdo.base.PdoMap, *objects: tuple[int, int],
            trans_type: int = 1) -> None:
    """Map ``objects`` into one PDO, synchronous every ``trans_type`` SYNC, written by SDO."""
    pdo_map.clear()
    for index, subindex in objects:
        pdo_map.add_variable(index, subindex)
    pdo_map.trans_type = trans_type
    pdo_map.enabled = True
    pdo_map.save()


def bring_up(network: SteppedNetwork, drive: canopen.RemoteNode, io: canopen.RemoteNode,
             window: int = 0xFFFF_FFFF) -> None:
    """The bring-up a master does: PDOs, CSP, window, heartbeats; drive to operation
    enabled; NMT start."""
    for node in (drive, io):
        node.tpdo.read(from_od=True)
        node.rpdo.read(from_od=True)
    map_pdo(drive.rpdo[1], (0x607A, 0), (0x6040, 0))
    map_pdo(drive.tpdo[1], (0x6041, 0), (0x6064, 0))
    map_pdo(io.rpdo[1], (0x6200, 1), (0x6411, 1))
    map_pdo(io.tpdo[1], (0x6401, 1))
    drive.sdo[0x6060].raw = 8
    drive.sdo[0x6065].raw = window
    for node in (drive, io):
        node.sdo[0x1017].raw = 100
    for control in (0x06, 0x07, 0x0F):
        drive.sdo[0x6040].raw = control
    network.send_message(0x000, bytes((0x01, 0)))


def sync(network: SteppedNetwork, *frames: tuple[int, bytes]) -> list[tuple[int, bytes]]:
    """One tick: ``frames`` (RPDOs), then the SYNC; what the slaves sent back."""
    return network.step([*frames, (SYNC, b"")])
