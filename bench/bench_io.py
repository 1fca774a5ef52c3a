"""Benchmark: codec µs per frame, and one tick's driver I/O over slcan on a pty and in-process.

One tick's I/O is what the loop spends in the drivers: ``RigIO.read()`` (drain the status and
load-cell frames, poll the stimulator) plus ``RigIO.write()`` (setpoint out, one stimulator
trigger). Over the pty it runs against ``hilctl rig-sim`` in its own process, paced at 2 kHz with
absolute deadlines; the trigger is sent every tick (worst case for the serial link; the simulated
muscle is over-driven, which does not matter here), and stimulator replies are read every
``timing.reply_read_ticks`` ticks as in the loop. Prints figures; never pass/fail.

    .venv/bin/python bench/bench_io.py [--seconds 5] [--stock] [--fifo [--keep-cpu-awake]]

``--fifo`` takes the loop's guarantees and holds them as the loop does during a trial: the
collector frozen and, with ``--keep-cpu-awake``, its CPU and rig-sim's kept from idling
(``hilctl.runtime.rt.CpuAwake``).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import statistics
import subprocess
import time
import timeit

import cantools

from hilctl.children import python_argv
from hilctl.drivers.can.codec import DEFAULT_DBC, default_codecs
from hilctl.drivers.config import rig_config
from hilctl.drivers.rig import RigIO, open_rig
from hilctl.drivers.sim.inprocess import InProcessRig
from hilctl.runtime.rt import acquire_guarantees, collector_paused, cpu_kept_awake

PERIOD_NS = 500_000


def bench_codecs() -> None:
    db = cantools.database.load_file(str(DEFAULT_DBC))
    print("codec µs per frame (compiled struct | cantools):")
    for name, codec in default_codecs().items():
        values = tuple(1 for _ in codec.signal_names)
        data = codec.encode(*values)
        as_dict = dict(zip(codec.signal_names, values, strict=True))
        n = 200_000
        enc = min(timeit.repeat(lambda c=codec, v=values: c.encode(*v), number=n, repeat=5)) / n
        dec = min(timeit.repeat(lambda c=codec, d=data: c.decode(d), number=n, repeat=5)) / n
        msg = db.get_message_by_name(name)
        m = 5_000
        ref_enc = min(timeit.repeat(lambda msg=msg, v=as_dict: msg.encode(v), number=m,
                                    repeat=3)) / m
        ref_dec = min(timeit.repeat(lambda msg=msg, d=data: msg.decode(d), number=m,
                                    repeat=3)) / m
        print(f"  {name:16s} encode {enc * 1e6:5.2f} | {ref_enc * 1e6:6.1f}   "
              f"decode {dec * 1e6:5.2f} | {ref_dec * 1e6:6.1f}")


def _percentiles(label: str, samples_ns: list[int], fresh: int, ticks: int) -> None:
    xs = sorted(samples_ns)
    q = statistics.quantiles(xs, n=1000)
    print(f"  {label:34s} p50 {q[499] / 1e3:6.1f}  p99 {q[989] / 1e3:6.1f}  "
          f"p99.9 {q[998] / 1e3:7.1f}  max {xs[-1] / 1e3:8.1f} µs   "
          f"fresh samples {fresh / ticks:.0%} of {ticks} ticks")


def _tick_loop(io: RigIO, ticks: int, step=None, paced: bool = True) -> tuple[list[int], int]:
    io_ns, fresh = [], 0
    clock = time.perf_counter_ns
    deadline = time.monotonic_ns()
    for tick in range(ticks):
        if paced:
            deadline += PERIOD_NS
            left = deadline - time.monotonic_ns()
            if left > 200_000:
                time.sleep((left - 150_000) * 1e-9)
            while time.monotonic_ns() < deadline:
                pass
        if step is not None:
            step()
        t0 = clock()
        sample = io.read()
        io.write(100.0 * (tick % 2), True, True)
        io_ns.append(clock() - t0)
        fresh += sample.fresh
    return io_ns, fresh


def _unpinned() -> None:
    """The rig emulator starts unpinned at normal priority whatever the loop side holds; it
    then takes the first CPU and its own real-time priority, as it does under the loop."""
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    os.sched_setaffinity(0, range(os.cpu_count() or 1))


def bench_pty(seconds: float, slcan_impl: str, keep_cpu_awake: bool) -> None:
    awake = ["--keep-cpu-awake"] if keep_cpu_awake else []
    proc = subprocess.Popen(python_argv("hilctl.cli", "rig-sim", "--seed", "1", *awake),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=_unpinned)
    try:
        ready = json.loads(proc.stdout.readline())
        ready["can"]["slcan_impl"] = slcan_impl
        io = open_rig(rig_config({"can": ready["can"], "stimulator": ready["stimulator"]}))
        io.configure()
        io.activate()
        ticks = round(seconds * 2000)
        io_ns, fresh = _tick_loop(io, ticks)
        counters = io.counters
        io.close()
        _percentiles(f"pty, slcan ({slcan_impl})", io_ns, fresh, ticks)
        print(f"    counters: {counters}\n    (stale samples: a trigger every tick over-drives "
              "the muscle until the load cell clips, and clipped counts are frozen counts)")
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.communicate(timeout=20)


def bench_inprocess(ticks: int) -> None:
    rig = InProcessRig(seed=1)
    io = rig.open()
    io.configure()
    io.activate()
    io_ns, fresh = _tick_loop(io, ticks, step=rig.tick, paced=False)
    io.close()
    rig.close()
    _percentiles("in-process (virtual bus, memory)", io_ns, fresh, ticks)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=5.0, help="pty run length")
    parser.add_argument("--stock", action="store_true", help="also python-can's own slcan")
    parser.add_argument("--fifo", action="store_true",
                        help="take the loop's guarantees (SCHED_FIFO, last CPU, mlockall, GC "
                             "frozen)")
    parser.add_argument("--keep-cpu-awake", action="store_true",
                        help="with --fifo: this CPU and rig-sim's kept from idling, as the loop "
                             "does with --keep-cpu-awake")
    args = parser.parse_args()
    with contextlib.ExitStack() as during_trial:
        if args.fifo:  # as the loop holds them during a trial
            g = acquire_guarantees(keep_cpu_awake=args.keep_cpu_awake)
            print(f"guarantees: {g.as_dict()}")
            during_trial.enter_context(cpu_kept_awake(g))
            during_trial.enter_context(collector_paused(g))
        bench_codecs()
        print("one tick's I/O (read: status + load-cell in, stimulator poll; write: setpoint + "
              "trigger):")
        bench_inprocess(20_000)
        bench_pty(args.seconds, "fast", args.keep_cpu_awake)
        if args.stock:
            bench_pty(args.seconds, "python-can", args.keep_cpu_awake)


if __name__ == "__main__":
    main()
