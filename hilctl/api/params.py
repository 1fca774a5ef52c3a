"""The loop's live parameters: read them, and change them at a tick boundary."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Depends, Request
from fastapi.exceptions import RequestValidationError

from hilctl.api.deps import MUTATING, supervisor
from hilctl.api.loop_client import LoopRefused, LoopUnavailable
from hilctl.api.models import MUTATING_REFUSALS, ParamsOut, ParamsPatch, refusals
from hilctl.api.problems import (
    Problem,
    check_params_patch,
    judged_by,
    plain_params,
    refuse,
    value_problem,
)
from hilctl.api.supervisor import Supervisor
from hilctl.runtime.safety import SafetyLimits
from hilctl.virtual_env.params import ModelParams

router = APIRouter(tags=["params"])
Sup = Annotated[Supervisor, Depends(supervisor)]


def current_params(sup: Supervisor) -> ModelParams:
    """The parameters the loop runs now, or between trials those a plain trial will run (the
    last trial's overrides are not carried over); 503 when the loop cannot be asked."""
    if sup.status is None or "params" not in sup.status:
        raise LoopUnavailable(sup.status_error or "loop status has no parameters")
    params = ModelParams.model_validate(sup.status["params"])
    return params if sup.status.get("trial") else plain_params(params)


def known_params(sup: Supervisor) -> ModelParams:
    """What to validate a request against: the loop's parameters, or the defaults while the
    loop is unavailable (the command then fails with 503, but bad input still gets its 422)."""
    try:
        return current_params(sup)
    except LoopUnavailable:
        return ModelParams()


def known_limits(sup: Supervisor) -> SafetyLimits:
    return SafetyLimits.model_validate((sup.status or {}).get("limits") or {})


@router.get("/params", response_model=ParamsOut, responses=refusals(503))
async def get_params(sup: Sup) -> ParamsOut:
    """The loop's model parameters and safety limits (PATCH changes the live ones)."""
    return ParamsOut(params=current_params(sup).model_dump(mode="json"),
                     limits=known_limits(sup).model_dump(mode="json"),
                     tick=(sup.status or {}).get("tick"))


def _judge(request: Request, body: dict[str, Any]) -> list[Problem]:
    sup = request.app.state.supervisor
    return check_params_patch(body, known_params(sup), known_limits(sup)).problems


@router.patch("/params", response_model=ParamsOut, dependencies=MUTATING,
              responses=refusals(*MUTATING_REFUSALS, 413, 422, 503))
@judged_by(_judge)
async def set_params(patch: ParamsPatch, sup: Sup) -> ParamsOut:
    """Change live fields (reflex knobs, safety limits), validated as a whole set and applied
    at a tick boundary; ``tick`` is the first tick the change applies to."""
    checked = check_params_patch(patch.model_dump(exclude_unset=True), known_params(sup),
                                 known_limits(sup))
    refuse(checked.problems)
    try:
        answer = await sup.command("set_params", changes=checked.changes)
    except LoopRefused as exc:  # the loop's own check (e.g. not changeable while active)
        raise RequestValidationError(
            [value_problem(("body",), checked.changes, str(exc))]) from exc
    return ParamsOut(params=checked.params.model_dump(mode="json"),
                     limits=checked.limits.model_dump(mode="json"), tick=answer.get("tick"))
