"""An in-process CAN bus for the lock-step rig: frames handed over, not copied.

python-can's ``virtual`` bus stands in for a bus shared by processes and threads: each ``send``
deep-copies the :class:`can.Message` into a locked queue per listener, and each ``recv`` takes
one from a ``queue.Queue``. In lock-step the loop and the emulator take turns in one thread, and
those copies and locks were, after the emulator's interpreted physics, the largest cost of a
lock-step tick. :class:`LockstepBus` is a python-can bus (``can.interface = "lockstep"``) whose
members on one channel hand each other the frame itself, ``(id, data, extended)`` with ``data``
immutable ``bytes``, through a plain deque: nothing to copy, nothing to lock. Like
:class:`~hilctl.drivers.can.slcan_fast.FastSlcanBus` it has a raw hot path (``send_frame``,
``recv_frames``) that the drivers use without building a Message per frame; ``send`` and
``recv`` are python-can's for every other user. The frames are the DBC's, encoded and decoded
by the same codecs as on every other bus.

``HILCTL_LOCKSTEP_BUS=virtual`` puts the lock-step rig back on python-can's ``virtual`` bus
(the benchmark's baseline).
"""

from __future__ import annotations

import os
from collections import deque
from typing import Any

from can import BusABC, CanOperationError, Message

from hilctl.drivers.interfaces import ConfigurationError
from hilctl.drivers.sim.inprocess import InProcessRig

#: One frame on the channel: (id, data, extended).
Frame = tuple[int, bytes, bool]

#: The members' queues of each open channel, by name.
_CHANNELS: dict[str, list[deque[Frame]]] = {}


class LockstepBus(BusABC):
    """A member of an in-process channel: what another member sends is queued for this one.
    Not thread-safe, on purpose: lock-step has one thread."""

    def __init__(self, channel: str, **kwargs: Any) -> None:
        super().__init__(channel=channel, **kwargs)
        self.channel_info = f"lock-step channel {channel}"
        self._channel = channel
        self._queue: deque[Frame] = deque()
        self._members = _CHANNELS.setdefault(channel, [])
        self._members.append(self._queue)
        self._open = True

    # -- the raw hot path --------------------------------------------------------------------------

    def send_frame(self, frame_id: int, data: bytes, extended: bool = False) -> None:
        """Queue one frame for every other member of the channel."""
        if not self._open:
            raise CanOperationError("Cannot operate on a closed bus")
        frame = (frame_id, bytes(data), extended)
        own = self._queue
        for queue in self._members:
            if queue is not own:
                queue.append(frame)

    def recv_frames(self) -> list[Frame]:
        """Every frame queued for this member since the last call; never waits."""
        frames = list(self._queue)
        self._queue.clear()
        return frames

    # -- python-can's interface --------------------------------------------------------------------

    def send(self, msg: Message, timeout: float | None = None) -> None:
        self.send_frame(msg.arbitration_id, bytes(msg.data), msg.is_extended_id)

    def _recv_internal(self, timeout: float | None) -> tuple[Message | None, bool]:
        """The oldest queued frame; None at once when there is none (in lock-step nothing can
        arrive while this member waits: the other members run in the same thread)."""
        if not self._queue:
            return None, False
        frame_id, data, extended = self._queue.popleft()
        return Message(arbitration_id=frame_id, data=data, is_extended_id=extended,
                       channel=self._channel, check=False), False

    def shutdown(self) -> None:
        if self._open:
            self._open = False
            self._members.remove(self._queue)
            if not self._members:
                del _CHANNELS[self._channel]
        super().shutdown()


class LockstepCanPort:
    """The emulator's end of a lock-step channel (:class:`hilctl.drivers.sim.ports.CanPort`)."""

    def __init__(self, channel: str) -> None:
        self.bus = LockstepBus(channel)

    def receive(self) -> list[tuple[int, bytes]]:
        return [(frame_id, data) for frame_id, data, _ in self.bus.recv_frames()]

    def send(self, frames: list[tuple[int, bytes]]) -> None:
        send = self.bus.send_frame
        for frame_id, data in frames:
            send(frame_id, data)

    def close(self) -> None:
        self.bus.shutdown()


class LockstepInProcessRig(InProcessRig):
    """The in-process rig on a :class:`LockstepBus` channel instead of python-can's
    ``virtual``: the same emulator, drivers and frames, handed over without copies."""

    can_interface = "lockstep"
    can_port = LockstepCanPort


#: ``HILCTL_LOCKSTEP_BUS``: which bus carries the lock-step rig's frames.
BUSES: dict[str, type[InProcessRig]] = {"lockstep": LockstepInProcessRig,
                                         "virtual": InProcessRig}


def lockstep_rig_class() -> type[InProcessRig]:
    """The in-process rig of ``HILCTL_LOCKSTEP_BUS`` (default ``lockstep``); a ConfigurationError,
    naming it, on another value."""
    choice = os.environ.get("HILCTL_LOCKSTEP_BUS", "") or "lockstep"
    if choice not in BUSES:
        raise ConfigurationError(f"HILCTL_LOCKSTEP_BUS = {choice!r}: allowed "
                        f"{', '.join(map(repr, BUSES))}")
    return BUSES[choice]
