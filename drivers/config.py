"""Rig configuration: which buses and ports, calibration, timing budgets — validated at load.

Moving from the simulated rig to the bench is a change of this file: ``can.interface`` picks the
python-can backend (``socketcan`` on the bench, ``slcan`` for USB adapters and ``hilctl rig-sim``,
whose links may be ``socket://HOST:PORT`` or ``unix://PATH`` URLs; ``virtual`` in-process) the way
python-can's own ``interface=`` string does. Everything that can be checked before the tissue is on
the rig is checked here: the bus load the DBC implies at the loop rate, the stimulator link budget,
the limits of the pulse train.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator
from pydantic.fields import FieldInfo

from hilctl.drivers.can.budget import MAX_BUS_LOAD, bus_load
from hilctl.drivers.can.codec import default_codecs
from hilctl.drivers.can.slcan_fast import SLCAN_BITRATES
from hilctl.drivers.interfaces import ConfigurationError
from hilctl.drivers.sensor_calibration import EncoderCalibration, LoadCellCalibration
from hilctl.drivers.socket_url import is_socket_url, socket_address
from hilctl.drivers.stimulator.frames import (
    AMPLITUDE_MV_RANGE,
    PULSE_WIDTH_US_RANGE,
    PULSES_PER_TRIGGER_RANGE,
    check_link_budget,
)
from hilctl.input_files import InputFileError, read_input
from hilctl.virtual_env.params import TICK_S, allowed_range
from hilctl.virtual_env.stimulation import StimCode

CAN_INTERFACES = ("socketcan", "slcan", "virtual", "lockstep")
SLCAN_IMPLEMENTATIONS = ("fast", "python-can")
#: A rig file is a few hundred bytes; this bound only keeps a wrong file from being read whole.
MAX_RIG_FILE_BYTES = 1 << 20

_FROZEN = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


class CanConfig(BaseModel):
    model_config = _FROZEN

    interface: str = Field("virtual", description="python-can interface")
    channel: str = Field("hilrig", description="can0 | tty path | socket://HOST:PORT | "
                                                "unix://PATH (slcan) | "
                                               "virtual channel name")
    bitrate: int = Field(1_000_000, gt=0, le=1_000_000, description="classic CAN bit rate")
    slcan_impl: str = Field("fast", description="fast (chunked reads) or python-can's own slcan")

    @field_validator("interface")
    @classmethod
    def _known_interface(cls, value: str) -> str:
        if value not in CAN_INTERFACES:
            raise ValueError(f"can.interface = {value!r}: unknown; choose one of "
                             f"{', '.join(CAN_INTERFACES)}")
        return value

    @field_validator("slcan_impl")
    @classmethod
    def _known_impl(cls, value: str) -> str:
        if value not in SLCAN_IMPLEMENTATIONS:
            raise ValueError(f"can.slcan_impl = {value!r}: unknown; choose one of "
                             f"{', '.join(SLCAN_IMPLEMENTATIONS)}")
        return value

    @model_validator(mode="after")
    def _channel_and_rate(self) -> CanConfig:
        if not self.channel:
            raise ValueError(f"can.channel = {self.channel!r}: required for {self.interface}")
        if is_socket_url(self.channel):
            if self.interface != "slcan":
                raise ValueError(f"can.channel = {self.channel!r}: a socket URL is an SLCAN "
                                 f"link; allowed with can.interface = 'slcan', not "
                                 f"{self.interface!r}")
            _check_socket_url("can.channel", self.channel)
        if self.interface == "slcan" and self.bitrate not in SLCAN_BITRATES:
            raise ValueError(f"can.bitrate = {self.bitrate}: an SLCAN adapter supports "
                             f"{', '.join(map(str, SLCAN_BITRATES))}")
        return self


def _check_socket_url(field: str, url: str) -> None:
    try:
        socket_address(url)
    except ValueError as exc:
        raise ValueError(f"{field} = {url!r}: {exc}") from None


class StimulatorConfig(BaseModel):
    model_config = _FROZEN

    port: str = Field("", description="serial device path, socket://HOST:PORT or "
                                      "unix://PATH; empty only for "
                                      "in-process rigs")
    baudrate: int = Field(115_200, gt=0, le=12_000_000, description="serial baud rate")
    max_pulse_rate_pps: float = Field(120.0, gt=0.0, le=1000.0, description="f_max")
    pulse_width_us: int = Field(200, ge=PULSE_WIDTH_US_RANGE[0], le=PULSE_WIDTH_US_RANGE[1])
    amplitude_mv: int = Field(1000, ge=AMPLITUDE_MV_RANGE[0], le=AMPLITUDE_MV_RANGE[1])
    pulses_per_trigger: int = Field(1, ge=PULSES_PER_TRIGGER_RANGE[0],
                                    le=PULSES_PER_TRIGGER_RANGE[1])

    @model_validator(mode="after")
    def _link_budget(self) -> StimulatorConfig:
        if is_socket_url(self.port):
            _check_socket_url("stimulator.port", self.port)
        check_link_budget(self.baudrate, self.max_pulse_rate_pps)
        train_us = self.pulse_width_us * self.pulses_per_trigger
        if train_us * 1e-6 * self.max_pulse_rate_pps >= 1.0:
            raise ValueError(
                f"stimulator.pulses_per_trigger = {self.pulses_per_trigger}: a {train_us} µs "
                f"train does not fit between pulses at {self.max_pulse_rate_pps:g} pulses/s")
        return self


class TimingConfig(BaseModel):
    """Loop rate and the fault budgets the drivers count against, in ticks."""

    model_config = _FROZEN

    loop_hz: float = Field(1.0 / TICK_S, gt=0.0, le=10_000.0, description="tick rate")
    sample_timeout_ticks: int = Field(10, ge=1, le=10_000, description="no sample → timeout")
    max_lag_ticks: int = Field(3, ge=1, le=255, description="setpoint echo older → late")
    stale_after_samples: int = Field(10, ge=2, le=10_000, description="frozen counts → stale")
    ack_timeout_ticks: int = Field(40, ge=1, le=100_000, description="stimulator reply budget")
    reply_read_ticks: int = Field(8, ge=1, le=1000,
                                  description="read stimulator replies every this many ticks")

    @model_validator(mode="after")
    def _replies_read_in_time(self) -> TimingConfig:
        if self.reply_read_ticks >= self.ack_timeout_ticks:
            raise ValueError(
                f"timing.reply_read_ticks = {self.reply_read_ticks}: must be below "
                f"timing.ack_timeout_ticks = {self.ack_timeout_ticks}, or every reply expires "
                "before it is read")
        return self


class StimulationConfig(BaseModel):
    """How this rig's trials code their stimulation: the code and the preparation's calibration
    (a run id in the data directory's registry, or a calibration.json). The command line's
    ``--stim-code`` and ``--calibration`` take precedence."""

    model_config = _FROZEN

    code: Literal["rate", "recruitment"] | None = Field(  # STIM_CODES
        None, description="hilctl.virtual_env.stimulation.StimCode; default: the loop's")
    calibration: str | None = Field(None, min_length=1, max_length=1000,
                                    description="run id or calibration.json path")


class RigConfig(BaseModel):
    """Everything the drivers need; logged with every trial (calibration included)."""

    model_config = _FROZEN

    can: CanConfig = CanConfig()
    stimulator: StimulatorConfig = StimulatorConfig()
    timing: TimingConfig = TimingConfig()
    load_cell: LoadCellCalibration = LoadCellCalibration()
    encoder: EncoderCalibration = EncoderCalibration()
    stimulation: StimulationConfig = StimulationConfig()
    travel_um: float = Field(3000.0, gt=0.0, le=20_000.0, description="VCM travel, ± from zero")

    @model_validator(mode="after")
    def _bus_budget(self) -> RigConfig:
        load = bus_load(default_codecs().values(), self.timing.loop_hz, self.can.bitrate)
        if load > MAX_BUS_LOAD:
            raise ValueError(
                f"can.bitrate = {self.can.bitrate}: the DBC's frames at timing.loop_hz = "
                f"{self.timing.loop_hz:g} load the bus {load:.0%}; the limit is "
                f"{MAX_BUS_LOAD:.0%} (raise the bit rate or lower the loop rate)")
        return self

    @property
    def bus_load(self) -> float:
        return bus_load(default_codecs().values(), self.timing.loop_hz, self.can.bitrate)


def describe(exc: ValidationError) -> str:
    """One line per problem: field, value, what is allowed."""
    lines = []
    for err in exc.errors():
        field = ".".join(str(p) for p in err["loc"]) or "rig"
        msg = err["msg"].removeprefix("Value error, ")
        if " = " in msg:  # a validator's own message names the field and what is allowed
            lines.append(msg)
            continue
        allowed = _allowed(tuple(str(p) for p in err["loc"]), err["type"])
        lines.append(f"{field} = {err.get('input')!r}: {msg}" + (f"; allowed {allowed}"
                                                                  if allowed else ""))
    return "\n".join(lines)


_TYPE_NAMES = {int: "an integer", float: "a number", str: "a string", bool: "true or false"}
STIM_CODES = tuple(c.value for c in StimCode)
_CHOICES = {("can", "interface"): CAN_INTERFACES, ("can", "slcan_impl"): SLCAN_IMPLEMENTATIONS,
            ("stimulation", "code"): STIM_CODES}


def _optional_of(annotation: Any) -> Any:
    """``X`` of ``X | None`` (a field that may be left out), else the annotation itself."""
    args = [a for a in getattr(annotation, "__args__", ()) if a is not type(None)]
    return args[0] if len(args) == 1 and type(None) in annotation.__args__ else annotation


def _allowed(loc: tuple[str, ...], kind: str) -> str | None:
    """What the field at ``loc`` accepts, for a message that must say it (None: unknown)."""
    model: type[BaseModel] = RigConfig
    for part in loc[:-1]:
        inner = _model_of(model.model_fields.get(part))
        if inner is None:
            return None
        model = inner
    name = loc[-1] if loc else ""
    info = model.model_fields.get(name)
    if kind == "extra_forbidden" or info is None:
        return f"fields: {', '.join(model.model_fields)}"
    table = _model_of(info)
    if table is not None:
        return f"a table [{'.'.join(loc)}] of {', '.join(table.model_fields)}"
    if loc in _CHOICES:
        return f"one of {', '.join(_CHOICES[loc])}"
    kind_name = _TYPE_NAMES.get(_optional_of(info.annotation))
    bounds = allowed_range(model, name)
    if kind_name and bounds:
        return f"{kind_name} in {bounds}"
    return kind_name or bounds


def _model_of(info: FieldInfo | None) -> type[BaseModel] | None:
    kind = info.annotation if info is not None else None
    return kind if isinstance(kind, type) and issubclass(kind, BaseModel) else None


def rig_config(data: dict[str, Any], *, strict: bool = False) -> RigConfig:
    """Validate a mapping; bad input raises ConfigurationError with one line per problem.

    ``strict`` refuses values of the wrong type instead of converting them: TOML values carry
    their type, so ``bitrate = true`` or ``bitrate = "500000"`` in a file is a mistake to report.
    """
    try:
        return RigConfig.model_validate(data, strict=strict)
    except ValidationError as exc:
        raise ConfigurationError(describe(exc)) from None


def load_rig_config(path: Path) -> RigConfig:
    """Load a TOML rig file (tables ``[can]``, ``[stimulator]``, ``[timing]``, ...)."""
    where = f"rig config = {str(path)!r}"
    try:
        raw = read_input(path, "rig config", MAX_RIG_FILE_BYTES)
    except InputFileError as exc:
        raise ConfigurationError(f"{where}: {exc.reason}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigurationError(f"{where}: not UTF-8 text (byte 0x{raw[exc.start]:02x} at "
                                 f"offset {exc.start}); allowed a TOML text file") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigurationError(f"{where}: not TOML ({exc})") from None
    return rig_config(data, strict=True)
