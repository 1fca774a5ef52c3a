"""WebSocket ``/telemetry``: decimated ticks in batches; a slow client only loses its own samples.

The client picks its rate with ``?rate_hz=`` (default 100, at most 500). Reading needs no token
(as every GET); each batch says how many samples this client has lost so far (``dropped``) and
how many the ring reader lost to the loop (``ring_lost``).
"""

from __future__ import annotations

import contextlib

from fastapi import APIRouter, Query, WebSocket, WebSocketDisconnect

from hilctl.api.telemetry_hub import DEFAULT_HZ, MAX_HZ, STREAM_FIELDS, TICK_HZ, TelemetryHub

router = APIRouter(tags=["telemetry"])


@router.websocket("/telemetry")
async def telemetry(websocket: WebSocket,
                    rate_hz: int = Query(DEFAULT_HZ, ge=1, le=MAX_HZ)) -> None:
    hub: TelemetryHub = websocket.app.state.telemetry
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
