"""Error answers: every refusal names the field, the value given and what is allowed."""

from __future__ import annotations

import math
from typing import Any

from fastapi import FastAPI, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException

from hilctl.api.loop_client import LoopRefused, LoopUnavailable
from hilctl.api.models import ParamsPatch, TrialRequest
from hilctl.api.problems import FIXED_PER_RIG_TYPE, all_problems
from hilctl.api.supervisor import TrialConflict
from hilctl.echo import echo
from hilctl.protocols.errors import ProtocolError
from hilctl.runtime.safety import SafetyLimits
from hilctl.virtual_env.params import ModelParams, Trial, allowed_range

_RANGE_MODELS = (TrialRequest, ParamsPatch, ModelParams, Trial, SafetyLimits)


def describe(err: dict[str, Any]) -> str:
    """``body.gain = -1.0: Input should be greater than or equal to 0; allowed [0, 100]``."""
    loc = [str(p) for p in err.get("loc", ())]
    where = ".".join(loc) or "request"
    msg = str(err.get("msg", "invalid")).removeprefix("Value error, ")
    if err.get("type") == "value_error" and " = " in msg:
        return f"{where}: {msg}" if len(loc) > 1 else msg
    if err.get("type") == "missing":
        return f"{where}: {msg}"
    name = loc[-1] if loc else ""
    ranges = [r for m in _RANGE_MODELS if (r := _range(m, name))]
    offered = err.get("type") not in ("extra_forbidden", FIXED_PER_RIG_TYPE)
    allowed = f"; allowed {ranges[0]}" if ranges and offered else ""
    return f"{where} = {echo(err.get('input'))}: {msg}{allowed}"


def _json_safe(value: Any) -> Any:
    """``value`` with every non-finite float as its text: JSON has no NaN or Infinity, and the
    refusal of such a value must still be sent (it was a 500)."""
    if isinstance(value, float) and not math.isfinite(value):
        return repr(value)
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(v) for v in value]
    return value


def _range(model: Any, name: str) -> str | None:
    try:
        return allowed_range(model, name)
    except (TypeError, AttributeError):  # a constraint that is not numeric (max_length...)
        return None


async def _validation(request: Request, exc: RequestValidationError) -> JSONResponse:
    errors = all_problems(request, exc) or list(exc.errors())
    detail = []
    for err in errors:
        item = {k: v for k, v in err.items() if k in ("type", "loc", "msg", "ctx")}
        if "input" in err:
            shown = echo(err["input"])
            item["input"] = err["input"] if shown == repr(err["input"]) else shown
        item["message"] = describe(err)
        detail.append(item)
    content = jsonable_encoder(
        {"message": "\n".join(d["message"] for d in detail), "detail": detail},
        custom_encoder={BaseException: str, bytes: lambda b: b.decode(errors="replace")})
    return JSONResponse(status_code=422, content=_json_safe(content))


async def _http(request: Request, exc: HTTPException) -> JSONResponse:
    """401, 404, 429, a body that is not JSON...: FastAPI's ``detail`` and the ``message``
    every refusal carries."""
    message = exc.detail if isinstance(exc.detail, str) else str(exc.detail)
    return JSONResponse(status_code=exc.status_code, headers=exc.headers,
                        content={"detail": exc.detail, "message": message})


async def _loop_unavailable(request: Request, exc: LoopUnavailable) -> JSONResponse:
    return JSONResponse(status_code=503, content={"detail": str(exc), "message": str(exc)})


async def _conflict(request: Request, exc: Exception) -> JSONResponse:
    return JSONResponse(status_code=409, content={"detail": str(exc), "message": str(exc)})


async def _protocol(request: Request, exc: ProtocolError) -> JSONResponse:
    detail = [{"type": "protocol", "loc": ["body", "yaml"], "msg": e, "message": e}
              for e in exc.errors]
    return JSONResponse(status_code=422, content={"message": str(exc), "detail": detail})


def install(app: FastAPI) -> None:
    app.add_exception_handler(HTTPException, _http)  # type: ignore[arg-type]
    app.add_exception_handler(RequestValidationError, _validation)  # type: ignore[arg-type]
    app.add_exception_handler(LoopUnavailable, _loop_unavailable)  # type: ignore[arg-type]
    app.add_exception_handler(LoopRefused, _conflict)
    app.add_exception_handler(TrialConflict, _conflict)
    app.add_exception_handler(ProtocolError, _protocol)  # type: ignore[arg-type]
