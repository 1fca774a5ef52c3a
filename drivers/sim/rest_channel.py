"""rig-sim's rest channel: how a time-scaled protocol rest reaches the simulated preparation.

A simulator feature with no bench counterpart. ``hilctl protocol run --rig sim --time-scale K``
waits a rest of R seconds out in R/K of wall-clock time, during which rig-sim's preparation
recovers on its own clock for R/K only; a bench's tissue cannot be told otherwise, but a
simulated one can. Started with ``--rests-on-stdin``, rig-sim reads JSON lines on its standard
input, ``{"rest_s": S}``, lets S more seconds pass for its preparation at the next tick
(:meth:`hilctl.drivers.sim.plant.Plant.rest`: the fatigue recovers in closed form, no tick is
run) and answers on its standard output ``{"rested_s": S}`` once it has. The wire protocols
(CAN, the stimulator's serial frames) carry nothing of it: a trial on the simulated rig sees the
same links as on the bench.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
from typing import TextIO

#: The request's and the answer's one key.
REST_KEY, RESTED_KEY = "rest_s", "rested_s"


def rest_request(duration_s: float) -> bytes:
    """The line that asks rig-sim's preparation to rest ``duration_s`` more."""
    return (json.dumps({REST_KEY: duration_s}) + "\n").encode()


class RestChannel:
    """The rig end: non-blocking reads of requests on ``fd``, answers on ``out``."""

    def __init__(self, fd: int, out: TextIO) -> None:
        self._fd = fd
        self._out = out
        self._buf = b""
        self.closed = False
        os.set_blocking(fd, False)

    def poll(self) -> list[float]:
        """The rests asked for since the last poll, in seconds; a malformed line is ignored
        (answered with ``rested_s`` 0, so that the host does not wait for it)."""
        if self.closed:
            return []
        try:
            data = os.read(self._fd, 4096)
        except BlockingIOError:
            return []
        if not data:  # the host closed its end: no more rests, the rig runs on
            self.closed = True
            return []
        self._buf += data
        *lines, self._buf = self._buf.split(b"\n")
        rests = []
        for line in lines:
            try:
                value = float(json.loads(line)[REST_KEY])
            except (ValueError, KeyError, TypeError):
                value = 0.0
            rests.append(value if value > 0.0 and math.isfinite(value) else 0.0)
        return rests

    def answer(self, rested_s: float) -> None:
        with contextlib.suppress(OSError):  # the host is gone: nobody waits for the answer
            self._out.write(json.dumps({RESTED_KEY: rested_s}) + "\n")
            self._out.flush()
