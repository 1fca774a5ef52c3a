"""The api side of the loop's command channel (LOOP_PROTOCOL: JSON lines over a Unix socket).

One connection, many requests in flight: each request carries an id and a reader task hands each
response to the request waiting for it. Every request has a timeout, so a stuck loop makes the api
answer 503/504 instead of hanging; the loop itself never waits for us.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from hilctl.api.loop_process import LoopProcess

_LINE_LIMIT = 1 << 20


class LoopUnavailable(Exception):
    """The loop cannot be reached (not started, crashed, or not answering in time)."""


class LoopRefused(Exception):
    """The loop answered ``ok: false``; the message is the loop's own (it names the field)."""


class LoopClient:
    def __init__(self, socket_path: str | Path, timeout_s: float = 2.0) -> None:
        self.socket_path = Path(socket_path)
        self.timeout_s = timeout_s
        self._ids = itertools.count(1)
        self._pending: dict[int, asyncio.Future[dict[str, Any]]] = {}
        self._writer: asyncio.StreamWriter | None = None
        self._reader_task: asyncio.Task[None] | None = None
        self._connect_lock = asyncio.Lock()
        #: The loop process behind the socket when this service started it (set by
        #: :meth:`LoopProcess.start`); None when the service attached to a loop it does not own.
        self.process: LoopProcess | None = None

    @property
    def connected(self) -> bool:
        return self._writer is not None and not self._writer.is_closing()

    async def request(self, op: str, timeout_s: float | None = None,
                      **fields: Any) -> dict[str, Any]:
        """Send one request and return the loop's answer; raise on refusal or no answer."""
        timeout_s = self.timeout_s if timeout_s is None else timeout_s
        writer = await self._connection()
        req_id = next(self._ids)
        future: asyncio.Future[dict[str, Any]] = asyncio.get_running_loop().create_future()
        self._pending[req_id] = future
        try:
            writer.write(json.dumps({"id": req_id, "op": op, **fields}).encode() + b"\n")
            await asyncio.wait_for(writer.drain(), timeout_s)
            answer = await asyncio.wait_for(future, timeout_s)
        except TimeoutError as exc:
            raise LoopUnavailable(f"loop did not answer {op!r} within {timeout_s:g} s") from exc
        except (ConnectionError, OSError) as exc:
            await self._drop(exc)
            raise LoopUnavailable(f"loop connection lost during {op!r}: {exc}") from exc
        finally:
            self._pending.pop(req_id, None)
        if not answer.get("ok"):
            raise LoopRefused(str(answer.get("error") or f"loop refused {op!r}"))
        return answer

    async def _connection(self) -> asyncio.StreamWriter:
        async with self._connect_lock:
            if self.connected:
                return self._writer  # type: ignore[return-value]
            try:
                reader, writer = await asyncio.wait_for(
                    asyncio.open_unix_connection(self.socket_path, limit=_LINE_LIMIT),
                    self.timeout_s)
            except (OSError, TimeoutError) as exc:
                raise LoopUnavailable(f"loop not reachable at {self.socket_path}: "
                                      f"{getattr(exc, 'strerror', None) or exc!r}") from exc
            self._writer = writer
            self._reader_task = asyncio.create_task(self._read(reader))
            return writer

    async def _read(self, reader: asyncio.StreamReader) -> None:
        try:
            while line := await reader.readline():
                try:
                    answer = json.loads(line)
                except json.JSONDecodeError:
                    continue  # not ours to repair; the waiting request times out
                future = (self._pending.get(answer["id"])
                          if isinstance(answer, dict) and "id" in answer else None)
                if future is not None and not future.done():
                    future.set_result(answer)
            await self._drop(ConnectionResetError("loop closed the connection"))
        except (ConnectionError, OSError, ValueError) as exc:
            await self._drop(exc)

    async def _drop(self, exc: BaseException) -> None:
        writer, self._writer = self._writer, None
        for future in self._pending.values():
            if not future.done():
                future.set_exception(ConnectionResetError(str(exc)))
        if writer is not None:
            writer.close()
            with contextlib.suppress(Exception):
                await writer.wait_closed()

    async def close(self) -> None:
        task, self._reader_task = self._reader_task, None
        await self._drop(ConnectionResetError("client closed"))
        if task is not None and task is not asyncio.current_task():
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
