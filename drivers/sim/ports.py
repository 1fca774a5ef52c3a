"""The emulator's transports, and the one function that runs a rig tick over them.

In-process: a python-can ``virtual`` bus and an in-memory serial end. Subprocess: the SLCAN
adapter and the stimulator on pseudo-terminals or TCP links. :class:`RigRunner` is shared by
both, so the in-process tests exercise exactly the code ``hilctl rig-sim`` runs.
"""

from __future__ import annotations

from typing import Generic, Protocol, TypeVar

import can

from hilctl.drivers.sim.frame_link import FrameLink
from hilctl.drivers.sim.memory_serial import MemorySerial
from hilctl.drivers.sim.slcan_adapter import SlcanAdapter


class Emulator(Protocol):
    """A rig emulator of either protocol (:data:`hilctl.drivers.sim.emulator.PROTOCOLS`)."""

    ticks: int

    def step(self, can_in: list[tuple[int, bytes]], stim_in: bytes
             ) -> tuple[list[tuple[int, bytes]], bytes]: ...


class CanPort(Protocol):
    def receive(self) -> list[tuple[int, bytes]]: ...
    def send(self, frames: list[tuple[int, bytes]]) -> None: ...
    def close(self) -> None: ...


class BytePort(Protocol):
    def read(self) -> bytes: ...
    def write(self, data: bytes) -> None: ...
    def close(self) -> None: ...


class VirtualCanPort:
    def __init__(self, channel: str) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel)

    def receive(self) -> list[tuple[int, bytes]]:
        out, recv = [], self.bus.recv
        while (msg := recv(0.0)) is not None:
            out.append((msg.arbitration_id, bytes(msg.data)))
        return out

    def send(self, frames: list[tuple[int, bytes]]) -> None:
        for frame_id, data in frames:
            self.bus.send(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False))

    def close(self) -> None:
        self.bus.shutdown()


class SlcanPort:
    """The SLCAN adapter on a frame link (a pty or a TCP link)."""

    def __init__(self, link: FrameLink) -> None:
        self.link = link
        self.adapter = SlcanAdapter()

    def receive(self) -> list[tuple[int, bytes]]:
        data = self.link.read()
        if not data:
            return []
        frames, replies = self.adapter.receive(data)
        self.link.write(replies)
        return frames

    def send(self, frames: list[tuple[int, bytes]]) -> None:
        """Each frame its own write: a full link drops whole frames, never part of a line."""
        encode, write = self.adapter.encode, self.link.write
        for frame_id, data in frames:
            write(encode(frame_id, data))

    def close(self) -> None:
        self.link.close()


class MemoryBytePort:
    def __init__(self, end: MemorySerial) -> None:
        self.end = end

    def read(self) -> bytes:
        return self.end.read(65536)

    def write(self, data: bytes) -> None:
        if data:
            self.end.write(data)

    def close(self) -> None:
        self.end.close()


E = TypeVar("E", bound=Emulator)


class RigRunner(Generic[E]):
    """One rig tick: inputs from the ports into the emulator, its outputs back out. A CANopen
    rig has no stimulator link (``stim_port`` None): its stimulator is on the CAN bus."""

    def __init__(self, emulator: E, can_port: CanPort, stim_port: BytePort | None) -> None:
        self.emulator = emulator
        self.can_port = can_port
        self.stim_port = stim_port

    def tick(self) -> None:
        stim = self.stim_port
        frames, stim_out = self.emulator.step(self.can_port.receive(),
                                              b"" if stim is None else stim.read())
        self.can_port.send(frames)
        if stim is not None:
            stim.write(stim_out)

    def close(self) -> None:
        self.can_port.close()
        if self.stim_port is not None:
            self.stim_port.close()
