"""Protocol runs: one run's status, trials and progress; and stopping it in one call."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, HTTPException, status
from fastapi import Path as PathParam

from hilctl.api.deps import MUTATING, registry, supervisor
from hilctl.api.models import (
    MUTATING_REFUSALS,
    RUN_ID_MAX_CHARS,
    RUN_ID_PATTERN,
    ProtocolRunOut,
    RunProgress,
    StopResult,
    refusals,
)
from hilctl.api.supervisor import Stopped, Supervisor
from hilctl.registry import Registry

router = APIRouter(tags=["protocol runs"])
Sup = Annotated[Supervisor, Depends(supervisor)]
Reg = Annotated[Registry, Depends(registry)]
RunId = Annotated[str, PathParam(pattern=RUN_ID_PATTERN, max_length=RUN_ID_MAX_CHARS,
                                 description="the run's directory name, e.g. "
                                             "20261221T205839Z-gain_set-2a89a194")]


def run_out(reg: Registry, sup: Supervisor, run_id: str) -> ProtocolRunOut | None:
    row = reg.get_protocol_run(run_id)
    if row is None:
        return None
    progress = sup.run_progress(run_id)
    return ProtocolRunOut(
        id=row["id"], protocol=row["protocol_name"], protocol_hash=row["protocol_hash"],
        status=row["status"], created_at=row["created_at"], finished_at=row["finished_at"],
        error=row["error"], trial_ids=reg.protocol_run_trials(run_id),
        progress=None if progress is None else RunProgress.model_validate(progress))


def stop_result(stopped: Stopped) -> StopResult:
    return StopResult(tick=stopped.tick, stopped_trial_id=stopped.stopped_trial_id,
                      protocol_run_id=stopped.protocol_run_id,
                      dropped_trial_ids=stopped.dropped_trial_ids, message=stopped.message)


@router.get("/protocol-runs/{run_id}", response_model=ProtocolRunOut,
            responses=refusals(404, 422))
async def get_protocol_run(run_id: RunId, reg: Reg, sup: Sup) -> ProtocolRunOut:
    """One protocol run: its status, its trials in step order and where it is (``progress``:
    step i of n, the trial running, the rest left, the time left and the ETA)."""
    out = run_out(reg, sup, run_id)
    if out is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no protocol run {run_id}")
    return out


@router.post("/protocol-runs/{run_id}/stop", response_model=StopResult, dependencies=MUTATING,
             responses=refusals(*MUTATING_REFUSALS, 404, 409, 422, 503))
async def stop_protocol_run(run_id: RunId, sup: Sup) -> StopResult:
    """Stop the run at once: its running trial (→ ``aborted``, its file finished), its queued
    trials dropped, a rest cut short; the run ends ``aborted``."""
    try:
        return stop_result(await sup.stop_protocol_run(run_id))
    except KeyError:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no protocol run {run_id}") from None
