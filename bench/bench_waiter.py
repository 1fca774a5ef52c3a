"""The machine's floor for the loop's wake-up: a bare ``DeadlineWaiter`` with no I/O at all.

Each run waits for ``--seconds`` of 2 kHz deadlines under the loop's guarantees (SCHED_FIFO,
pinned, ``mlockall``, the collector frozen) and prints the lateness; once with the loop's CPU left
to idle between ticks and once kept awake by :class:`hilctl.runtime.rt.CpuAwake`, alternating, so
both see the same hour of the host. A missed deadline is not re-phased here: what is printed is the
waiter, not the loop's overrun policy. With ``--load``, the soak's four load processes
(``bench/soak_load.py``) run meanwhile, free on every CPU (``both``) or kept off the waiter's
(``others``, what the loop's CPU shield does), and each run prints the waiter's CPU's steal time
(``/proc/stat``): the time the host took that vCPU away. Prints figures; never fails on time.

    python bench/bench_waiter.py [--seconds 20] [--runs 2] [--spin-us 100]
                                 [--load none|both|others]
"""

from __future__ import annotations

import argparse
import contextlib
import os
import platform
import tempfile
from pathlib import Path

import numpy as np

from hilctl.runtime.rt import (
    DeadlineWaiter,
    acquire_guarantees,
    collector_paused,
    cpu_kept_awake,
    monotonic_ns,
    release_guarantees,
)

_PERIOD_NS = 500_000
_USER_HZ = os.sysconf("SC_CLK_TCK")


def steal_s(cpu: int) -> float:
    """The CPU's steal time so far (the 8th figure of its ``/proc/stat`` line), in seconds."""
    for line in Path("/proc/stat").read_text().splitlines():
        fields = line.split()
        if fields[0] == f"cpu{cpu}":
            return int(fields[8]) / _USER_HZ
    return float("nan")


def lateness_us(waiter: DeadlineWaiter, ticks: int) -> np.ndarray:
    late = np.empty(ticks)
    first = monotonic_ns() + 2 * _PERIOD_NS
    for k in range(ticks):
        deadline = first + k * _PERIOD_NS
        late[k] = (waiter.wait_until(deadline) - deadline) * 1e-3
    return late


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--runs", type=int, default=2)
    parser.add_argument("--spin-us", type=float, default=100.0)
    parser.add_argument("--load", choices=["none", "both", "others"], default="none")
    args = parser.parse_args()
    g = acquire_guarantees(keep_cpu_awake=True, shield_cpu=False)
    print(f"{platform.node()} {platform.machine()} Python {platform.python_version()}; "
          f"guarantees {g.as_dict()}")
    waiter = DeadlineWaiter(round(args.spin_us * 1e3))
    ticks = round(args.seconds * 1e9 / _PERIOD_NS)
    cpu = g.cpu if g.cpu is not None else 0
    with contextlib.ExitStack() as stack:
        stack.callback(release_guarantees, g)
        if args.load != "none":
            from soak_load import start_load, stop_all

            cpus = set(range(os.cpu_count() or 1))  # not this pinned process's one CPU
            if args.load == "others":
                cpus = cpus - {cpu} or cpus
            load = start_load(Path(stack.enter_context(tempfile.TemporaryDirectory())), cpus)
            stack.callback(stop_all, load)
            print(f"load: the soak's four processes, on CPUs {sorted(cpus)}")
        for run in range(args.runs):
            for awake in (False, True):
                keep = cpu_kept_awake(g) if awake else contextlib.nullcontext()
                stolen = steal_s(cpu)
                with keep, collector_paused(g):
                    late = lateness_us(waiter, ticks)
                stolen = steal_s(cpu) - stolen
                p50, p99, p999 = np.percentile(late, [50, 99, 99.9])
                label = "CPU kept awake" if awake else "CPU left idle "
                print(f"run {run + 1}, {label}: lateness µs p50 {p50:6.2f}  p99 {p99:8.1f}  "
                      f"p99.9 {p999:8.1f}  max {late.max():8.0f}; "
                      f"{int((late > 500).sum())} of {ticks} over 500 µs; CPU {cpu} stolen by "
                      f"the host {stolen:.2f} s")


if __name__ == "__main__":
    main()
