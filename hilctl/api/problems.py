"""Every problem of a request body in one 422: its field errors and its cross-field checks.

FastAPI validates a body against its model before the route runs and answers the first field
error without it, so the route's cross-field checks (a delay that is no whole number of ticks, a
start below the landing height, a protocol given with trial fields) never ran: the operator met
them one answer later. A route with such checks names its judge (:func:`judged_by`); the 422
handler asks that judge for every problem of a body FastAPI refused, and the route calls the same
checks on a body that passed, so both answers list the same problems.

A check runs on the fields that passed theirs (as the CLI does, ``hilctl.errors.validate_all``):
a bad ``offset`` does not keep ``delay_ms`` from being judged.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from fastapi import Request
from fastapi.exceptions import RequestValidationError
from pydantic import BaseModel, ValidationError

from hilctl.api.models import START_FIELDS, Overrides, ParamsPatch, TrialRequest
from hilctl.errors import validate_all
from hilctl.runtime.manager import LIVE_MODEL_FIELDS
from hilctl.runtime.safety import SafetyLimits
from hilctl.virtual_env.params import FIXED_PER_RIG, ModelParams, Trial

Problem = dict[str, Any]
#: A problem's type for a field no request may set; no range is offered for it.
FIXED_PER_RIG_TYPE = "fixed_per_rig"
#: A route's judge: every problem of ``body`` (a JSON object), empty when it is valid.
Judge = Callable[[Request, dict[str, Any]], list[Problem]]
_JUDGES: dict[Callable[..., Any], Judge] = {}
#: What a protocol is given instead of.
_TRIAL_KEYS = frozenset(TrialRequest.model_fields) - {"protocol"}


def judged_by(judge: Judge) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """Register ``judge`` for the route endpoint it decorates (put it under ``@router.*``)."""
    def register(endpoint: Callable[..., Any]) -> Callable[..., Any]:
        _JUDGES[endpoint] = judge
        return endpoint
    return register


def all_problems(request: Request, exc: RequestValidationError) -> list[Problem] | None:
    """Every problem of the body FastAPI refused, if its route has a judge and the refusal is
    about the body's fields (not JSON that does not parse, nor the path or the query)."""
    endpoint = getattr(request.scope.get("route"), "endpoint", None)
    judge = _JUDGES.get(endpoint) if callable(endpoint) else None
    errors = exc.errors()
    if judge is None or not isinstance(exc.body, dict) or not errors or \
            any(tuple(e.get("loc", ()))[:1] != ("body",) for e in errors):
        return None
    return judge(request, exc.body) or None


def refuse(problems: list[Problem]) -> None:
    if problems:
        raise RequestValidationError(problems)


def value_problem(loc: tuple[Any, ...], value: Any, msg: str) -> Problem:
    return {"type": "value_error", "loc": loc, "input": value, "msg": msg}


# -- bodies ----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CheckedTrialRequest:
    request: TrialRequest
    trial: Trial | None  # None when a protocol is asked for, or when there are problems
    problems: list[Problem]


def check_trial_request(body: Mapping[str, Any], base: ModelParams) -> CheckedTrialRequest:
    """``POST /trials``: fields not given keep ``base`` (the loop's current parameters), so a
    trial started without arguments runs what the operator last applied."""
    req, problems = _valid_part(TrialRequest, body)
    if body.get("protocol") is not None:
        if set(body) & _TRIAL_KEYS:
            problems.append(value_problem(("body", "protocol"), body["protocol"],
                                          "give either a protocol or trial fields, not both"))
        return CheckedTrialRequest(req, None, _once(problems))
    fields = req.trial_fields()
    model = {k: v for k, v in fields.items() if k not in START_FIELDS}
    for name in sorted(set(LIVE_MODEL_FIELDS) & set(req.overrides)):
        problems.append(value_problem(
            ("body", "overrides", name), req.overrides[name],
            f"{name} is a field of its own: give it once" if name in model else
            f"{name} is a field of its own: give it as body.{name}, not as an override"))
    problems += _fixed(req.overrides, ("body", "overrides"))
    checked, override_problems = _valid_part(Overrides, {
        k: v for k, v in req.overrides.items()
        if k not in LIVE_MODEL_FIELDS and k not in FIXED_PER_RIG}, ("body", "overrides"))
    problems += override_problems
    overrides = checked.model_dump(exclude_unset=True)
    params, errors = validate_all(ModelParams, {**plain_params(base).model_dump(), **overrides,
                                                **model})
    start = {k: v for k, v in fields.items() if k in START_FIELDS}
    trial, trial_errors = validate_all(Trial, {"params": params, **start})
    problems += _located(errors + trial_errors, set(overrides))
    problems = _once(problems)
    return CheckedTrialRequest(req, None if problems else trial, problems)  # type: ignore[arg-type]


@dataclass(frozen=True)
class CheckedPatch:
    changes: dict[str, Any]
    params: ModelParams
    limits: SafetyLimits
    problems: list[Problem]


def check_params_patch(body: Mapping[str, Any], params: ModelParams, limits: SafetyLimits
                       ) -> CheckedPatch:
    """``PATCH /params``: the changes validated as a whole set with the loop's parameters and
    limits."""
    patch, problems = _valid_part(ParamsPatch, body)
    fixed = _fixed(body, ("body",))
    problems = [p for p in problems if tuple(p["loc"]) not in {f["loc"] for f in fixed}] + fixed
    changes = patch.model_dump(exclude_unset=True, mode="json")
    if not body:
        problems.append({"type": "missing", "loc": ("body",), "input": {},
                         "msg": "give at least one parameter to change"})
    model = {k: v for k, v in changes.items() if k in ModelParams.model_fields}
    limit = {k: v for k, v in changes.items() if k in SafetyLimits.model_fields}
    new_params, errors = validate_all(ModelParams, {**params.model_dump(), **model})
    new_limits, limit_errors = validate_all(SafetyLimits, {**limits.model_dump(), **limit})
    problems = _once(problems + _located(errors + limit_errors, set()))
    return CheckedPatch(changes, new_params, new_limits, problems)  # type: ignore[arg-type]


def _valid_part(model: type[BaseModel], body: Mapping[str, Any],
                where: tuple[str, ...] = ("body",)) -> tuple[Any, list[Problem]]:
    """``model`` of the fields of ``body`` that pass, and the errors of the others (FastAPI's,
    at ``body.<field>``, or under ``where``)."""
    valid, errors = validate_all(model, body)
    return valid, [{**e, "loc": (*where, *e["loc"])} for exc in errors
                   for e in exc.errors(include_url=False)]


def _fixed(fields: Mapping[str, Any], where: tuple[str, ...]) -> list[Problem]:
    """The refusal of each field given that is fixed per rig (``dt_s``), saying why."""
    return [{"type": FIXED_PER_RIG_TYPE, "loc": (*where, name), "input": fields[name],
             "msg": f"{FIXED_PER_RIG[name]}; it cannot be overridden"}
            for name in sorted(fields) if name in FIXED_PER_RIG]


def plain_params(params: ModelParams) -> ModelParams:
    """What a trial given no overrides runs on: the live fields the loop holds (the operator's
    knobs, changed by ``PATCH /params`` and a trial's own fields) over the defaults. The loop
    keeps the whole parameter set of the trial it ran last, overrides included; reading them
    back from it would carry one trial's overrides into every later trial."""
    return ModelParams(**{name: getattr(params, name) for name in LIVE_MODEL_FIELDS})


def _located(errors: list[ValidationError], overrides: set[str]) -> list[Problem]:
    """Model errors at the request location where the operator wrote the value."""
    out = []
    for exc in errors:
        for err in exc.errors(include_url=False):
            loc = tuple(p for p in err["loc"] if p != "params")
            prefix = ("body", "overrides") if loc and loc[0] in overrides else ("body",)
            out.append({**err, "loc": prefix + loc})
    return out


def _once(problems: list[Problem]) -> list[Problem]:
    """Each problem once: a trial checks its parameters again, and a field left at its default
    after its error may be blamed again by a cross-field check."""
    seen: dict[tuple[Any, ...], Problem] = {}
    for p in problems:
        seen.setdefault((tuple(p["loc"]), p["type"], p["msg"]), p)
    return list(seen.values())
