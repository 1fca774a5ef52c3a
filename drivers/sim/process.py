"""``hilctl rig-sim``: the simulated rig as its own process, on ptys or socket links, at 2 kHz.

It prints one JSON line naming its endpoints — exactly the ``can`` and ``stimulator`` sections of a
rig configuration — and then runs its own clock until SIGINT or SIGTERM. The clock uses absolute
deadlines and sleeps (no spinning: the emulator must leave the cores to the loop it is testing);
after a stall it re-phases instead of bursting ticks to catch up, as the loop itself does.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import sys
import time
from collections.abc import Callable
from typing import Literal, Protocol, TextIO

from hilctl.drivers.sim.emulator import TICK_S, RigEmulator
from hilctl.drivers.sim.faults import FaultSpec
from hilctl.drivers.sim.frame_link import FrameLink
from hilctl.drivers.sim.plant import PlantConfig
from hilctl.drivers.sim.ports import RigRunner, SlcanPort
from hilctl.drivers.sim.pty import Pty
from hilctl.drivers.sim.rest_channel import RestChannel
from hilctl.drivers.sim.socket_link import TcpLink, UnixLink
from hilctl.drivers.stimulator.frames import slowest_baudrate

log = logging.getLogger(__name__)

BITRATE = 1_000_000
#: Lateness (in ticks) after which the clock re-phases rather than catching up.
_REPHASE_TICKS = 20


_PARENT_CHECK_TICKS = 2000  # once a second
_REST_CHECK_TICKS = 20  # every 10 ms: a rest request waits at most that for its answer
#: ``--transport``: what carries each link (see docs/reference/rig-sim.md for the default's why).
Transport = Literal["pty", "tcp", "unix"]
TRANSPORTS: dict[Transport, type[FrameLink]] = {"pty": Pty, "tcp": TcpLink, "unix": UnixLink}
DEFAULT_TRANSPORT: Transport = "pty"


class KeepsAwake(Protocol):
    """Keeps a CPU from idling between ``resume`` and ``pause`` (hilctl.runtime.rt.CpuAwake)."""

    def resume(self) -> None: ...
    def pause(self) -> None: ...
    def close(self) -> None: ...


Handler = Callable[[int, object], None]


def serve(seed: int, faults: FaultSpec, plant: PlantConfig, out: TextIO = sys.stdout, *,
          die_with_parent: Callable[[Handler], None],
          keep_awake: Callable[[int], KeepsAwake] | None = None,
          transport: Transport = DEFAULT_TRANSPORT, rests_fd: int | None = None) -> int:
    """Run the rig until a signal or the parent's death (``die_with_parent`` asks the kernel to
    call the handler then), its links on ``transport`` (a key of :data:`TRANSPORTS`); with
    ``keep_awake``, its CPU is kept from idling while driven; with ``rests_fd``, protocol rests
    are read from that descriptor (:mod:`hilctl.drivers.sim.rest_channel`).
    The caller hands both in: they are the host's process controls, not the rig's."""
    stim_baudrate = slowest_baudrate(plant.f_max_pps)
    stopping = []

    def _stop(signum: int, _frame: object) -> None:
        stopping.append(signum)

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    die_with_parent(_stop)  # whoever started us died, even by SIGKILL: stop too
    link = TRANSPORTS[transport]
    can_port, stim_port = SlcanPort(link()), link()
    runner = RigRunner(RigEmulator(seed, plant, faults), can_port, stim_port)
    ready = {"can": {"interface": "slcan", "channel": can_port.link.path, "bitrate": BITRATE},
             "stimulator": {"port": stim_port.path, "baudrate": stim_baudrate}}
    out.write(json.dumps(ready) + "\n")
    out.flush()
    rests = RestChannel(rests_fd, out) if rests_fd is not None else None
    awake = _like_hardware(keep_awake)
    period_ns = round(TICK_S * 1e9)
    deadline = time.monotonic_ns()
    rephased = 0
    spinning = False  # the CPU kept awake while a master drives the rig (a trial)
    parent = os.getppid()
    try:
        while not stopping:
            if runner.emulator.ticks % _PARENT_CHECK_TICKS == 0 and os.getppid() != parent:
                break  # whoever started us is gone (killed): a rig nobody drives stops too
            deadline += period_ns
            now = time.monotonic_ns()
            if now < deadline:
                time.sleep((deadline - now) * 1e-9)
            elif now - deadline > _REPHASE_TICKS * period_ns:
                deadline, rephased = now, rephased + 1
            runner.tick()
            if rests is not None and runner.emulator.ticks % _REST_CHECK_TICKS == 0:
                for rest_s in rests.poll():
                    runner.emulator.plant.rest(rest_s)
                    rests.answer(rest_s)
            if awake is not None and runner.emulator.can_node.driven != spinning:
                spinning = not spinning
                if spinning:
                    awake.resume()
                else:
                    awake.pause()
    finally:
        runner.close()
        if awake is not None:
            awake.close()
    emu = runner.emulator
    log.info("stopped after %d ticks; frames sent %d, dropped %d; pulses %d; re-phased %d; "
             "%s frames dropped %d; faults %s", emu.ticks, emu.frames_sent, emu.frames_dropped,
             emu.plant.pulses_seen, rephased, transport,
             can_port.link.frames_dropped + stim_port.frames_dropped, faults)
    return 0


def _like_hardware(keep_awake: Callable[[int], KeepsAwake] | None, priority: int = 60
                   ) -> KeepsAwake | None:
    """Run like the rig's own controller, not like a background job: real-time priority below
    the loop's, on the first CPU (the loop takes the last), when the system allows it; with
    ``keep_awake``, that CPU kept from idling while a master drives the rig, so that the
    rig's clock wakes on time as hardware's does (an idle vCPU wakes late:
    :class:`hilctl.runtime.rt.CpuAwake`). Returns what keeps it awake (paused), to resume and
    close."""
    try:
        cpu = min(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cpu})
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError) as exc:
        log.warning("running at normal priority (%s)", exc)
        return None
    if keep_awake is None:
        return None
    try:
        awake = keep_awake(cpu)
    except OSError as exc:
        log.warning("cannot keep CPU %d awake (%s)", cpu, exc)
        return None
    return awake
