"""The ``[canopen]`` tables of a rig file of ``kind = "canopen"``: nodes, signals, supervision.

Each signal names a node, an object (``"0xIIII:SS"``) and the scale that turns its counts into
SI units, so that a vendor's drive or I/O module with other object indices is a change of these
tables alone. Whether the objects exist, fit their PDOs and the bus is checked against the EDS
files when the file is loaded (:mod:`hilctl.drivers.canopen.plan`).
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from hilctl.drivers.canopen.objects import parse_address
from hilctl.drivers.sensor_calibration import LoadCellCalibration

_FROZEN = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


class NodeConfig(BaseModel):
    model_config = _FROZEN

    node_id: int = Field(ge=1, le=127, description="CANopen node id")
    eds: str = Field(min_length=1, max_length=1000,
                     description="EDS file, relative to the rig file")


class Signal(BaseModel):
    """One object of one node."""

    model_config = _FROZEN

    node: str = Field(min_length=1, max_length=64, description="a [canopen.nodes.NAME]")
    object: str = Field(min_length=1, max_length=16, description="'0xIIII:SS'")

    @field_validator("object")
    @classmethod
    def _address(cls, value: str) -> str:
        parse_address(value)
        return value


class PositionSignal(Signal):
    """position_m = (counts − zero_counts) · m_per_count."""

    m_per_count: float = Field(gt=0.0, le=1.0, description="metres per count")
    zero_counts: int = Field(0, ge=-(1 << 31), lt=1 << 31, description="counts at the VCM zero")


class ForceSignal(Signal):
    """force_n = (counts − offset_counts) · n_per_count; without ``n_per_count`` the rig's
    ``[load_cell]`` calibration applies, as on any rig."""

    n_per_count: float | None = Field(None, gt=0.0, le=1.0, description="newtons per count")
    offset_counts: int = Field(0, ge=-(1 << 23), lt=1 << 23, description="counts at zero force")


class TriggerSignal(Signal):
    """A digital output whose ``bit`` is high for one tick per pulse (the stimulator's TTL
    trigger: the pulse width is the stimulator's own)."""

    bit: int = Field(ge=0, le=31, description="bit of the output object")


class AmplitudeSignal(Signal):
    """An analogue output driving the stimulator's amplitude input: counts = volts / v_per_count."""

    v_per_count: float = Field(gt=0.0, le=1.0, description="volts per count")


class SignalsConfig(BaseModel):
    model_config = _FROZEN

    position: PositionSignal
    target: PositionSignal
    force: ForceSignal
    trigger: TriggerSignal
    amplitude: AmplitudeSignal | None = None


class CanopenConfig(BaseModel):
    model_config = _FROZEN

    master_node_id: int = Field(127, ge=1, le=127, description="hilctl's own heartbeat id")
    heartbeat_ms: int = Field(100, ge=10, le=10_000, description="producer time, every node")
    heartbeat_timeout_ms: int = Field(250, ge=10, le=65_535, description="consumer time")
    tpdo_timeout_ticks: int = Field(4, ge=1, le=1000, description="TPDO missing → fault")
    following_error_um: float | None = Field(
        None, gt=0.0, le=20_000.0, description="drive's 0x6065; default from the slew limit")
    sdo_timeout_s: float = Field(0.5, gt=0.0, le=10.0, description="one SDO answer")
    state_timeout_s: float = Field(1.0, gt=0.0, le=30.0, description="one CiA 402 transition")
    nodes: dict[str, NodeConfig] = Field(min_length=1, max_length=16)
    signals: SignalsConfig

    @model_validator(mode="after")
    def _nodes(self) -> CanopenConfig:
        problems = []
        for key, signal in self.signal_items():
            if signal.node not in self.nodes:
                problems.append(f"canopen.signals.{key}.node = {signal.node!r}: no such node; "
                                f"allowed one of {', '.join(self.nodes)}")
        seen: dict[int, str] = {}
        for name, node in self.nodes.items():
            if node.node_id == self.master_node_id:
                problems.append(f"canopen.nodes.{name}.node_id = {node.node_id}: hilctl's own "
                                f"(canopen.master_node_id); allowed any other id in [1, 127]")
            elif node.node_id in seen:
                problems.append(f"canopen.nodes.{name}.node_id = {node.node_id}: also node "
                                f"{seen[node.node_id]}'s; every node needs an id of its own")
            seen.setdefault(node.node_id, name)
        if self.heartbeat_timeout_ms <= self.heartbeat_ms:
            problems.append(f"canopen.heartbeat_timeout_ms = {self.heartbeat_timeout_ms}: must "
                            f"be above canopen.heartbeat_ms = {self.heartbeat_ms}, or every "
                            "heartbeat counts as missed")
        if problems:
            raise ValueError("\n".join(problems))
        return self

    def signal_items(self) -> list[tuple[str, Signal]]:
        """(key, signal) of every signal the file gives, in the file's order of keys."""
        return [(key, signal) for key in SignalsConfig.model_fields
                if (signal := getattr(self.signals, key)) is not None]

    def load_cell(self, fallback: LoadCellCalibration) -> LoadCellCalibration:
        """The force signal's own scale, or the rig's ``[load_cell]`` calibration."""
        force = self.signals.force
        if force.n_per_count is None:
            return fallback
        return LoadCellCalibration(offset_counts=force.offset_counts,
                                   n_per_count=force.n_per_count)
