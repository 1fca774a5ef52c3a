"""Protocol files: the shipped library (read-only) and the operator's own, validated on write."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, HTTPException, Path, Response, status

from hilctl.api.deps import MUTATING, protocol_store
from hilctl.api.models import (
    MUTATING_REFUSALS,
    PROTOCOL_NAME_PATTERN,
    ProtocolDetail,
    ProtocolSummary,
    ProtocolUpload,
    refusals,
)
from hilctl.api.protocol_store import (
    ProtocolExists,
    ProtocolNotFound,
    ProtocolReadOnly,
    ProtocolStore,
)

router = APIRouter(tags=["protocols"])
Store = Annotated[ProtocolStore, Depends(protocol_store)]
Name = Annotated[str, Path(pattern=PROTOCOL_NAME_PATTERN, max_length=80)]


def _get(store: ProtocolStore, name: str):
    try:
        return store.get(name)
    except ProtocolNotFound as exc:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no protocol {name}") from exc


@router.get("/protocols", response_model=list[ProtocolSummary])
def list_protocols(store: Store) -> list[dict]:
    return [p.summary() for p in store.list()]


@router.post("/protocols", status_code=201, response_model=ProtocolDetail,
             dependencies=MUTATING, responses=refusals(*MUTATING_REFUSALS, 409, 413, 422))
def create_protocol(body: ProtocolUpload, store: Store) -> dict:
    """Validated against the protocol schema, the model's ranges and the rig's limits."""
    try:
        return store.save(body.yaml, create=True).detail()
    except ProtocolExists as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from exc
    except ProtocolReadOnly as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from exc


@router.get("/protocols/{name}", response_model=ProtocolDetail, responses=refusals(404, 422))
def get_protocol(name: Name, store: Store) -> dict:
    return _get(store, name).detail()


@router.put("/protocols/{name}", response_model=ProtocolDetail, dependencies=MUTATING,
            responses=refusals(*MUTATING_REFUSALS, 409, 413, 422))
def replace_protocol(name: Name, body: ProtocolUpload, store: Store) -> dict:
    try:
        return store.save(body.yaml, name, create=False).detail()
    except ProtocolReadOnly as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from exc


@router.delete("/protocols/{name}", status_code=204, dependencies=MUTATING,
               responses=refusals(*MUTATING_REFUSALS, 404, 409, 422))
def delete_protocol(name: Name, store: Store) -> Response:
    try:
        store.delete(name)
    except ProtocolNotFound as exc:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no protocol {name}") from exc
    except ProtocolReadOnly as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from exc
    return Response(status_code=204)
