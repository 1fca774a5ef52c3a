"""WebSocket ``/telemetry``: decimated ticks in batches; a slow client only loses its own samples.

The client picks its rate with ``?rate_hz=`` (default 100, at most 500). Reading needs no token
(as every GET); each batch says how many samples this client has lost so far (``dropped``) and
how many the ring reader lost to the loop (``ring_lost``).

A browser sends its page's ``Origin`` with the handshake and lets any page open a socket to any
host, so a foreign page could read the rig's telemetry through the operator's browser. Only the
service's own origin (its bound address and port, see :func:`own_host`), the configured CORS
origins and clients that send no ``Origin`` (scripts, not browsers) are accepted; others are
refused (403).
"""

from __future__ import annotations

import contextlib
import ipaddress
import socket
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
    settings = websocket.app.state.settings
    if origin in settings.cors_origins:
        return True
    parts = urlsplit(origin.lower())
    if parts.scheme not in ("http", "https") or parts.hostname is None:
        return False
    try:
        port = parts.port or (443 if parts.scheme == "https" else 80)
    except ValueError:  # a port that is no number
        return False
    return port == settings.port and own_host(parts.hostname, settings.host,
                                              websocket.headers.get("host", ""))


_LOOPBACK = frozenset({"127.0.0.1", "localhost", "::1"})
_ANY = frozenset({"0.0.0.0", "::", ""})


def own_host(name: str, bound: str, host_header: str) -> bool:
    """Is ``name`` (an Origin's host) a name of this service, bound to ``bound``?

    Not the request's ``Host`` alone: a page of evil.example that re-points its name at this
    machine (DNS rebinding) sends ``Host`` and ``Origin`` both of evil.example. On loopback the
    service's names are the loopback ones; on a given address, that address; bound to every
    address, those, the machine's own names, and an address the client dialled (the ``Host``
    is then an address, which no rebinding name can be).
    """
    bound = bound.strip("[]").lower()
    if bound in _LOOPBACK:
        return name in _LOOPBACK
    if bound not in _ANY:
        return name == bound
    if name in _LOOPBACK or name in {socket.gethostname().lower(), socket.getfqdn().lower()}:
        return True
    dialled = urlsplit(f"//{host_header.lower()}").hostname
    try:
        ipaddress.ip_address(name)
    except ValueError:
        return False
    return name == dialled
