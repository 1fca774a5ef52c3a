"""The rig's CAN node as seen by the controller: VCM drive, encoder and load cell on one bus.

One node carries the three devices, so one object implements the three Protocols
(:class:`~hilctl.drivers.interfaces.PositionActuator`,
:class:`~hilctl.drivers.interfaces.PositionSensor`,
:class:`~hilctl.drivers.interfaces.ForceSensor`) and shares one lifecycle. :meth:`CanRig.poll`
drains every frame that arrived (newest sample wins) and counts sequence gaps, frozen load-cell
counts and the round-trip lag given by the drive's echo of our setpoint sequence.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Protocol, runtime_checkable

import can

from hilctl.drivers.can.codec import FrameData, default_codecs
from hilctl.drivers.can.slcan_fast import FastSlcanBus
from hilctl.drivers.config import CanConfig, RigConfig
from hilctl.drivers.interfaces import ConfigurationError, LifecycleError, LifecycleState
from hilctl.drivers.lifecycle import Lifecycle
from hilctl.drivers.sensor_calibration import EncoderCalibration, LoadCellCalibration
from hilctl.drivers.socket_url import is_socket_url


@runtime_checkable
class RawFrameBus(Protocol):
    """A bus with a hot path of plain frames beside python-can's Messages: FastSlcanBus (one
    syscall for everything the adapter sent), the lock-step rig's LockstepBus (no copies)."""

    def send_frame(self, frame_id: int, data: bytes) -> None: ...
    def recv_frames(self) -> Sequence[Frame]: ...


def open_bus(config: CanConfig) -> can.BusABC:
    """The python-can bus the configuration names; a missing device is a ConfigurationError."""
    if config.interface == "slcan" and not (is_socket_url(config.channel)
                                            or Path(config.channel).exists()):
        raise ConfigurationError(f"can.channel = {config.channel!r}: no such device "
                                 "(is the adapter plugged in / rig-sim running?)")
    try:
        if config.interface == "slcan" and config.slcan_impl == "fast":
            return FastSlcanBus(channel=config.channel, bitrate=config.bitrate)
        if config.interface == "slcan":
            return can.Bus(interface="slcan", channel=config.channel, bitrate=config.bitrate,
                           sleep_after_open=0.0)
        if config.interface == "socketcan":
            return can.Bus(interface="socketcan", channel=config.channel)
        if config.interface == "lockstep":  # the lock-step rig's in-process channel
            from hilctl.drivers.sim.lockstep_bus import LockstepBus

            return LockstepBus(channel=config.channel)
        return can.Bus(interface="virtual", channel=config.channel)
    except (can.CanError, OSError, ValueError) as exc:
        raise ConfigurationError(f"can.channel = {config.channel!r} "
                                 f"(interface {config.interface}): {exc}") from None


#: One received frame: (id, data, extended).
Frame = tuple[int, FrameData, bool]


def _send_message(bus: can.BusABC, frame_id: int, data: bytes) -> None:
    bus.send(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False, check=False))


def _recv_messages(bus: can.BusABC) -> list[Frame]:
    frames: list[Frame] = []
    recv = bus.recv
    while (msg := recv(0.0)) is not None:
        frames.append((msg.arbitration_id, msg.data, msg.is_extended_id))
    return frames


class CanRig(Lifecycle):
    """VCM drive + encoder + load cell over the DBC's frames."""

    def __init__(self, config: RigConfig) -> None:
        codecs = default_codecs()
        self._can_config = config.can
        self.load_cell_cal: LoadCellCalibration = config.load_cell
        self.encoder_cal: EncoderCalibration = config.encoder
        self._travel_um = config.travel_um
        self._stale_after = config.timing.stale_after_samples
        sp, st, lc = codecs["VCM_Setpoint"], codecs["VCM_Status"], codecs["LoadCell_Sample"]
        self._sp_id, self._sp_encode = sp.frame_id, sp.encode
        self._st_id, self._st_decode = st.frame_id, st.decode
        self._lc_id, self._lc_decode = lc.frame_id, lc.decode
        self._lengths = {st.frame_id: st.length, lc.frame_id: lc.length}
        self.bus: can.BusABC | None = None
        self.setpoint_seq = 0
        # newest values
        self.raw_counts = 0
        self.loadcell_status = 0
        self.encoder_counts = 0
        self.servo_state = 0
        self.fault_bits = 0
        self.setpoint_echo = 0
        # freshness: incremented per frame, compared by the caller across ticks
        self.loadcell_frames = 0
        self.status_frames = 0
        # error counters
        self.sequence_gaps = 0  # frames lost, summed over both streams
        self.stale_run = 0  # consecutive identical load-cell counts
        self.unknown_frames = 0
        self._lc_seq: int | None = None
        self._st_seq: int | None = None

    # -- lifecycle ---------------------------------------------------------------------------------

    def _on_configure(self) -> None:
        self.bus = bus = open_bus(self._can_config)
        self._send_frame: Callable[[int, bytes], None]
        self._recv_frames: Callable[[], Sequence[Frame]]
        if isinstance(bus, RawFrameBus):  # its raw hot path: no Message objects
            self._send_frame, self._recv_frames = bus.send_frame, bus.recv_frames
        else:
            self._send_frame = functools.partial(_send_message, bus)
            self._recv_frames = functools.partial(_recv_messages, bus)

    def _on_deactivate(self) -> None:
        self.write_setpoint(self.encoder_cal.position_um(self.encoder_counts), enable=False)

    def _on_close(self) -> None:
        if self.bus is not None:
            self.bus.shutdown()

    # -- the three Protocols -----------------------------------------------------------------------

    def read_force(self) -> tuple[float, int, bool]:
        counts = self.raw_counts
        return self.load_cell_cal.force_n(counts), counts, self.loadcell_frames > 0

    def read_position(self) -> tuple[float, bool]:
        return self.encoder_cal.position_um(self.encoder_counts), self.status_frames > 0

    def tare(self) -> LoadCellCalibration:
        """Make the newest load-cell reading zero force; returns the calibration to log."""
        self.load_cell_cal = self.load_cell_cal.tared(self.raw_counts)
        return self.load_cell_cal

    def drive_status(self) -> tuple[int, int]:
        return self.servo_state, self.fault_bits

    def write_setpoint(self, position_um: float, enable: bool) -> None:
        """Send one setpoint (clamped to the travel); enabling needs the ACTIVE state."""
        if enable and self._state is not LifecycleState.ACTIVE:
            raise LifecycleError(f"CanRig.write_setpoint(enable=True) in state {self._state.value}")
        travel = self._travel_um
        position_um = travel if position_um > travel else max(position_um, -travel)
        self.setpoint_seq = seq = (self.setpoint_seq + 1) & 0xFF
        data = self._sp_encode(round(position_um / self.encoder_cal.um_per_count), int(enable), seq)
        self._send_frame(self._sp_id, data)

    # -- tick path ---------------------------------------------------------------------------------

    def poll(self) -> None:
        """Drain every frame that has arrived; never waits."""
        for frame_id, data, extended in self._recv_frames():
            if extended or len(data) != self._lengths.get(frame_id):
                self.unknown_frames += 1  # not ours, or not the DBC's length
            elif frame_id == self._lc_id:
                counts, status, seq = self._lc_decode(data)
                if self._lc_seq is not None:
                    self.sequence_gaps += (seq - self._lc_seq - 1) & 0xFF
                self._lc_seq = seq
                self.stale_run = self.stale_run + 1 if counts == self.raw_counts else 0
                self.raw_counts, self.loadcell_status = counts, status
                self.loadcell_frames += 1
            elif frame_id == self._st_id:
                pos, state, faults, seq, echo = self._st_decode(data)
                if self._st_seq is not None:
                    self.sequence_gaps += (seq - self._st_seq - 1) & 0xFF
                self._st_seq = seq
                self.encoder_counts, self.servo_state, self.fault_bits = pos, state, faults
                self.setpoint_echo = echo
                self.status_frames += 1

    @property
    def stale(self) -> bool:
        """The load cell repeated its counts too often: a live bridge always shows noise LSBs."""
        return self.stale_run >= self._stale_after - 1

    @property
    def lag_ticks(self) -> int:
        """Setpoints sent since the one the drive last echoed."""
        return (self.setpoint_seq - self.setpoint_echo) & 0xFF
