"""A real ``hilctl serve`` on a free loopback port, for the API tests (no in-process client).

The server is a child process; readiness is the line uvicorn prints once the lifespan (registry,
loop start, recovery) has completed and the socket is bound — an event, not a sleep.
"""

from __future__ import annotations

import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path

import httpx

TOKEN = "test-token-0123456789abcdef"
READY_TIMEOUT_S = 90.0  # a failure guard only; start-up takes a second or two
GUARD_S = 120.0  # a failure guard only: how long a trial's end or a loop's state may take
#: Only paces the polling: /status is a cache the service refreshes every 0.1 s, and a busy poll
#: would take the CPU from the loop and rig-sim. Pass or fail never depends on it.
_POLL_PACE_S = 0.1


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def loop_available() -> bool:
    """True once the lead's ``hilctl loop`` command exists."""
    from hilctl.cli import build_parser

    parser = build_parser()
    subparsers = next(a for a in parser._actions if a.dest == "command")
    return "loop" in subparsers.choices


class Server:
    def __init__(self, data_dir: Path, *, sim: bool = False, token: str | None = TOKEN,
                 env: dict[str, str] | None = None, args: Sequence[str] = ()) -> None:
        self.data_dir = data_dir
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.api = self.url + "/api/v1"
        self.token = token
        self.sim = sim
        self.args = list(args)  # more ``hilctl serve`` flags
        self.env = {**os.environ, **(env or {})}
        self.env.pop("HILCTL_API_TOKEN", None)
        if token is not None:
            self.env["HILCTL_API_TOKEN"] = token
        self.stdout: list[str] = []
        self.stderr: list[str] = []
        self.process: subprocess.Popen[str] | None = None

    @property
    def auth(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.token}"}

    def start(self) -> Server:
        cmd = [sys.executable, "-m", "hilctl.cli", "serve", "--port", str(self.port),
               "--data-dir", str(self.data_dir),
               # tests check behaviour, not timing: a noisy shared machine must not fault trials
               *(["--sim", "--overrun-policy", "skip", "--sample-timeout-ticks", "4000"]
                 if self.sim else []), *self.args]
        self.process = subprocess.Popen(cmd, env=self.env, stdout=subprocess.PIPE,
                                        stderr=subprocess.PIPE, text=True)
        ready: queue.Queue[bool] = queue.Queue()
        threading.Thread(target=self._pump, args=(self.process.stdout, self.stdout, None),
                         daemon=True).start()
        threading.Thread(target=self._pump, args=(self.process.stderr, self.stderr, ready),
                         daemon=True).start()
        try:
            ok = ready.get(timeout=READY_TIMEOUT_S)
        except queue.Empty:
            ok = False
        if not ok:
            self.stop()
            raise RuntimeError("hilctl serve did not start:\n" + "".join(self.stderr[-40:]))
        return self

    @staticmethod
    def _pump(stream, lines: list[str], ready: queue.Queue[bool] | None) -> None:
        for line in stream:
            lines.append(line)
            if ready is not None and "Uvicorn running on" in line:
                ready.put(True)
        if ready is not None:
            ready.put(False)  # the process ended (harmless after it was ready)

    def stop(self) -> int | None:
        if self.process is None:
            return None
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGINT)
            try:
                self.process.wait(30)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        return self.process.returncode

    def client(self, **kwargs) -> httpx.Client:
        return httpx.Client(**{"base_url": self.api, "timeout": 10.0, **kwargs})

    def __enter__(self) -> Server:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def status_until(c: httpx.Client, condition, what: str) -> dict:
    """Poll ``GET /status`` until ``condition(status)`` holds (the loop's state is another
    process's: there is no event to wait on)."""
    deadline = time.monotonic() + GUARD_S
    while time.monotonic() < deadline:
        status = c.get("/status").json()
        if condition(status):
            return status
        time.sleep(_POLL_PACE_S)
    raise AssertionError(f"no {what} within {GUARD_S:g} s; last status: {status}")
