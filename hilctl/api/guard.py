"""What every request meets before any route: the token of a mutating call, the body's size, and
security headers on answers.

A pure ASGI middleware (not ``BaseHTTPMiddleware``) so that it adds no task per request and
answers before a body is read. The order is the point: a mutating call without the token is a
401 whatever its body (FastAPI parses the body before a route's dependencies run, so a
malformed one was a 422 to anyone); a body over the limit is a 413 by its ``Content-Length``,
or, sent chunked, once that many bytes have come (FastAPI would have made the error inside its
reading a 400).
"""

from __future__ import annotations

import json
from collections.abc import Awaitable, Callable
from typing import Any

from hilctl.api.auth import token_refusal

Scope = dict[str, Any]
Message = dict[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]

_COMMON = [
    (b"x-content-type-options", b"nosniff"),
    (b"x-frame-options", b"DENY"),
    (b"referrer-policy", b"no-referrer"),
]
_CSP = (b"default-src 'self'; connect-src 'self' ws: wss:; img-src 'self' data:; "
        b"style-src 'self' 'unsafe-inline'; frame-ancestors 'none'")
#: Swagger UI starts itself from an inline script; its code is still only the vendored bundle.
_DOCS_CSP = _CSP + b"; script-src 'self' 'unsafe-inline'"
SECURITY_HEADERS = [*_COMMON, (b"content-security-policy", _CSP)]
_DOCS_HEADERS = [*_COMMON, (b"content-security-policy", _DOCS_CSP)]
DOCS_PATH = "/docs"
#: The calls that change something: each needs the token (docs/guide/service.md#security).
_MUTATING_METHODS = frozenset({"POST", "PUT", "PATCH", "DELETE"})


class Guard:
    def __init__(self, app: Any, max_body_bytes: int, token: str, api_prefix: str) -> None:
        self.app = app
        self.max_body_bytes = max_body_bytes
        self.token = token
        self.api_prefix = api_prefix.rstrip("/") + "/"

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = dict(scope["headers"])
        if scope["method"] in _MUTATING_METHODS and scope["path"].startswith(self.api_prefix):
            auth = headers.get(b"authorization")
            why = token_refusal(None if auth is None else auth.decode("latin-1"), self.token)
            if why is not None:
                await refuse(send, 401, why, [(b"www-authenticate", b"Bearer")])
                return
        limit = self.max_body_bytes
        too_large = f"request body: larger than the limit of {limit} bytes"
        length = headers.get(b"content-length")
        if length is not None and (not length.isdigit() or int(length) > limit):
            await refuse(send, 413, too_large)
            return
        if length is None and b"chunked" in headers.get(b"transfer-encoding", b"").lower():
            body = await _read_body(receive, limit)
            if body is None:
                await refuse(send, 413, too_large)
                return
            receive = _replay(body, receive)
        page_headers = _DOCS_HEADERS if scope["path"] == DOCS_PATH else SECURITY_HEADERS

        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                message = {**message, "headers": [*message.get("headers", []), *page_headers]}
            await send(message)

        await self.app(scope, receive, send_with_headers)


async def _read_body(receive: Receive, limit: int) -> bytes | None:
    """A chunked body whole, or None as soon as it passes ``limit`` bytes."""
    chunks, size = [], 0
    while True:
        message = await receive()
        if message["type"] != "http.request":  # the client went away: nothing to answer
            return b""
        chunk = message.get("body", b"")
        size += len(chunk)
        if size > limit:
            return None
        chunks.append(chunk)
        if not message.get("more_body", False):
            return b"".join(chunks)


def _replay(body: bytes, receive: Receive) -> Receive:
    """The app's ``receive``: the body read already, then what the server says next."""
    sent = False

    async def replay() -> Message:
        nonlocal sent
        if sent:
            return await receive()
        sent = True
        return {"type": "http.request", "body": body, "more_body": False}

    return replay


def refusal_body(message: str) -> bytes:
    """Every refusal's JSON: a readable ``message``, and FastAPI's ``detail`` beside it."""
    return json.dumps({"detail": message, "message": message}).encode()


async def refuse(send: Send, status: int, message: str,
                 extra: list[tuple[bytes, bytes]] | None = None) -> None:
    body = refusal_body(message)
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"),
                            (b"content-length", str(len(body)).encode()), *(extra or []),
                            *SECURITY_HEADERS]})
    await send({"type": "http.response.body", "body": body})
