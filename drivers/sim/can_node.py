"""The rig's CAN node: the VCM drive with its encoder, and the load-cell amplifier.

It behaves like the bench hardware the DBC describes. It stays silent until a ``VCM_Setpoint`` with
enable arrives, then streams ``VCM_Status`` and ``LoadCell_Sample`` every node tick on its own
clock. With no setpoint for ``SETPOINT_TIMEOUT_S`` the servo holds its position and reports the
setpoint-timeout fault bit, and keeps streaming, as a drive must when its master goes quiet.
"""

from __future__ import annotations

from enum import IntEnum, IntFlag

from hilctl.drivers.can.codec import MessageCodec, default_codecs
from hilctl.drivers.sim.plant import Plant

SETPOINT_TIMEOUT_S = 0.050


class ServoState(IntEnum):
    DISABLED = 0
    TRACKING = 1
    HOLDING = 2


class DriveFault(IntFlag):
    NONE = 0
    SETPOINT_TIMEOUT = 1
    TRAVEL_LIMIT = 2
    SLEW_LIMIT = 4


_SLEW_LIMIT = int(DriveFault.SLEW_LIMIT)


class LoadCellStatus(IntFlag):
    NONE = 0
    OVERRANGE = 1


class RigCanNode:
    """Frames in, frames out, over a plant; time is the rig's own clock in seconds."""

    def __init__(self, plant: Plant, codecs: dict[str, MessageCodec] | None = None) -> None:
        codecs = codecs or default_codecs()
        self.plant = plant
        self._setpoint = codecs["VCM_Setpoint"]
        self._status = codecs["VCM_Status"]
        self._loadcell = codecs["LoadCell_Sample"]
        self.setpoint_id = self._setpoint.frame_id
        self.streaming = False
        self.stream_start_s: float | None = None
        self.stuck_after_s: float | None = None
        self._last_setpoint_s = 0.0
        self._echo = 0
        self._status_seq = 0
        self._loadcell_seq = 0
        self._faults = DriveFault.NONE
        self._state = ServoState.DISABLED
        self._stuck_counts: int | None = None

    @property
    def driven(self) -> bool:
        """A master is sending enabled setpoints (none missed for the setpoint timeout)."""
        return self._state is ServoState.TRACKING

    def receive(self, frame_id: int, data: bytes, now_s: float) -> None:
        if frame_id != self.setpoint_id or len(data) != self._setpoint.length:
            return  # not addressed to this node
        position_um, enable, seq = self._setpoint.decode(data)
        travel_um = self.plant.config.travel_m * 1e6
        clamped = max(-travel_um, min(travel_um, float(position_um)))
        self._faults = DriveFault.TRAVEL_LIMIT if clamped != position_um else DriveFault.NONE
        self.plant.command(clamped * 1e-6, bool(enable))
        self._state = ServoState.TRACKING if enable else ServoState.DISABLED
        self._echo = seq
        self._last_setpoint_s = now_s
        if enable and not self.streaming:
            self.streaming, self.stream_start_s = True, now_s

    def tick(self, now_s: float) -> list[tuple[int, bytes]]:
        """The node's frames for this tick (after the plant has advanced to ``now_s``)."""
        if not self.streaming:
            return []
        plant = self.plant
        quiet_s = now_s - self._last_setpoint_s
        if self._state is ServoState.TRACKING and quiet_s > SETPOINT_TIMEOUT_S:
            plant.command(plant.position_m, True)
            self._state = ServoState.HOLDING
            self._faults |= DriveFault.SETPOINT_TIMEOUT
        # plain ints: an IntFlag's | and the codec's & would each build a member, every tick
        faults = int(self._faults) | (_SLEW_LIMIT if plant.slew_limited else 0)
        counts, over = plant.loadcell_counts()
        start_s = self.stream_start_s  # set once streaming
        if self.stuck_after_s is not None and start_s is not None and \
                now_s - start_s >= self.stuck_after_s:
            if self._stuck_counts is None:
                self._stuck_counts = counts
            counts = self._stuck_counts
        self._status_seq = (self._status_seq + 1) & 0xFF
        self._loadcell_seq = (self._loadcell_seq + 1) & 0xFF
        return [
            (self._status.frame_id, self._status.encode(
                plant.encoder_counts(), self._state, faults, self._status_seq, self._echo)),
            (self._loadcell.frame_id, self._loadcell.encode(
                counts, LoadCellStatus.OVERRANGE if over else 0, self._loadcell_seq)),
        ]
