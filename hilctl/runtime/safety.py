"""Safety limits and the fault reasons that stop stimulation and hold the VCM
(docs/design/architecture.md, Safety).

The tissue is irreplaceable, so every check runs every tick, on the sample before ``update()``
and on the command after it; the first failing check names the fault. Limits are configuration,
validated when they are loaded or changed live.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from enum import IntFlag, StrEnum
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from hilctl.drivers.interfaces import Fault, describe_faults, fault_names
from hilctl.runtime.hop_trend import trend_words


class FaultReason(IntFlag):
    """Loop-level fault bits; logged in ``fault_bits`` beside the drivers' own (bits 8–15 and
    24–31; the drivers have 0–7 and 16–23)."""

    NONE = 0
    SENSOR = 1 << 8  # a fatal driver fault: timeout, stuck sensor, drive fault
    OVER_RANGE = 1 << 9
    VCM_RANGE = 1 << 10
    VCM_SLEW = 1 << 11
    NON_FINITE = 1 << 12
    ESTOP = 1 << 13
    OVERRUNS = 1 << 14
    RECORDER = 1 << 15  # the recorder fell behind: the trial stops rather than lose a tick
    STIMULATOR = 1 << 24  # it refused every pulse (bits 16–23 are the drivers' too)


def fault_name(reason: FaultReason) -> str:
    """The name a fault goes by in summaries, events and ``--json``: its first bit's, lower
    case (``vcm_range``)."""
    names = [name.lower() for name, r in FaultReason.__members__.items() if r and r & reason]
    return names[0] if names else "unknown"


#: What a ``recorder`` fault says, for the operator who reads it in the trial's events.
RECORDER_FAULT_DETAIL = "the recorder fell behind (tick ring full): stopped rather than lose a tick"

#: What each reason means, by its name in a fault's ``reason``.
REASON_WORDS: dict[str, str] = {
    "sensor": "a driver fault",
    "over_range": "the load cell read beyond ±force_max_n",
    "vcm_range": "the VCM command went beyond ±travel_um of its zero",
    "vcm_slew": "the VCM command moved faster than slew_m_per_s",
    "non_finite": "a force, command or state was not finite",
    "estop": "the operator's e-stop",
    "overruns": "missed deadlines beyond the overrun policy",
    "recorder": "the recorder could not keep every tick",
    "stimulator": "the stimulator stopped delivering pulses",
    "rig_start": "the rig failed as the trial began",
}
#: Reasons a preparation's failing force can cause: the leg sinks until a limit trips.
LIMIT_REASONS = (FaultReason.OVER_RANGE | FaultReason.VCM_RANGE | FaultReason.VCM_SLEW
                 | FaultReason.NON_FINITE)


def fault_text(fault: Mapping[str, Any]) -> str:
    """A fault object in words, from its fields: the reason, the driver flags by name
    (:class:`~hilctl.drivers.interfaces.Fault`), the preparation's fatigue with its trend, and
    the detail. Files written before faults carried words read the same."""
    reason = str(fault.get("reason", "unknown"))
    words = [f"{reason}: {REASON_WORDS.get(reason, 'a fault')}"]
    bits = fault.get("driver_faults")
    if isinstance(bits, int) and bits and reason in ("sensor", "stimulator"):
        words.append(describe_faults(bits))
    if isinstance(fatigue := fault.get("fatigue"), Mapping):
        words.insert(0, f"the preparation fatigued: {trend_words(fatigue)}; the leg sank "
                        f"until a limit tripped")
    if fault.get("detail"):
        words.append(str(fault["detail"]))
    if fault.get("file"):  # a recorder fault: what the file holds, and what rebuilds it
        words.append(str(fault["file"]))
    if fault.get("recover"):
        words.append(f"rebuild its index with '{fault['recover']}'")
    return "; ".join(words)


#: :data:`LIMIT_REASONS` as a fault's ``reason`` names them.
LIMIT_REASON_NAMES = frozenset(name.lower() for name, r in FaultReason.__members__.items()
                               if r and r & LIMIT_REASONS)


def with_fault_words(fault: Mapping[str, Any]) -> dict[str, Any]:
    """``fault`` with its driver flags' names (``driver_fault_names``) and its words
    (``text``): what the summary, the status and the file's fault event carry."""
    bits = fault.get("driver_faults")
    names = fault_names(bits) if isinstance(bits, int) else []
    return {**fault, "driver_fault_names": names, "text": fault_text(fault)}


def without_words(fault: Mapping[str, Any]) -> dict[str, Any]:
    """``fault`` without what :func:`with_fault_words` adds: its fields alone, for a ring slot."""
    return {k: v for k, v in fault.items() if k not in ("driver_fault_names", "text")}


#: Driver faults that stop a trial; the others (CRC, nack, sequence gap, late) are counted.
#: The drivers debounce timeouts and stuck sensors themselves; a drive fault (the drive holding
#: after missing setpoints) stops the trial once it persists for ``drive_fault_ticks``.
FATAL_DRIVER_FAULTS = (Fault.TIMEOUT | Fault.STALE | Fault.LINK_DOWN | Fault.REFUSING
                       | Fault.DEVICE)
#: The same masks as plain ints for the tick: an IntFlag's own ``&`` builds a new member, which
#: costs microseconds on every tick.
_FATAL_BITS = int(FATAL_DRIVER_FAULTS)
_STIMULATOR_BITS = int(Fault.REFUSING)
_DRIVE_FAULT_BIT = int(Fault.DRIVE_FAULT)


class OverrunMode(StrEnum):
    HALT = "halt"  # the first overrun is a fault
    ALLOW = "allow"  # up to ``allowed_overruns`` per ``window_ticks``, then a fault
    SKIP = "skip"  # re-phase and go on; overruns are only counted


class SafetyLimits(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    travel_um: float = Field(3000.0, gt=0.0, le=20_000.0, description="VCM command, ± from zero")
    slew_m_per_s: float = Field(0.5, gt=0.0, le=10.0, description="VCM command rate limit")
    force_max_n: float = Field(4.5, gt=0.0, le=1000.0, description="load-cell over-range")
    overrun_mode: OverrunMode = OverrunMode.ALLOW
    allowed_overruns: int = Field(100, ge=0, le=1_000_000, description="per window (allow)")
    window_ticks: int = Field(2000, ge=1, le=10_000_000, description="overrun window")
    drive_fault_ticks: int = Field(10, ge=1, le=10_000, description="drive fault persistence")


class SafetyMonitor:
    """Applies :class:`SafetyLimits` to each tick's sample and command."""

    __slots__ = ("drive_fault_run", "force_max_n", "limits", "max_step_um", "overrun_ticks",
                 "travel_um")

    def __init__(self, limits: SafetyLimits, dt_s: float) -> None:
        self.limits = limits
        self.travel_um = limits.travel_um
        self.max_step_um = limits.slew_m_per_s * dt_s * 1e6
        self.force_max_n = limits.force_max_n
        self.overrun_ticks: list[int] = []
        self.drive_fault_run = 0

    def check_sample(self, force_n: float, driver_faults: int) -> FaultReason:
        bits = int(driver_faults)
        if bits & _FATAL_BITS:
            return (FaultReason.STIMULATOR if (bits & _FATAL_BITS) == _STIMULATOR_BITS
                    else FaultReason.SENSOR)
        if bits & _DRIVE_FAULT_BIT:
            self.drive_fault_run += 1
            if self.drive_fault_run >= self.limits.drive_fault_ticks:
                return FaultReason.SENSOR
        else:
            self.drive_fault_run = 0
        if not math.isfinite(force_n):
            return FaultReason.NON_FINITE
        if abs(force_n) > self.force_max_n:
            return FaultReason.OVER_RANGE
        return FaultReason.NONE

    def check_command(self, setpoint_um: float, last_setpoint_um: float, y_m: float
                      ) -> FaultReason:
        if not (math.isfinite(setpoint_um) and math.isfinite(y_m)):
            return FaultReason.NON_FINITE
        if abs(setpoint_um) > self.travel_um:
            return FaultReason.VCM_RANGE
        if abs(setpoint_um - last_setpoint_um) > self.max_step_um:
            return FaultReason.VCM_SLEW
        return FaultReason.NONE

    def on_overrun(self, tick: int) -> FaultReason:
        """Count an overrun at ``tick``; a fault when the policy says enough."""
        mode = self.limits.overrun_mode
        if mode == OverrunMode.HALT:
            return FaultReason.OVERRUNS
        if mode == OverrunMode.SKIP:
            return FaultReason.NONE
        window = self.overrun_ticks
        window.append(tick)
        while window and window[0] <= tick - self.limits.window_ticks:
            window.pop(0)
        return FaultReason.OVERRUNS if len(window) > self.limits.allowed_overruns else (
            FaultReason.NONE)
