"""Health, status, e-stop and recovery."""

from __future__ import annotations

import time
from typing import Annotated, Any

from fastapi import APIRouter, Depends

from hilctl import __version__
from hilctl.api.deps import ESTOP, MUTATING, registry, supervisor
from hilctl.api.models import (
    MUTATING_REFUSALS,
    CommandResult,
    EStopResult,
    Health,
    LoopInfo,
    Status,
    refusals,
)
from hilctl.api.protocol_runs import run_out
from hilctl.api.supervisor import Supervisor
from hilctl.api.trials import trial_out
from hilctl.registry import Registry

router = APIRouter(tags=["control"])
Sup = Annotated[Supervisor, Depends(supervisor)]


@router.get("/health", response_model=Health)
async def get_health(sup: Sup) -> Health:
    """Liveness of the service (200 even when the loop is down: the answer says so)."""
    return Health(ok=True, version=__version__,
                  loop="connected" if sup.status is not None else "unavailable")


@router.get("/status", response_model=Status)
async def get_status(sup: Sup, reg: Annotated[Registry, Depends(registry)]) -> Status:
    """Lifecycle state, phase, tick, timing statistics, faults, the active trial, and the loop
    process (``loop``: up, restarting or down, restarts, last exit, the service's loop events).

    Served from the status the service polls from the loop (``status_age_s`` old).
    """
    running = reg.running()
    active = trial_out(running) if running else None
    loop = LoopInfo.model_validate(sup.loop_info())
    run_id = sup.running_protocol_run
    run = None if run_id is None else run_out(reg, sup, run_id)
    s = sup.status
    if s is None:
        return Status(state="unavailable", loop=loop, loop_error=sup.status_error,
                      active_trial=active, protocol_run=run)
    return Status(state=s.get("state", "unavailable"), loop=loop, tick=s.get("tick"),
                  phase=s.get("phase"),
                  faults=s.get("faults") or [], timing=_timing(s),
                  guarantees=s.get("guarantees"), stimulation=s.get("stimulation"),
                  loop_trial=s.get("trial"), last_trial=s.get("last_trial"),
                  active_trial=active, protocol_run=run,
                  status_age_s=time.monotonic() - sup.status_at)


def _timing(status: dict[str, Any]) -> dict[str, Any] | None:
    """The loop's timing with the trial counters it does not keep between trials (overruns,
    ring drops) taken from its last trial, so the two never disagree; unknown (null) while a
    trial runs."""
    timing = status.get("timing")
    if timing is None:
        return None
    last = status.get("last_trial") or {}
    counted = {} if status.get("trial") else {
        name: last[name] for name in ("overruns", "ring_drops") if name in last}
    return {**timing, **counted}


@router.post("/estop", response_model=EStopResult, dependencies=ESTOP,
             responses=refusals(401, 503))
async def estop(sup: Sup) -> EStopResult:
    """Stimulation off and VCM held within one tick; the loop enters ``fault``.

    While the loop process is down or restarting the answer is still 200, ``delivered: false``,
    with a ``message`` saying why the rig is safe without it.
    """
    return EStopResult(**await sup.estop())


@router.post("/recover", response_model=CommandResult, dependencies=MUTATING,
             responses=refusals(*MUTATING_REFUSALS, 409, 503))
async def recover(sup: Sup) -> CommandResult:
    """From ``fault`` back to ``inactive`` (the loop refuses while a fault persists)."""
    answer = await sup.command("recover")
    return CommandResult(tick=answer.get("tick"))
