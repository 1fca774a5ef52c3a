"""Model parameters: thesis Table C.1 plus the choices of docs/design/model.md §4, validated at the
boundary.

Every quantity carries its unit in its name. The models are frozen so that a parameter set can be
hashed, logged and replayed; a change is a new object (``params.model_copy(update=...)`` followed
by validation, see :func:`with_overrides`).
"""

from __future__ import annotations

import math
from enum import StrEnum
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from hilctl.echo import echo

#: Geyer's human: 80 kg carried by a 22 kN isometric maximum; the frog scales it by F_max (§4).
_HUMAN_MASS_KG = 80.0
_HUMAN_F_MAX_N = 22000.0
_THESIS_MASS_FRACTION = 0.05
TICK_S = 0.0005


class FlightMuscle(StrEnum):
    """What the software muscle does while the hopper is airborne (docs/design/model.md §5)."""

    RELAX = "relax"
    RESET = "reset"
    FREEZE = "freeze"


class ModelParams(BaseModel):
    """Every parameter of the virtual hopper, its muscle and its reflex.

    Defaults reproduce docs/design/model.md §4, but for the operator's two knobs: G_n 4 and offset
    0.1 are
    where the default simulated frog preparation hops within the VCM's ±3 mm travel (at the
    thesis's G_n 1, offset 0.05 its slow twitch lets the leg sink past the travel on the first
    landing). ``gain`` is the normalised gain G_n = G·F_max, so that
    ``stim = offset + gain · F(t − Δ) / F_max``.
    """

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    # reflex (the operator's knobs)
    gain: float = Field(4.0, ge=0.0, le=100.0, description="normalised feedback gain G_n = G·F_max")
    offset: float = Field(0.1, ge=0.0, le=1.0, description="stimulation offset")
    delay_ms: float = Field(20.0, ge=0.0, le=1000.0, description="reflex delay, whole ticks")
    t_ext_s: float = Field(0.0, ge=0.0, le=60.0, description="extended flight after touchdown")
    flight_muscle: FlightMuscle = FlightMuscle.RELAX

    # muscle (Hill type, docs/design/model.md §3)
    f_max_n: float = Field(1.5, gt=0.0, le=1e5, description="isometric maximum force")
    l_opt_m: float = Field(0.028, gt=0.0, le=10.0, description="CE optimum length")
    l_slack_m: float = Field(0.007, gt=0.0, le=10.0, description="SE slack length")
    eps_ref: float = Field(0.04, gt=0.0, le=1.0, description="SE strain at F_max")
    fl_width: float = Field(0.56, gt=0.0, le=10.0, description="force-length width w")
    fl_c: float = Field(math.log(0.05), lt=0.0, ge=-100.0, description="force-length shape c")
    fv_n: float = Field(1.5, gt=1.0, le=10.0, description="eccentric force enhancement N")
    fv_k: float = Field(4.85, gt=0.0, le=100.0, description="force-velocity curvature K")
    v_max_m_per_s: float = Field(0.14, gt=0.0, le=100.0, description="maximum shortening speed")
    tau_act_s: float = Field(0.017, gt=0.0, le=10.0, description="excitation-contraction τ")
    a_min: float = Field(1e-3, gt=0.0, le=0.1, description="activation floor of f_v inverse")

    # leg (docs/design/model.md §2)
    mass_kg: float = Field(
        _THESIS_MASS_FRACTION * _HUMAN_MASS_KG * 1.5 / _HUMAN_F_MAX_N,
        gt=0.0,
        le=1e4,
        description="point mass",
    )
    segment_length_m: float = Field(0.5, gt=0.0, le=10.0, description="length of each segment L_s")
    moment_arm_m: float = Field(0.0028, gt=0.0, le=1.0, description="knee moment arm r")
    theta_ref_deg: float = Field(90.0, gt=0.0, lt=180.0, description="knee angle at l_ref")
    l_ref_m: float | None = Field(
        None, gt=0.0, le=10.0, description="MTC length at θ_ref (default l_opt + l_slack)"
    )
    landing_height_m: float = Field(0.99, gt=0.0, le=10.0, description="touchdown height")
    collapse_height_m: float = Field(0.15, ge=0.0, le=10.0, description="collapse threshold")
    g_m_per_s2: float = Field(9.81, gt=0.0, le=100.0, description="gravity")
    dt_s: float = Field(TICK_S, gt=0.0, le=0.1, description="controller tick")

    @model_validator(mode="after")
    def _check_consistency(self) -> ModelParams:
        ticks = self.delay_ms * 1e-3 / self.dt_s
        if abs(ticks - round(ticks)) > 1e-9:
            raise ValueError(
                f"delay_ms = {self.delay_ms!r}: must be a whole number of ticks "
                f"(a multiple of dt = {self.dt_s * 1e3:g} ms), in [0, 1000]"
            )
        if self.landing_height_m >= 2.0 * self.segment_length_m:
            raise ValueError(
                f"landing_height_m = {self.landing_height_m!r}: must be below the straight-leg "
                f"height 2·segment_length_m = {2.0 * self.segment_length_m!r}"
            )
        if self.collapse_height_m >= self.landing_height_m:
            raise ValueError(
                f"collapse_height_m = {self.collapse_height_m!r}: must be below "
                f"landing_height_m = {self.landing_height_m!r}"
            )
        return self

    @property
    def delay_ticks(self) -> int:
        return round(self.delay_ms * 1e-3 / self.dt_s)

    @property
    def ext_ticks(self) -> int:
        return round(self.t_ext_s / self.dt_s)

    @property
    def l_ref(self) -> float:
        """MTC length at θ_ref: CE at l_opt, SE slack (docs/design/model.md §4 [O])."""
        return self.l_opt_m + self.l_slack_m if self.l_ref_m is None else self.l_ref_m


class Trial(BaseModel):
    """One offline or real-time trial: the model plus where it starts and how long it runs."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    params: ModelParams = ModelParams()
    initial_height_m: float = Field(1.2, gt=0.0, le=10.0, description="drop height, y(0)")
    duration_s: float = Field(15.0, gt=0.0, le=3600.0, description="trial length (wall-clock)")

    @model_validator(mode="after")
    def _check_start(self) -> Trial:
        if self.initial_height_m <= self.params.landing_height_m:
            raise ValueError(
                f"initial_height_m = {self.initial_height_m!r}: must be above "
                f"landing_height_m = {self.params.landing_height_m!r} (the hopper starts in flight)"
            )
        return self

    @property
    def ticks(self) -> int:
        return round(self.duration_s / self.params.dt_s)


#: The fields no trial, override or live change may set, each with why. The tick period is the
#: rig's clock (its CAN schedule, the loop's deadlines, the ring and the file's rate), fixed per
#: rig: a trial at another ``dt_s`` would run the controller at one rate on a bus at another.
FIXED_PER_RIG: dict[str, str] = {
    "dt_s": f"the tick period is fixed per rig ({TICK_S * 1e3:g} ms), not a parameter",
}


def with_overrides(params: ModelParams, **changes: Any) -> ModelParams:
    """A validated copy of ``params`` with ``changes`` applied (unknown names are refused)."""
    return ModelParams.model_validate({**params.model_dump(), **changes})


def allowed_range(model: type[BaseModel], name: str) -> str | None:
    """The interval a numeric field accepts, as text (``[0, 1]``, ``(0, 10000]``), if bounded."""
    info = model.model_fields.get(name)
    if info is None:
        return None
    lo = hi = None
    lo_open = hi_open = False
    for c in info.metadata:
        for attr, is_open, is_low in (("ge", False, True), ("gt", True, True),
                                      ("le", False, False), ("lt", True, False)):
            bound = getattr(c, attr, None)
            if bound is not None and is_low:
                lo, lo_open = bound, is_open
            elif bound is not None:
                hi, hi_open = bound, is_open
    if lo is None and hi is None:
        return None
    left = "(" if lo_open or lo is None else "["
    right = ")" if hi_open or hi is None else "]"
    low = "-inf" if lo is None else f"{lo:g}"
    high = "inf" if hi is None else f"{hi:g}"
    return f"{left}{low}, {high}{right}"


def describe_validation_error(exc: ValidationError,
                              models: tuple[type[BaseModel], ...] = ()) -> str:
    """One line per problem: the field, the value given, and what is allowed."""
    models = (*models, ModelParams, Trial)
    lines = []
    for err in exc.errors():
        field = ".".join(str(p) for p in err["loc"]) or "parameters"
        msg = err["msg"].removeprefix("Value error, ")
        if err["type"] == "value_error":
            lines.append(msg if " = " in msg else f"{field}: {msg}")
            continue
        name = str(err["loc"][-1]) if err["loc"] else ""
        ranges = [r for m in models if (r := allowed_range(m, name))]
        allowed = f"; allowed {ranges[0]}" if ranges and err["type"] != "extra_forbidden" else ""
        lines.append(f"{field} = {echo(err.get('input'))}: {msg}{allowed}")
    return "\n".join(lines)
