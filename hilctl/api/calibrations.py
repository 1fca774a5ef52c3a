"""Stimulation calibrations: the ones measured in this data directory, and the default one.

The list is the registry's calibrations, newest first, then the shipped default preparation's
(``default-preparation``), always: it is what a simulated rig's trials use unless told otherwise,
so the page can show the curves the loop inverts even before anything was measured. It comes last
whatever its date because it was not measured on this rig's preparation; ``source`` says which is
which. A registry calibration with the same run id hides the shipped one.
"""

from __future__ import annotations

import logging
from typing import Annotated, Any

from fastapi import APIRouter, Depends, HTTPException, status
from fastapi import Path as PathParam

from hilctl.api.deps import registry
from hilctl.api.models import CalibrationOut, CalibrationSource, CalibrationSummary, refusals
from hilctl.errors import UserError
from hilctl.registry import Registry
from hilctl.runs.calibration import parse_calibration
from hilctl.virtual_env.calibration_data import default_calibration

log = logging.getLogger(__name__)
router = APIRouter(tags=["calibrations"])
Reg = Annotated[Registry, Depends(registry)]
CalibrationId = Annotated[str, PathParam(min_length=1, max_length=200,
                                         description="the run id that made it")]


def calibration_out(data: dict[str, Any], source: CalibrationSource) -> CalibrationOut:
    """The stored JSON validated as a calibration today; one that no longer validates (stored
    by an older hilctl, or edited) is a 409 naming the field, not a 500."""
    try:
        calibration = parse_calibration(data, f"stored calibration {data.get('run_id')!r}")
    except UserError as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from None
    return CalibrationOut(**dict(calibration), source=source)


def _valid(data: dict[str, Any]) -> CalibrationOut | None:
    try:
        return calibration_out(data, "registry")
    except HTTPException as exc:
        log.warning("GET /calibrations leaves out %s", exc.detail)
        return None


def summary(c: CalibrationOut) -> CalibrationSummary:
    return CalibrationSummary(
        run_id=c.run_id, created=c.created, rig=c.rig, source=c.source,
        pulse_width_us=c.pulse_width_us, amplitude_v=c.amplitude_v,
        max_rate_pps=c.force_frequency[-1].rate_pps,
        max_force_n=max(p.plateau_force_n for p in c.force_frequency),
        twitch_peak_force_n=c.twitch.peak_force_n,
        rms_error_n=c.model_fit.rms_error_n if c.model_fit is not None else None,
        url=f"/api/v1/calibrations/{c.run_id}")


def all_calibrations(reg: Registry) -> list[CalibrationOut]:
    """The registry's, newest first, then the default preparation's unless one hides it."""
    out = [c for c in map(_valid, reg.calibrations()) if c is not None]
    default = default_calibration()
    if all(c.run_id != default.run_id for c in out):
        out.append(CalibrationOut(**dict(default), source="default"))
    return out


@router.get("/calibrations", response_model=list[CalibrationSummary])
async def list_calibrations(reg: Reg) -> list[CalibrationSummary]:
    """Every calibration: this data directory's newest first, the shipped default last."""
    return [summary(c) for c in all_calibrations(reg)]


@router.get("/calibrations/{calibration_id}", response_model=CalibrationOut,
            responses=refusals(404, 409, 422))
async def get_calibration(calibration_id: CalibrationId, reg: Reg) -> CalibrationOut:
    """One calibration whole: twitch, force–frequency and recruitment curves, model fit."""
    stored = reg.get_calibration(calibration_id)
    if stored is not None:
        return calibration_out(stored, "registry")
    default = default_calibration()
    if calibration_id == default.run_id:
        return CalibrationOut(**dict(default), source="default")
    raise HTTPException(status.HTTP_404_NOT_FOUND,
                        f"no calibration {calibration_id!r} (GET /api/v1/calibrations lists them)")
