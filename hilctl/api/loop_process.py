"""The loop as a child of the service: start it, wait until it answers, stop it, start it again.

The loop runs in a process group of its own, so the recorder it starts for each trial can be
found and stopped even after the loop itself was killed; rig-sim (``--sim``) runs in a session
of its own and ends with the loop (:func:`hilctl.children.die_with_parent`), as the loop ends
with the service, even a SIGKILLed one: nothing of a dead loop outlives it. Because of that
group, a Ctrl-C at the terminal reaches only the service, which then asks the loop to shut down
(the loop makes the rig safe).
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import signal
import subprocess
import time
from collections import deque
from collections.abc import Callable, Collection
from enum import StrEnum

from hilctl.api.loop_client import LoopClient, LoopRefused, LoopUnavailable
from hilctl.children import child_env
from hilctl.errors import UserError
from hilctl.procfs import processes


class LoopProcessState(StrEnum):
    """The loop process as the service sees it (the loop's own lifecycle is
    :class:`hilctl.runtime.status.LoopState`)."""

    UP = "up"  # it answers
    RESTARTING = "restarting"  # it exited and is being started again
    DOWN = "down"  # not answering, and no restart pending


_READY_TIMEOUT_S = 60.0
_STOP_TIMEOUT_S = 10.0
_POLL_S = 0.05  # how often another process's exit is looked for (there is no event for it)


class LoopProcess:
    def __init__(self, command: list[str], pass_fds: tuple[int, ...] = ()) -> None:
        self.command = command
        self.pass_fds = pass_fds  # the data directory's lock, held by the service
        self.process: subprocess.Popen[bytes] | None = None

    @property
    def alive(self) -> bool:
        return self.process is not None and self.process.poll() is None

    @property
    def pid(self) -> int | None:
        return None if self.process is None else self.process.pid

    @property
    def exited(self) -> bool:
        """It was started and has ended (by itself: a crash, a signal, an exit)."""
        return self.process is not None and self.process.poll() is not None

    @property
    def exit_reason(self) -> str | None:
        """``killed by SIGKILL`` or ``exit status 1``; None while it runs (or never ran)."""
        code = None if self.process is None else self.process.poll()
        if code is None:
            return None
        if code < 0:
            with contextlib.suppress(ValueError):
                return f"killed by {signal.Signals(-code).name}"
            return f"killed by signal {-code}"
        return f"exit status {code}"

    async def start(self, client: LoopClient) -> None:
        """Start the loop and return once it answers ``status``; UserError if it exits first.

        ``client.process`` is set to this object: the supervisor tells from it a dead loop from
        a slow one, and starts it again.
        """
        self.process = subprocess.Popen(self.command, stdin=subprocess.DEVNULL, process_group=0,
                                        env=child_env(),  # it ends with us: die_with_parent
                                        pass_fds=self.pass_fds)
        client.process = self
        deadline = time.monotonic() + _READY_TIMEOUT_S
        delay = 0.02
        while True:
            if not self.alive:
                reason = self.exit_reason
                await self.reap()
                raise UserError(f"the loop exited ({reason}) during start: "
                                f"{' '.join(self.command)}")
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
        """Ask the loop to shut down (it makes the rig safe), then terminate, then kill; then
        stop anything it left in its process group."""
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
        await self.reap()

    async def reap(self) -> None:
        """Stop what an ended loop left behind in its group (rig-sim, a recorder).

        SIGTERM first: a recorder then finishes its trial file and rig-sim closes its
        pseudo-terminals; SIGKILL for whatever is still there after the stop timeout.
        """
        if self.process is None or self.alive:
            return
        pgid = self.process.pid
        for signum in (signal.SIGTERM, signal.SIGKILL):
            if not group_members(pgid):
                return
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(pgid, signum)
            deadline = time.monotonic() + _STOP_TIMEOUT_S
            while group_members(pgid) and time.monotonic() < deadline:
                await asyncio.sleep(_POLL_S)


def group_members(pgid: int) -> list[int]:
    """The live (not zombie) processes of process group ``pgid``, from ``/proc``.

    Orphans of a killed loop are reparented away from us, so they cannot be waited for; a
    zombie no one reaps yet has ended and is not counted.
    """
    return [pid for pid, (state, _ppid, pgrp, *_) in processes()
            if int(pgrp) == pgid and state != "Z"]


def reap_orphans(keep: Collection[int]) -> list[int]:
    """Collect the exit status of our zombie children but those in ``keep``; their pids.

    As PID 1 (a container started without an init) the service is handed every orphan: a
    killed loop's rig-sim or recorder would stay a zombie for ever. The children a ``Popen``
    waits for itself are in ``keep``: their status is that ``Popen``'s to take.
    """
    me, reaped = os.getpid(), []
    for pid, (state, ppid, *_) in processes():
        if pid not in keep and state == "Z" and int(ppid) == me:
            with contextlib.suppress(ChildProcessError):
                os.waitpid(pid, os.WNOHANG)
                reaped.append(pid)
    return reaped


class RestartPolicy:
    """When to start a lost loop again: an exponential backoff, and at most ``max_restarts``
    within any ``window_s``.

    A loop that keeps dying has a cause (a rig fault, a bug) the operator must see: past the
    limit the service stops trying instead of hammering the rig with restarts.
    """

    def __init__(self, max_restarts: int, window_s: float, backoff_s: float,
                 backoff_max_s: float, clock: Callable[[], float] = time.monotonic) -> None:
        self.max_restarts = max_restarts
        self.window_s = window_s
        self.backoff_s = backoff_s
        self.backoff_max_s = backoff_max_s
        self._clock = clock
        self._attempts: deque[float] = deque()  # when each recent restart was (to be) made

    def next_delay(self) -> float | None:
        """The wait before the next restart, which is then counted; None: the limit is reached.

        The backoff doubles with every restart still inside the window, so a loop that was
        stable for a whole window is restarted after ``backoff_s`` again.
        """
        now = self._clock()
        while self._attempts and self._attempts[0] <= now - self.window_s:
            self._attempts.popleft()
        if len(self._attempts) >= self.max_restarts:
            return None
        delay = min(self.backoff_s * 2.0 ** len(self._attempts), self.backoff_max_s)
        self._attempts.append(now + delay)
        return delay
