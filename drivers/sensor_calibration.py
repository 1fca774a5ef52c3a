"""Calibration of the rig's sensors, kept with the rig configuration and logged with every trial.

Raw counts are what the wire carries (and what a replay needs); calibration turns them into SI
units in one place, so a re-calibrated load cell changes a configuration file, not the code.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field


class LoadCellCalibration(BaseModel):
    """force_n = (counts − offset_counts) · n_per_count − tare_n."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    offset_counts: int = Field(0, ge=-(1 << 23), lt=1 << 23, description="bridge zero, counts")
    n_per_count: float = Field(5.0 / (1 << 23), gt=0.0, le=1.0, description="gain, N per count")
    tare_n: float = Field(0.0, ge=-1e3, le=1e3, description="force subtracted after gain")

    def force_n(self, counts: int) -> float:
        return (counts - self.offset_counts) * self.n_per_count - self.tare_n

    def tared(self, counts: int) -> LoadCellCalibration:
        """A copy whose tare makes ``counts`` read as zero force."""
        return self.model_copy(update={"tare_n": (counts - self.offset_counts) * self.n_per_count})


class EncoderCalibration(BaseModel):
    """position_um = (counts − zero_counts) · um_per_count."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    um_per_count: float = Field(1.0, gt=0.0, le=1000.0, description="resolution, µm per count")
    zero_counts: int = Field(0, ge=-(1 << 15), lt=1 << 15, description="counts at the VCM zero")

    def position_um(self, counts: int) -> float:
        return (counts - self.zero_counts) * self.um_per_count

    def counts(self, position_um: float) -> int:
        """Encoder counts of a position (the drive's setpoint is in encoder counts)."""
        return round(position_um / self.um_per_count) + self.zero_counts
