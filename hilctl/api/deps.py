"""Shared route dependencies: the service's objects, and what a mutating call must pass."""

from __future__ import annotations

from fastapi import Depends, Request

from hilctl.api.auth import require_token
from hilctl.api.protocol_store import ProtocolStore
from hilctl.api.ratelimit import rate_limited
from hilctl.api.supervisor import Supervisor
from hilctl.registry import Registry

#: Every mutating call: the token first (nothing is looked at without it), then the rate limit.
MUTATING = [Depends(require_token), Depends(rate_limited)]
#: E-stop: authenticated, never rate-limited.
ESTOP = [Depends(require_token)]


async def supervisor(request: Request) -> Supervisor:
    return request.app.state.supervisor


async def registry(request: Request) -> Registry:
    return request.app.state.registry


async def protocol_store(request: Request) -> ProtocolStore:
    return request.app.state.protocols
