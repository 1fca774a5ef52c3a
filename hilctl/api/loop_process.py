"""The loop as a child of the service: start it, wait until it answers, stop it cleanly."""

from __future__ import annotations

import asyncio
import contextlib
import subprocess
import time

from hilctl.api.loop_client import LoopClient, LoopRefused, LoopUnavailable
from hilctl.errors import UserError

_READY_TIMEOUT_S = 60.0
_STOP_TIMEOUT_S = 10.0


class LoopProcess:
    def __init__(self, command: list[str]) -> None:
        self.command = command
        self.process: subprocess.Popen[bytes] | None = None

    @property
    def alive(self) -> bool:
        return self.process is not None and self.process.poll() is None

    async def start(self, client: LoopClient) -> None:
        """Start the loop and return once it answers ``status``; UserError if it exits first."""
        self.process = subprocess.Popen(self.command, stdin=subprocess.DEVNULL)
        deadline = time.monotonic() + _READY_TIMEOUT_S
        delay = 0.02
        while True:
            if not self.alive:
                raise UserError(f"the loop exited with status {self.process.returncode} during "
                                f"start: {' '.join(self.command)}")
            try:
                await client.request("status")
                return
            except (LoopUnavailable, LoopRefused):
                if time.monotonic() > deadline:
                    await self.stop(client)
                    raise UserError(f"the loop did not answer within {_READY_TIMEOUT_S:g} s: "
                                    f"{' '.join(self.command)}") from None
            await asyncio.sleep(delay)  # waiting for another process to bind its socket
            delay = min(delay * 2, 0.5)

    async def stop(self, client: LoopClient) -> None:
        """Ask the loop to shut down (it makes the rig safe), then terminate, then kill."""
        if self.process is None:
            return
        if self.alive:
            with contextlib.suppress(LoopUnavailable, LoopRefused):
                await client.request("shutdown")
        for signal_it in (lambda: None, self.process.terminate, self.process.kill):
            if not self.alive:
                break
            signal_it()
            with contextlib.suppress(subprocess.TimeoutExpired):
                await asyncio.to_thread(self.process.wait, _STOP_TIMEOUT_S)
