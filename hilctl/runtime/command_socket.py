"""The loop's command channel: newline-delimited JSON over a Unix stream socket.

The api process (or a script) sends one request per line and gets one answer per line
(docs/reference/loop-commands.md). The loop polls the socket only in the slack of a tick, never
blocking: accepting, reading and answering are all non-blocking, a line is handled only when
``budget_ns`` remains before the next deadline, and a change is *applied* at the next tick
boundary, where the answer is sent with the tick it took effect.
"""

from __future__ import annotations

import contextlib
import json
import os
import select
import socket
from collections.abc import Callable
from pathlib import Path

from hilctl.output_paths import claim_socket
from hilctl.runtime.rt import monotonic_ns

_MAX_LINE = 64 * 1024
_MIN_BUDGET_NS = 150_000  # leave the next tick this much room

Handler = Callable[[dict, Callable[[dict], None]], None]


class _Client:
    __slots__ = ("buf", "sock")

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.buf = b""

    def send(self, message: dict) -> None:
        with contextlib.suppress(OSError):
            self.sock.sendall((json.dumps(message) + "\n").encode())


class CommandServer:
    """Non-blocking Unix-socket server; ``poll(budget_ns)`` handles what fits in the budget."""

    def __init__(self, path: str | Path, handler: Handler) -> None:
        self.path = Path(path)
        claim_socket(self.path)  # only a stale socket is ever removed
        self._listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self._listener.bind(str(self.path))
        os.chmod(self.path, 0o600)
        self._listener.listen(8)
        self._listener.setblocking(False)
        self._clients: list[_Client] = []
        self._handler = handler

    def poll(self, budget_ns: int) -> None:
        if budget_ns < _MIN_BUDGET_NS:
            return
        end = monotonic_ns() + budget_ns - _MIN_BUDGET_NS
        with contextlib.suppress(BlockingIOError):
            sock, _ = self._listener.accept()
            sock.setblocking(False)
            self._clients.append(_Client(sock))
        for client in list(self._clients):
            if monotonic_ns() >= end:
                return
            try:
                data = client.sock.recv(65536)
            except BlockingIOError:
                continue
            except OSError:
                data = b""
            if not data:
                self._drop(client)
                continue
            client.buf += data
            if len(client.buf) > _MAX_LINE and b"\n" not in client.buf:
                client.send({"ok": False, "error": f"request longer than {_MAX_LINE} bytes"})
                self._drop(client)
                continue
            while b"\n" in client.buf:
                line, client.buf = client.buf.split(b"\n", 1)
                self._dispatch(client, line)

    def wait(self, timeout_s: float) -> None:
        """Block until a connection or a request arrives, or ``timeout_s`` passes (idle only)."""
        with contextlib.suppress(InterruptedError):
            select.select([self._listener, *(c.sock for c in self._clients)], [], [], timeout_s)

    def _dispatch(self, client: _Client, line: bytes) -> None:
        try:
            request = json.loads(line)
            if not isinstance(request, dict):
                raise ValueError("a request is a JSON object")
        except ValueError as exc:
            client.send({"ok": False, "error": f"bad request: {exc}"})
            return
        rid = request.get("id")

        def answer(message: dict) -> None:
            client.send({"id": rid, **message})

        try:
            self._handler(request, answer)
        except Exception as exc:  # a bad command must never take the loop down
            answer({"ok": False, "error": str(exc)})

    def _drop(self, client: _Client) -> None:
        self._clients.remove(client)
        client.sock.close()

    def close(self) -> None:
        for client in list(self._clients):
            self._drop(client)
        self._listener.close()
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()


def request(path: str | Path, message: dict, timeout_s: float = 5.0) -> dict:
    """Send one request and wait for its answer (a client for scripts and tests)."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
        sock.settimeout(timeout_s)
        sock.connect(str(path))
        sock.sendall((json.dumps(message) + "\n").encode())
        buf = b""
        while b"\n" not in buf:
            chunk = sock.recv(65536)
            if not chunk:
                raise ConnectionError("the loop closed the command channel")
            buf += chunk
        return json.loads(buf.split(b"\n", 1)[0])
