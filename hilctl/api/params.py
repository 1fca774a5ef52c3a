"""The loop's live parameters: read them, and change them at a tick boundary."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends
from fastapi.exceptions import RequestValidationError

from hilctl.api.deps import MUTATING, supervisor
from hilctl.api.loop_client import LoopRefused, LoopUnavailable
from hilctl.api.models import ParamsOut, ParamsPatch, params_from_patch
from hilctl.api.supervisor import Supervisor
from hilctl.safety import SafetyLimits
from virtual_env.params import ModelParams

router = APIRouter(tags=["params"])
Sup = Annotated[Supervisor, Depends(supervisor)]


def current_params(sup: Supervisor) -> ModelParams:
    """The parameters the loop runs now; 503 when the loop cannot be asked."""
    if sup.status is None or "params" not in sup.status:
        raise LoopUnavailable(sup.status_error or "loop status has no parameters")
    return ModelParams.model_validate(sup.status["params"])


def known_params(sup: Supervisor) -> ModelParams:
    """What to validate a request against: the loop's parameters, or the defaults while the
    loop is unavailable (the command then fails with 503, but bad input still gets its 422)."""
    try:
        return current_params(sup)
    except LoopUnavailable:
        return ModelParams()


def known_limits(sup: Supervisor) -> SafetyLimits:
    return SafetyLimits.model_validate((sup.status or {}).get("limits") or {})


@router.get("/params", response_model=ParamsOut)
async def get_params(sup: Sup) -> ParamsOut:
    """The loop's model parameters and safety limits (PATCH changes the live ones)."""
    return ParamsOut(params=current_params(sup).model_dump(mode="json"),
                     limits=known_limits(sup).model_dump(mode="json"),
                     tick=(sup.status or {}).get("tick"))


@router.patch("/params", response_model=ParamsOut, dependencies=MUTATING)
async def patch_params(patch: ParamsPatch, sup: Sup) -> ParamsOut:  # type: ignore[valid-type]
    """Change live fields (reflex knobs, safety limits), validated as a whole set and applied
    at a tick boundary; ``tick`` is the first tick the change applies to."""
    changes, params, limits = params_from_patch(patch, known_params(sup), known_limits(sup))
    if not changes:
        raise RequestValidationError([{"type": "missing", "loc": ("body",), "input": {},
                                       "msg": "give at least one parameter to change"}])
    try:
        answer = await sup.command("set_params", changes=changes)
    except LoopRefused as exc:  # the loop's own check (e.g. not changeable while active)
        raise RequestValidationError([{"type": "value_error", "loc": ("body",),
                                       "input": changes, "msg": str(exc)}]) from exc
    return ParamsOut(params=params.model_dump(mode="json"), limits=limits.model_dump(mode="json"),
                     tick=answer.get("tick"))
