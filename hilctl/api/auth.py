"""Bearer-token authentication for every mutating call.

The token comes from ``HILCTL_API_TOKEN`` or, when unset, from ``<data_dir>/api_token``, which is
generated at first start with mode 0600 (created exclusively, so it is never world-readable even
for an instant). Comparison is constant-time.
"""

from __future__ import annotations

import os
import secrets
from pathlib import Path
from typing import Annotated

from fastapi import Depends, HTTPException, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from hilctl.api.settings import Settings

_bearer = HTTPBearer(auto_error=False, description="HILCTL_API_TOKEN, or the generated token")


def ensure_token(settings: Settings) -> tuple[str, bool]:
    """The service's token and whether it was generated just now (to print it once)."""
    configured = settings.api_token.get_secret_value().strip() if settings.api_token else ""
    if configured:  # an empty HILCTL_API_TOKEN counts as unset, never as "no token needed"
        return configured, False
    path = settings.token_path
    try:
        return _read_token(path), False
    except FileNotFoundError:
        pass
    token = secrets.token_urlsafe(32)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:  # another process generated it first: use theirs
        return _read_token(path), False
    with os.fdopen(fd, "w") as f:
        f.write(token + "\n")
    return token, True


def _read_token(path: Path) -> str:
    token = path.read_text().strip()
    if not token:
        raise FileNotFoundError(path)
    return token


def token_refusal(authorization: str | None, expected: str) -> str | None:
    """Why a request with this ``Authorization`` header is refused (None: it carries the
    token). The one check, made by :class:`hilctl.api.guard.Guard` before a body is read and
    again by each mutating route's dependency."""
    scheme, _, given = (authorization or "").strip().partition(" ")
    if scheme.lower() != "bearer" or not given.strip():
        return "missing bearer token"
    if not (expected and secrets.compare_digest(given.strip().encode(), expected.encode())):
        return "wrong bearer token"
    return None


async def require_token(request: Request,
                        credentials: Annotated[HTTPAuthorizationCredentials | None,
                                               Depends(_bearer)]
                        ) -> None:
    """Refuse with 401 unless the request carries the service's bearer token (``credentials``
    names the scheme in the OpenAPI)."""
    why = token_refusal(request.headers.get("authorization"), request.app.state.token)
    if why is not None:
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, why,
                            headers={"WWW-Authenticate": "Bearer"})
