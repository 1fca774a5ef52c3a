"""The loop's one handle on the hardware: ``read()`` and ``write()`` once per tick.

:func:`open_rig` builds it from a :class:`~hilctl.drivers.config.RigConfig` — bench (socketcan + a
serial port), simulated rig (``hilctl rig-sim``'s SLCAN and serial links, on ptys or TCP) or
in-process (virtual bus + in-memory serial) — and nothing above this module knows which. ``read``
drains what arrived and returns the newest sample with per-tick fault flags; ``write`` sends the
setpoint and, if asked, a stimulation pulse, and returns without waiting for either.
"""

from __future__ import annotations

import socket
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import serial
from can import CanError

from hilctl.drivers.can.devices import CanRig
from hilctl.drivers.config import RigConfig
from hilctl.drivers.interfaces import ConfigurationError, Fault, LifecycleState
from hilctl.drivers.lifecycle import Lifecycle
from hilctl.drivers.socket_url import connect, is_socket_url
from hilctl.drivers.stimulator.device import SerialStimulator

#: Servo fault bits that count as a drive fault (travel and slew limits are information).
_DRIVE_FAULT_MASK = 0x1


class RigSample(NamedTuple):
    """One tick's reading (a NamedTuple: built every tick, so it must be cheap to make)."""

    tick: int
    force_n: float
    raw_counts: int
    position_um: float
    servo_state: int
    drive_fault_bits: int
    lag_ticks: int
    fresh: bool  # a new load-cell sample arrived since the last read
    faults: Fault


@dataclass(slots=True)
class RigCounters:
    """Totals since configure; the loop logs them and applies its fault policy."""

    sequence_gaps: int = 0
    timeouts: int = 0
    stale_samples: int = 0
    late_samples: int = 0
    crc_errors: int = 0
    nacks: int = 0
    ack_timeouts: int = 0
    link_errors: int = 0


class RigIO(Lifecycle):
    def __init__(self, config: RigConfig, can_rig: CanRig, stimulator: SerialStimulator) -> None:
        self.config = config
        self.can = can_rig
        self.stimulator = stimulator
        self.counters = RigCounters()
        self.tick = 0
        self._timing = config.timing
        self._last_fresh_tick = 0
        self._lc_frames = 0
        self._gaps = 0
        self._crc = 0
        self._nacks = 0
        self._acks = 0
        #: The tick of the first refusal since the stimulator last acked a command, or None.
        self._refused_since: int | None = None
        self._ack_timeouts = 0
        #: The I/O error that took a link down; from then on every read flags LINK_DOWN and
        #: nothing is sent (a port that raised once is gone until the rig is opened again).
        self.link_error: str | None = None
        #: hilctl's own nodes report their faults in their frames' bits, not in words
        self.device_error: str | None = None

    def _on_configure(self) -> None:
        self.can.configure()
        try:
            self.stimulator.configure()
        except Exception:
            self.can.close()
            raise

    def _on_activate(self) -> None:
        self.stimulator.activate()
        self.can.activate()
        self._last_fresh_tick = self.tick
        self._acks, self._refused_since = self.stimulator.acks, None

    def _on_deactivate(self) -> None:
        self._on_each_link(self.can.deactivate, self.stimulator.deactivate)

    def _on_close(self) -> None:
        self._on_each_link(self.can.close, self.stimulator.close)

    def _on_each_link(self, *steps: Callable[[], None]) -> None:
        """Every link's step, even after one failed. An I/O error raises (after the others
        ran) only if it is news: once a link is down, stepping it fails as already reported."""
        news: Exception | None = None
        for step in steps:
            try:
                step()
            except (CanError, OSError) as exc:
                if self.link_error is None:
                    self._link_down(exc)
                    news = exc
        if news is not None:
            raise news

    def _link_down(self, exc: Exception) -> None:
        self.link_error = f"{type(exc).__name__}: {exc}"
        self.counters.link_errors += 1

    def read(self) -> RigSample:
        """Drain both links; the newest sample, with the faults detected this tick."""
        self.tick = tick = self.tick + 1
        can_rig, stim, c, timing = self.can, self.stimulator, self.counters, self._timing
        faults = Fault.NONE
        if self.link_error is None:
            try:
                can_rig.poll()
                stim.poll(tick)
            except (CanError, OSError) as exc:
                self._link_down(exc)
        if self.link_error is not None:
            faults |= Fault.LINK_DOWN
        fresh = can_rig.loadcell_frames != self._lc_frames
        self._lc_frames = can_rig.loadcell_frames
        if fresh:
            self._last_fresh_tick = tick
        elif (self._state is LifecycleState.ACTIVE
              and tick - self._last_fresh_tick > timing.sample_timeout_ticks):
            faults |= Fault.TIMEOUT
            c.timeouts += 1
        if can_rig.sequence_gaps != self._gaps:
            faults |= Fault.SEQUENCE_GAP
            c.sequence_gaps += can_rig.sequence_gaps - self._gaps
            self._gaps = can_rig.sequence_gaps
        if fresh and can_rig.stale:
            faults |= Fault.STALE
            c.stale_samples += 1
        lag = can_rig.lag_ticks
        if fresh and can_rig.status_frames and lag > timing.max_lag_ticks:
            faults |= Fault.LATE
            c.late_samples += 1
        crc = stim.parser.crc_errors
        if crc != self._crc:
            faults |= Fault.CRC
            c.crc_errors, self._crc = c.crc_errors + crc - self._crc, crc
        if stim.acks != self._acks:  # replies read in one batch: the acks count first
            self._acks, self._refused_since = stim.acks, None
        if stim.nacks != self._nacks:
            faults |= Fault.NACK
            c.nacks, self._nacks = c.nacks + stim.nacks - self._nacks, stim.nacks
            if self._refused_since is None:
                self._refused_since = tick
            elif tick - self._refused_since >= timing.stim_refusal_ticks:
                faults |= Fault.REFUSING
        if stim.ack_timeouts != self._ack_timeouts:
            faults |= Fault.STIM_TIMEOUT
            c.ack_timeouts += stim.ack_timeouts - self._ack_timeouts
            self._ack_timeouts = stim.ack_timeouts
        if can_rig.fault_bits & _DRIVE_FAULT_MASK:
            faults |= Fault.DRIVE_FAULT
        counts = can_rig.raw_counts
        return RigSample(tick, can_rig.load_cell_cal.force_n(counts), counts,
                         can_rig.encoder_cal.position_um(can_rig.encoder_counts),
                         can_rig.servo_state, can_rig.fault_bits, lag, fresh, faults)

    def drain(self) -> None:
        """Take in the CAN frames and stimulator replies that have arrived so far, between
        ticks (the loop calls it while it waits for the next deadline): that tick's
        :meth:`read` then finds them parsed and only looks for what came since, so the tick
        spends its time on the newest bytes alone. Never waits; an I/O error takes the link
        down, as in :meth:`read`."""
        if self.link_error is None:
            try:
                self.can.poll()
                self.stimulator.drain()
            except (CanError, OSError) as exc:
                self._link_down(exc)

    def write(self, setpoint_um: float, enable: bool, pulse: bool,
              amplitude_mv: int | None = None) -> None:
        """Setpoint out and, if ``pulse``, one stimulator trigger (at ``amplitude_mv``, or the
        configured amplitude when None); neither waits for a reply. An I/O error takes the link
        down (the next ``read`` flags it) instead of raising."""
        if self.link_error is not None:
            return
        try:
            self.can.write_setpoint(setpoint_um, enable)
            if pulse:
                self.stimulator.trigger(amplitude_mv)
        except (CanError, OSError) as exc:
            self._link_down(exc)


def open_rig(config: RigConfig, stimulator_port: Any = None,
             pump: Callable[[], None] | None = None) -> RigIO:
    """Build (unconfigured) the rig the configuration names: hilctl's own frames, or CANopen
    devices (``[rig] kind = "canopen"``, which has no serial stimulator).

    ``stimulator_port`` replaces opening ``config.stimulator.port`` (in-process rigs pass their
    in-memory end); ``pump`` steps an in-process rig while a lifecycle call waits for a reply.
    """
    if config.rig.kind == "canopen":
        # imported here: it builds on this module's RigIO and RigSample
        from hilctl.drivers.canopen.rig import CanopenRig

        return CanopenRig(config, pump)
    if stimulator_port is None:
        stimulator_port = open_serial(config.stimulator.port, config.stimulator.baudrate)
    timing = config.timing
    stim = SerialStimulator(stimulator_port, config.stimulator, timing.ack_timeout_ticks,
                            timing.reply_read_ticks, pump)
    return RigIO(config, CanRig(config), stim)


def open_serial(port: str, baudrate: int, connect_timeout_s: float = 5.0
                ) -> serial.Serial | socket.socket:
    """A non-blocking port (read and write timeouts 0: the tick never waits): a pyserial port
    on a device path, a connected socket for a ``socket://HOST:PORT`` or ``unix://PATH`` URL
    (the stimulator driver uses only its descriptor, so the socket itself is the port)."""
    if not port:
        raise ConfigurationError("stimulator.port = '': required (a serial device path, "
                                 "socket://HOST:PORT or unix://PATH)")
    if is_socket_url(port):
        try:
            return connect(port, connect_timeout_s)
        except (OSError, ValueError) as exc:
            reason = getattr(exc, "strerror", None) or exc
            raise ConfigurationError(f"stimulator.port = {port!r}: {reason}") from None
    if not Path(port).exists():
        raise ConfigurationError(f"stimulator.port = {port!r}: no such device")
    try:
        return serial.Serial(port, baudrate=baudrate, timeout=0, write_timeout=0)
    except serial.SerialException as exc:
        raise ConfigurationError(f"stimulator.port = {port!r}: {exc}") from None
