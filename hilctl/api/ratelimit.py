"""A token bucket per client for mutating calls, so a runaway script cannot flood the loop's
command channel. E-stop never goes through it."""

from __future__ import annotations

import time

from fastapi import HTTPException, Request, status

_MAX_CLIENTS = 4096


class RateLimiter:
    def __init__(self, per_s: float, burst: int) -> None:
        self.per_s = per_s
        self.burst = burst
        self._buckets: dict[str, tuple[float, float]] = {}  # client -> (tokens, last time)

    def allow(self, client: str) -> bool:
        now = time.monotonic()
        tokens, last = self._buckets.get(client, (float(self.burst), now))
        tokens = min(self.burst, tokens + (now - last) * self.per_s)
        if len(self._buckets) >= _MAX_CLIENTS and client not in self._buckets:
            self._buckets.clear()  # bounded memory; forgetting buckets only lets clients in
        if tokens < 1.0:
            self._buckets[client] = (tokens, now)
            return False
        self._buckets[client] = (tokens - 1.0, now)
        return True


async def rate_limited(request: Request) -> None:
    limiter: RateLimiter = request.app.state.rate_limiter
    client = request.client.host if request.client else "unknown"
    if not limiter.allow(client):
        raise HTTPException(status.HTTP_429_TOO_MANY_REQUESTS,
                            f"more than {limiter.per_s:g} mutating calls per second",
                            headers={"Retry-After": "1"})
