"""Limits every request meets before any route: body size, and security headers on answers.

A pure ASGI middleware (not ``BaseHTTPMiddleware``) so that it adds no task per request and can
refuse an oversized body while it streams in, before it is buffered.
"""

from __future__ import annotations

import json
from typing import Any

Scope = dict[str, Any]

_COMMON = [
    (b"x-content-type-options", b"nosniff"),
    (b"x-frame-options", b"DENY"),
    (b"referrer-policy", b"no-referrer"),
]
_CSP = (b"default-src 'self'; connect-src 'self' ws: wss:; img-src 'self' data:; "
        b"style-src 'self' 'unsafe-inline'; frame-ancestors 'none'")
#: Swagger UI starts itself from an inline script; its code is still only the vendored bundle.
_DOCS_CSP = _CSP + b"; script-src 'self' 'unsafe-inline'"
_HEADERS = [*_COMMON, (b"content-security-policy", _CSP)]
_DOCS_HEADERS = [*_COMMON, (b"content-security-policy", _DOCS_CSP)]
DOCS_PATH = "/docs"


class BodyTooLarge(Exception):
    pass


class Guard:
    def __init__(self, app: Any, max_body_bytes: int) -> None:
        self.app = app
        self.max_body_bytes = max_body_bytes

    async def __call__(self, scope: Scope, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        limit = self.max_body_bytes
        length = dict(scope["headers"]).get(b"content-length")
        if length is not None and (not length.isdigit() or int(length) > limit):
            await _refuse(send, limit)
            return
        received = 0
        started = False
        headers = _DOCS_HEADERS if scope["path"] == DOCS_PATH else _HEADERS

        async def limited_receive() -> dict[str, Any]:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > limit:
                    raise BodyTooLarge
            return message

        async def send_with_headers(message: dict[str, Any]) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
                message = {**message, "headers": [*message.get("headers", []), *headers]}
            await send(message)

        try:
            await self.app(scope, limited_receive, send_with_headers)
        except BodyTooLarge:
            if not started:
                await _refuse(send, limit)


async def _refuse(send: Any, limit: int) -> None:
    text = f"request body: larger than the limit of {limit} bytes"
    body = json.dumps({"detail": text, "message": text}).encode()
    await send({"type": "http.response.start", "status": 413,
                "headers": [(b"content-type", b"application/json"),
                            (b"content-length", str(len(body)).encode()), *_HEADERS]})
    await send({"type": "http.response.body", "body": body})
