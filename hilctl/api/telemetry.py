"""WebSocket ``/telemetry``: decimated ticks in batches; a slow client only loses its own samples.

The client picks its rate with ``?rate_hz=`` (default 100, at most 500). Reading needs no token
(as every GET); each batch says how many samples this client has lost so far (``dropped``) and
how many the ring reader lost to the loop (``ring_lost``).

A browser sends its page's ``Origin`` with the handshake and lets any page open a socket to any
host, so a foreign page could read the rig's telemetry through the operator's browser. Only the
service's own origin (the one the client dialled, as in ``Host``), the configured CORS origins and
clients that send no ``Origin`` (scripts, not browsers) are accepted; others are refused (403).
"""

from __future__ import annotations

import contextlib
from urllib.parse import urlsplit

from fastapi import APIRouter, Query, WebSocket, WebSocketDisconnect, status

from hilctl.api.telemetry_hub import DEFAULT_HZ, MAX_HZ, STREAM_FIELDS, TICK_HZ, TelemetryHub

router = APIRouter(tags=["telemetry"])


@router.websocket("/telemetry")
async def telemetry(websocket: WebSocket,
                    rate_hz: int = Query(DEFAULT_HZ, ge=1, le=MAX_HZ)) -> None:
    hub: TelemetryHub = websocket.app.state.telemetry
    if not origin_allowed(websocket):
        await websocket.close(code=status.WS_1008_POLICY_VIOLATION,
                              reason="foreign Origin: only the service's own page may connect")
        return
    await websocket.accept()
    sub = hub.subscribe(rate_hz)
    try:
        await websocket.send_json({"type": "hello", "rate_hz": TICK_HZ / sub.every,
                                   "fields": STREAM_FIELDS})
        while True:
            await websocket.send_json(await sub.queue.get())
    except (WebSocketDisconnect, RuntimeError):
        pass
    finally:
        hub.unsubscribe(sub)
        with contextlib.suppress(RuntimeError):
            await websocket.close()


def origin_allowed(websocket: WebSocket) -> bool:
    origin = websocket.headers.get("origin")
    if origin is None:
        return True
    if origin in websocket.app.state.settings.cors_origins:
        return True
    host = websocket.headers.get("host", "").lower()
    parts = urlsplit(origin.lower())
    return parts.scheme in ("http", "https") and bool(host) and parts.netloc == host
