"""What the loop needs of the hardware and of the recorder: the two seams of the runtime."""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol

if TYPE_CHECKING:
    from hilctl.drivers.rig import RigSample
    from hilctl.virtual_env.tick_record import TickRecord


class Rig(Protocol):
    """The rig behind ``read()``/``write()`` (hilctl.drivers.rig.RigIO provides it)."""

    def configure(self) -> None: ...
    def activate(self) -> None: ...
    def deactivate(self) -> None: ...
    def close(self) -> None: ...
    def read(self) -> RigSample: ...
    def drain(self) -> None: ...
    def write(self, setpoint_um: float, enable: bool, pulse: bool,
              amplitude_mv: int | None = None) -> None: ...

    @property
    def link_error(self) -> str | None:
        """The I/O error that took a link down (reads then flag ``LINK_DOWN``), or None."""

    @property
    def device_error(self) -> str | None:
        """A device's own fault in its words, the link still up (reads then flag ``DEVICE``):
        a CANopen EMCY, a drive leaving *operation enabled*, a lost heartbeat; or None."""


class RecordSink(Protocol):
    """Where a trial's records go (hilctl.recording.ring.TickRing provides it)."""

    @property
    def drops(self) -> int:
        """Records refused since the ring was made (a full ring)."""

    def reader_gone(self) -> str | None:
        """Why the reader of these records is gone (its process exited), or None while it
        reads: asked every tick, after the push."""

    def push_tick(self, values: TickRecord) -> bool: ...
    def push_last_tick(self, values: TickRecord) -> bool: ...
    def push_params(self, change: dict) -> bool: ...
    def push_event(self, event: dict) -> bool: ...
    def push_end(self, summary: dict) -> bool: ...
