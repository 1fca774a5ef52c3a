"""The command channel's requests that any loop understands, parsed and answered.

A request is a JSON object with an ``op`` (docs/reference/loop-commands.md); the answer is
``{"ok": true, ...}`` or ``{"ok": false, "error": ...}``. The runtime only sees typed calls.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from pydantic import ValidationError

from hilctl.runtime.manager import LoopRuntime, ParamError
from hilctl.virtual_env.params import describe_validation_error
from hilctl.virtual_env.stimulation import StimulationMap

Answer = Callable[[dict[str, Any]], None]


def serve_command(runtime: LoopRuntime, request: dict[str, Any], answer: Answer) -> None:
    op = request.get("op")
    handler = _HANDLERS.get(op) if isinstance(op, str) else None
    if handler is None:
        answer({"ok": False, "error": f"unknown op {op!r}"})
        return
    try:
        handler(runtime, request, answer)
    except ParamError as exc:
        answer({"ok": False, "error": str(exc)})


def _status(runtime: LoopRuntime, request: dict[str, Any], answer: Answer) -> None:
    answer({"ok": True, **runtime.status()})


def _set_params(runtime: LoopRuntime, request: dict[str, Any], answer: Answer) -> None:
    changes = request.get("changes")
    if not isinstance(changes, dict) or not changes:
        raise ParamError("set_params: 'changes' must be a non-empty object")
    runtime.request_change(changes, lambda tick: answer({"ok": True, "tick": tick}))


def _set_stimulation(runtime: LoopRuntime, request: dict[str, Any], answer: Answer) -> None:
    try:
        stimulation = StimulationMap.model_validate(request.get("stimulation"))
    except ValidationError as exc:
        raise ParamError("set_stimulation: " + describe_validation_error(
            exc, (StimulationMap,))) from None
    runtime.use_stimulation(stimulation)
    answer({"ok": True, "tick": runtime.tick,
            "calibration_id": stimulation.calibration_id})


def _estop(runtime: LoopRuntime, request: dict[str, Any], answer: Answer) -> None:
    runtime.request_estop()
    answer({"ok": True, "tick": runtime.tick + 1})


def _recover(runtime: LoopRuntime, request: dict[str, Any], answer: Answer) -> None:
    runtime.recover()
    answer({"ok": True, "tick": runtime.tick})


def _stop_trial(runtime: LoopRuntime, request: dict[str, Any], answer: Answer) -> None:
    runtime.request_stop()
    answer({"ok": True, "tick": runtime.tick + 1})


_HANDLERS: dict[str, Callable[[LoopRuntime, dict[str, Any], Answer], None]] = {
    "status": _status, "set_params": _set_params, "set_stimulation": _set_stimulation,
    "estop": _estop, "recover": _recover,
    "stop_trial": _stop_trial,
}
