"""Device interfaces of the rig: lifecycle, typed errors and one Protocol per device kind.

The loop talks to hardware only through these, so a lab moves from the simulated rig to its bench
by configuration. The lifecycle follows ros2_control: a device is built unconfigured, ``configure``
opens and checks it (sensors readable, outputs safe), ``activate`` makes outputs live,
``deactivate`` makes them safe again without closing, ``close`` releases it for good.

Faults on the wire are *counted* in the tick (an exception per dropped frame would cost the tick
more than the fault); each kind has a named error class so the loop can report and raise them by
name once its policy says a count matters.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum, IntFlag
from typing import Protocol, runtime_checkable


class LifecycleState(Enum):
    UNCONFIGURED = "unconfigured"
    INACTIVE = "inactive"
    ACTIVE = "active"
    FINALIZED = "finalized"


class DriverError(Exception):
    """Base of every error a device driver raises."""


class ConfigurationError(DriverError, ValueError):
    """Bad rig configuration; the message names the field, the value and what is allowed."""


class LifecycleError(DriverError):
    """A call that the device's lifecycle state does not allow."""


class SensorTimeout(DriverError):
    """No fresh sample for longer than the configured number of ticks."""


class CrcError(DriverError):
    """Frames failed their checksum (stimulator link)."""


class SequenceGap(DriverError):
    """Sequence counters skipped: frames were lost."""


class StaleSample(DriverError):
    """A sample is too old (round-trip lag) or frozen (a stuck sensor)."""


class StimulatorNack(DriverError):
    """The stimulator refused a command; carries the reason code."""


class StimulatorTimeout(DriverError):
    """A stimulator command was not answered in time."""


class LinkDown(DriverError):
    """A link raised an I/O error: adapter unplugged, port gone, transmit buffer full."""


class Fault(IntFlag):
    """Per-sample fault flags raised by the drivers; each maps to one error class."""

    NONE = 0
    TIMEOUT = 1  # SensorTimeout
    SEQUENCE_GAP = 2  # SequenceGap
    STALE = 4  # StaleSample: frozen sensor
    LATE = 8  # StaleSample: round-trip lag above budget
    CRC = 16  # CrcError
    NACK = 32  # StimulatorNack
    STIM_TIMEOUT = 64  # StimulatorTimeout
    DRIVE_FAULT = 128  # the VCM drive reports fault bits
    LINK_DOWN = 1 << 16  # LinkDown (above the loop's own bits 8–15 of a logged fault_bits)
    REFUSING = 1 << 17  # StimulatorNack: every pulse refused for timing.stim_refusal_ticks
    DEVICE = 1 << 18  # a device reported its own fault (a CANopen EMCY, drive state, heartbeat)


FAULT_ERRORS: dict[Fault, type[DriverError]] = {
    Fault.TIMEOUT: SensorTimeout,
    Fault.SEQUENCE_GAP: SequenceGap,
    Fault.STALE: StaleSample,
    Fault.LATE: StaleSample,
    Fault.CRC: CrcError,
    Fault.NACK: StimulatorNack,
    Fault.STIM_TIMEOUT: StimulatorTimeout,
    Fault.DRIVE_FAULT: DriverError,
    Fault.LINK_DOWN: LinkDown,
    Fault.DEVICE: DriverError,
    Fault.REFUSING: StimulatorNack,
}

#: What each flag means, in the words a fault's ``detail`` gives the operator.
FAULT_WORDS: dict[Fault, str] = {
    Fault.TIMEOUT: "no fresh load-cell sample for longer than timing.sample_timeout_ticks",
    Fault.SEQUENCE_GAP: "CAN frames were lost: a sequence counter skipped",
    Fault.STALE: "the load cell's counts froze: a stuck sensor",
    Fault.LATE: "the sample's round trip took longer than timing.max_lag_ticks",
    Fault.CRC: "stimulator frames failed their CRC",
    Fault.NACK: "the stimulator refused a command",
    Fault.STIM_TIMEOUT: "a stimulator command was not answered in time",
    Fault.DRIVE_FAULT: "the VCM drive reports a fault: it holds after missing setpoints",
    Fault.LINK_DOWN: "a link raised an I/O error: adapter unplugged, port gone",
    Fault.REFUSING: "the stimulator refused every pulse for timing.stim_refusal_ticks",
    Fault.DEVICE: "a device reported a fault of its own; the link is up",
}


def fault_names(bits: int) -> list[str]:
    """The names of the driver flags set in ``bits`` (a sample's faults, a fault's
    ``driver_faults`` or a logged ``fault_bits``, whose loop bits are ignored), lowest first."""
    return [name for name, flag in Fault.__members__.items() if flag and bits & flag]


def describe_faults(bits: int) -> str:
    """The driver flags set in ``bits`` in words: 'TIMEOUT (no fresh load-cell sample ...)'."""
    return "; ".join(f"{name} ({FAULT_WORDS[Fault[name]]})" for name in fault_names(bits))


def error_for(faults: Fault) -> DriverError | None:
    """The typed error for the first fault flag set, or None."""
    for name, flag in Fault.__members__.items():  # by name: a Flag's own .name may be None
        if faults & flag and flag in FAULT_ERRORS:
            return FAULT_ERRORS[flag](f"{name.lower()} ({faults!r})")
    return None


@dataclass(frozen=True, slots=True)
class PulseTrain:
    """What one trigger delivers: ``pulses_per_trigger`` pulses of ``pulse_width_us`` at
    ``amplitude_mv``."""

    pulse_width_us: int = 200
    amplitude_mv: int = 1000
    pulses_per_trigger: int = 1


@runtime_checkable
class Device(Protocol):
    @property
    def state(self) -> LifecycleState: ...
    def configure(self) -> None: ...
    def activate(self) -> None: ...
    def deactivate(self) -> None: ...
    def close(self) -> None: ...


@runtime_checkable
class ForceSensor(Device, Protocol):
    """Load cell: newest raw counts and their calibrated force."""

    def read_force(self) -> tuple[float, int, bool]:
        """(force_n, raw_counts, fresh) of the newest sample; fresh is False if none arrived."""
        ...


@runtime_checkable
class PositionSensor(Device, Protocol):
    """Encoder: newest position relative to the calibrated zero."""

    def read_position(self) -> tuple[float, bool]:
        """(position_um, fresh)."""
        ...


@runtime_checkable
class PositionActuator(Device, Protocol):
    """VCM drive: a position setpoint each tick, enable, and the drive's own status."""

    def write_setpoint(self, position_um: float, enable: bool) -> None: ...
    def drive_status(self) -> tuple[int, int]:
        """(servo_state, fault_bits) of the newest status frame."""
        ...


@runtime_checkable
class Stimulator(Device, Protocol):
    """Nerve stimulator: configure a train, trigger it (write and go), stop, poll status."""

    def configure_train(self, train: PulseTrain) -> None: ...
    def trigger(self, amplitude_mv: int | None = None) -> None:
        """One train now: at ``amplitude_mv``, or at the configured amplitude when None."""
        ...
    def stop(self) -> None: ...
    def request_status(self) -> None: ...
