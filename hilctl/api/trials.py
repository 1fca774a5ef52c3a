"""Trials: start (ad hoc or a protocol), stop, list, inspect and download."""

from __future__ import annotations

import asyncio
import contextlib
from datetime import UTC, datetime
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, Depends, HTTPException, Query, Request, status
from fastapi import Path as PathParam
from fastapi.responses import FileResponse

from hilctl.api.deps import MUTATING, protocol_store, registry, supervisor
from hilctl.api.models import (
    MUTATING_REFUSALS,
    RUN_ID_MAX_CHARS,
    RUN_ID_PATTERN,
    TRIAL_ID_PATTERN,
    StopResult,
    TrialCreated,
    TrialList,
    TrialOut,
    TrialRequest,
    refusals,
)
from hilctl.api.params import known_params
from hilctl.api.problems import Problem, check_trial_request, judged_by, refuse, value_problem
from hilctl.api.protocol_runs import stop_result
from hilctl.api.protocol_store import ProtocolNotFound, ProtocolStore, StoredProtocol
from hilctl.api.supervisor import Supervisor
from hilctl.protocols.errors import ProtocolError
from hilctl.registry import UNFINISHED, RecordStatus, Registry
from hilctl.virtual_env.params import Trial

router = APIRouter(tags=["trials"])
Sup = Annotated[Supervisor, Depends(supervisor)]
Reg = Annotated[Registry, Depends(registry)]
TrialId = Annotated[str, PathParam(pattern=TRIAL_ID_PATTERN, description="32 hex digits")]


def trial_out(row: dict[str, Any]) -> TrialOut:
    url = f"/api/v1/trials/{row['id']}/mcap" if row.get("mcap_path") else None
    return TrialOut(**{k: v for k, v in row.items() if k in TrialOut.model_fields},
                    mcap_url=url)


def _row(reg: Registry, trial_id: str) -> dict[str, Any]:
    row = reg.get(trial_id)
    if row is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no trial {trial_id}")
    return row


def _check(body: dict[str, Any], sup: Supervisor, store: ProtocolStore
           ) -> tuple[Trial | None, StoredProtocol | None, list[Problem]]:
    """The trial or the stored protocol asked for, and every problem of the request."""
    checked = check_trial_request(body, known_params(sup))
    problems, name, stored = list(checked.problems), checked.request.protocol, None
    if name is not None:
        try:
            stored = store.get(name)
        except ProtocolNotFound:
            problems.append(value_problem(("body", "protocol"), name,
                                          f"no protocol {name!r}; known: "
                                          f"{', '.join(store.names())}"))
        except ProtocolError as exc:  # a stored file edited since it was saved
            problems += [value_problem(("body", "protocol"), name, f"protocol {name}: {e}")
                         for e in exc.errors]
        else:
            if sum(stored.schedule.count(k) for k in ("trial", "twitch", "tetanus")) == 0:
                problems.append(value_problem(  # a calibration alone is a run: it has contractions
                    ("body", "protocol"), name,
                    "the protocol has no trial or contraction to run (only rests)"))
    return checked.trial, stored, problems


def _judge(request: Request, body: dict[str, Any]) -> list[Problem]:
    return _check(body, request.app.state.supervisor, request.app.state.protocols)[2]


@router.post("/trials", status_code=201, response_model=TrialCreated, dependencies=MUTATING,
             responses=refusals(*MUTATING_REFUSALS, 409, 413, 422, 503))
@judged_by(_judge)
async def start_trial(req: TrialRequest, sup: Sup,
                       store: Annotated[ProtocolStore, Depends(protocol_store)]) -> TrialCreated:
    """Start a trial now (fields not given keep the loop's current parameters), or queue a
    protocol's trials and run them in order."""
    trial, stored, problems = _check(req.model_dump(exclude_unset=True), sup, store)
    refuse(problems)
    await sup.ready_for_start()
    if stored is not None:
        run_id, ids = sup.start_protocol(stored.schedule)
        return TrialCreated(id=ids[0], status=RecordStatus.QUEUED, protocol_run_id=run_id,
                            trial_ids=ids)
    assert trial is not None  # no protocol and no problem: the trial
    trial_id, tick = await sup.start_trial(trial)
    return TrialCreated(id=trial_id, status=RecordStatus.RUNNING, tick=tick,
                        trial_ids=[trial_id])


@router.post("/trials/{trial_id}/stop", response_model=StopResult, dependencies=MUTATING,
             responses=refusals(*MUTATING_REFUSALS, 404, 409, 422, 503))
async def stop_trial(trial_id: TrialId, sup: Sup, reg: Reg) -> StopResult:
    """Stop a running trial (it ends ``aborted``) or drop a queued one; a trial of a protocol
    run going stops the whole run at once (its running trial, its queued ones); the answer says
    what it stopped."""
    _row(reg, trial_id)
    return stop_result(await sup.stop_trial(trial_id))


@router.get("/trials", response_model=TrialList, responses=refusals(422))
async def list_trials(
    reg: Reg,
    status_: Annotated[RecordStatus | None, Query(alias="status")] = None,
    protocol: Annotated[str | None, Query(max_length=80)] = None,
    protocol_run_id: Annotated[str | None, Query(pattern=RUN_ID_PATTERN,
                                                 max_length=RUN_ID_MAX_CHARS)] = None,
    since: Annotated[datetime | None, Query(description="created at or after (ISO 8601)")] = None,
    until: Annotated[datetime | None, Query(description="created before (ISO 8601)")] = None,
    limit: Annotated[int, Query(ge=1, le=500)] = 50,
    offset: Annotated[int, Query(ge=0, le=10**9)] = 0,
) -> TrialList:
    """Newest first."""
    page = reg.list(status=status_, protocol_name=protocol, protocol_run_id=protocol_run_id,
                    since=_iso(since), until=_iso(until), limit=limit, offset=offset)
    return TrialList(trials=[trial_out(r) for r in page.trials], total=page.total, limit=limit,
                     offset=offset)


def _iso(value: datetime | None) -> str | None:
    if value is None:
        return None
    if value.tzinfo is None:
        return value.isoformat(timespec="milliseconds") + "+00:00"
    return value.astimezone(UTC).isoformat(timespec="milliseconds")


@router.get("/trials/{trial_id}", response_model=TrialOut, responses=refusals(404, 422))
async def get_trial(
    trial_id: TrialId, reg: Reg, sup: Sup,
    wait_s: Annotated[float, Query(ge=0.0, le=300.0, description=(
        "wait up to this long for a queued or running trial to finish (and its metrics)"))] = 0.0,
) -> TrialOut:
    """Parameters, metrics, events and status of one trial."""
    row = _row(reg, trial_id)
    if wait_s > 0 and row["status"] in UNFINISHED:
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(wait_s):
                await sup.wait_trial(trial_id)
        row = _row(reg, trial_id)
    return trial_out(row)


@router.get("/trials/{trial_id}/mcap", response_class=FileResponse,
            responses={200: {"content": {"application/octet-stream": {}}},
                       **refusals(404, 422)})
def get_trial_mcap(trial_id: TrialId, reg: Reg, request: Request) -> FileResponse:
    """The trial's MCAP file (only files inside the data directory are ever served)."""
    row = _row(reg, trial_id)
    data_dir = Path(request.app.state.settings.data_dir).resolve()
    path = Path(row["mcap_path"] or "").resolve() if row["mcap_path"] else None
    if path is None or not path.is_relative_to(data_dir) or not path.is_file():
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"trial {trial_id} has no MCAP file")
    return FileResponse(path, media_type="application/octet-stream",
                        filename=f"{trial_id}.mcap")
