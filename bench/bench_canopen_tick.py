"""Benchmark: one tick's execution time on the simulated CANopen rig beside today's rig, in one run.

A tick's execution time is what the loop spends in the drivers: ``read()`` (drain the bus: on the
CANopen rig the TPDOs, EMCYs and heartbeats, decoded by the compiled PDO codecs; on today's the
status and load-cell frames and the stimulator's serial link) plus ``write()`` (the setpoint and
a trigger every 20th tick; on the CANopen rig the drive's RPDO, the I/O node's RPDO when it
changed, hilctl's heartbeat when due, and the SYNC). Each rig is measured two ways:

- ``pty``: ``hilctl rig-sim`` (``--protocol hilrig`` and ``--protocol canopen``) in its own
  process on its own 2 kHz clock, the loop side on the fast SLCAN path, paced at 2 kHz with
  absolute deadlines: the simulated rig as ``hilctl run --rig sim`` drives it;
- ``inprocess``: ``InProcessRig``, the emulator stepped between ticks outside the timed part, over
  python-can's virtual bus (which deep-copies every frame it carries, so the CANopen rig's
  second frame a tick, the SYNC, costs it more there than on a bus).

The two rigs of a way run at once and are measured in alternating blocks, so that a change in
the machine's load hits both; the collector is off while timing, as it is frozen during a trial.
Prints figures and the ratios of the CANopen rig's to today's: of the medians, the means, and the
medians of each rig's quietest block (the least disturbed by other work on a shared machine);
issue 22's target is within 10 %, a ratio at most 1.10. Never pass/fail.

    .venv/bin/python bench/bench_canopen_tick.py [--way pty|inprocess|both] [--ticks 100]
        [--rounds 200]
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import statistics
import time
from collections.abc import Callable

from hilctl.drivers.rig import RigIO, open_rig
from hilctl.drivers.sim.emulator import SimProtocol
from hilctl.drivers.sim.inprocess import InProcessRig
from hilctl.runtime.rigs import rig_configuration
from hilctl.virtual_env.hil import CouplingParams

#: A trigger this often (ticks): 100 pulses/s at 2 kHz, under the example's 120.
PULSE_EVERY = 20
PROTOCOLS: tuple[SimProtocol, ...] = ("hilrig", "canopen")
#: Ticks run before timing starts: the CANopen nodes' first TPDOs, the caches warm.
WARMUP_TICKS = 200
PERIOD_NS = 500_000


class _Side:
    """One rig, configured and active, and the tick times measured on it. ``step`` runs the
    in-process emulator's tick; ``paced`` waits for each tick's deadline (a rig on its own
    clock)."""

    def __init__(self, protocol: str, io: RigIO, step: Callable[[], None] | None,
                 paced: bool) -> None:
        self.protocol, self.io, self.step, self.paced = protocol, io, step, paced
        self.tick_ns: list[int] = []
        self.block_medians_ns: list[float] = []
        self.faults = 0
        self.ticks = 0
        self._k = 0

    def run(self, ticks: int, timed: bool = True) -> None:
        io, step, clock, out = self.io, self.step, time.perf_counter_ns, self.tick_ns
        deadline = time.monotonic_ns()
        for _ in range(ticks):
            if self.paced:
                deadline += PERIOD_NS
                left = deadline - time.monotonic_ns()
                if left > 200_000:
                    time.sleep((left - 150_000) * 1e-9)
                while time.monotonic_ns() < deadline:
                    pass
            if step is not None:
                step()
            k = self._k = self._k + 1
            t0 = clock()
            sample = io.read()
            io.write(100.0 * (k % 2), True, k % PULSE_EVERY == 0)
            t1 = clock()
            if timed:
                out.append(t1 - t0)
                self.faults += bool(sample.faults)
                self.ticks += 1
        if timed:
            self.block_medians_ns.append(statistics.median(out[-ticks:]))


def _pty_side(protocol: SimProtocol, stack: contextlib.ExitStack) -> _Side:
    config, _ = stack.enter_context(rig_configuration("sim", CouplingParams(), seed=1,
                                                      sim_protocol=protocol))
    io = open_rig(config)
    io.configure()
    stack.callback(io.close)
    io.activate()
    return _Side(protocol, io, None, paced=True)


def _inprocess_side(protocol: SimProtocol, stack: contextlib.ExitStack) -> _Side:
    rig = InProcessRig(seed=1, protocol=protocol)
    stack.callback(rig.close)
    io = rig.open()
    with rig.serving():  # the CANopen slaves answer bring-up (nothing to do for today's)
        io.configure()
        io.activate()

    def close() -> None:
        with rig.serving():
            io.close()

    stack.callback(close)
    return _Side(protocol, io, rig.tick, paced=False)


def _measure(way: str, ticks: int, rounds: int) -> None:
    make = _pty_side if way == "pty" else _inprocess_side
    with contextlib.ExitStack() as stack:
        sides = [make(protocol, stack) for protocol in PROTOCOLS]
        for side in sides:
            side.run(WARMUP_TICKS, timed=False)
        gc.collect()
        gc.disable()
        try:
            for _ in range(rounds):
                for side in sides:
                    side.run(ticks)
        finally:
            gc.enable()
    today, canopen = sides
    print(f"{way}: one tick's execution time in the drivers (read + write), "
          f"{rounds} alternating blocks of {ticks} ticks:")
    for side in sides:
        print(_line(side))
    ratio = statistics.median(canopen.tick_ns) / statistics.median(today.tick_ns)
    mean_ratio = statistics.fmean(canopen.tick_ns) / statistics.fmean(today.tick_ns)
    quiet = min(canopen.block_medians_ns) / min(today.block_medians_ns)
    print(f"  canopen / today: median ×{ratio:.3f}, mean ×{mean_ratio:.3f}, quietest block's "
          f"median ×{quiet:.3f} ({min(canopen.block_medians_ns) / 1e3:.1f} / "
          f"{min(today.block_medians_ns) / 1e3:.1f} µs) (target: at most ×1.10)")


def _line(side: _Side) -> str:
    xs = sorted(side.tick_ns)
    q = statistics.quantiles(xs, n=100)
    return (f"  {side.protocol:8s} p50 {q[49] / 1e3:6.1f}  p90 {q[89] / 1e3:6.1f}  "
            f"p99 {q[98] / 1e3:6.1f}  mean {statistics.fmean(xs) / 1e3:6.1f} µs   "
            f"{side.ticks} ticks, {side.faults} with a fault flag")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--way", choices=("pty", "inprocess", "both"), default="both")
    parser.add_argument("--ticks", type=int, default=100,
                        help="ticks per block (a block under the nodes' 250 ms heartbeat "
                             "consumer time: the other rig's block is its pause)")
    parser.add_argument("--rounds", type=int, default=200, help="blocks per rig")
    args = parser.parse_args()
    for way in ("pty", "inprocess") if args.way == "both" else (args.way,):
        _measure(way, args.ticks, args.rounds)


if __name__ == "__main__":
    main()
