"""What recording costs: µs per ``push_tick`` in the loop, per record read, per MCAP message.

The loop pays only the push; the recorder process pays the MCAP writer. Prints figures; never
fails on time.

    python bench/bench_ring.py [--ticks 40000]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from test_ring import tick_values

from hilctl.recording.recorder import Recorder, start_recorder_process
from hilctl.recording.ring import RingReader, TickRing


def push_us(ring: TickRing, n: int) -> list[float]:
    """Each push timed alone, with the ring emptied between bursts so none is refused."""
    values = tick_values(1)
    times: list[float] = []
    clock = time.perf_counter_ns
    while len(times) < n:
        for _ in range(min(ring.capacity - ring.backlog, n - len(times))):
            t0 = clock()
            ring.push_tick(values)
            times.append((clock() - t0) / 1e3)
        ring.pop_batch(ring.capacity)
    return times


def refused_push_us(ring: TickRing, n: int) -> float:
    values = tick_values(1)
    while ring.push_tick(values):
        pass
    t0 = time.perf_counter()
    for _ in range(n):
        ring.push_tick(values)
    return (time.perf_counter() - t0) / n * 1e6


def read_us(ring: TickRing, n: int) -> tuple[float, float]:
    """µs per record for the recorder's pop_batch and for a lossy RingReader."""
    values = tick_values(1)
    popped = lossy = 0.0
    done = 0
    while done < n:
        burst = min(ring.capacity - 1, n - done)
        reader = RingReader(ring)
        for _ in range(burst):
            ring.push_tick(values)
        t0 = time.perf_counter()
        reader.read_new(burst)
        lossy += time.perf_counter() - t0
        t0 = time.perf_counter()
        ring.pop_batch(burst)
        popped += time.perf_counter() - t0
        done += burst
    return popped / n * 1e6, lossy / n * 1e6


def recorder_us(n: int, out: Path) -> float:
    """µs per recorded tick in-process: pop, dict, JSON, MCAP writer, flushes."""
    with TickRing.create() as ring:
        recorder = Recorder(ring, out, {"bench": {"ticks": n}})
        elapsed = 0.0
        for start in range(0, n, 4096):
            for k in range(start, min(n, start + 4096)):
                ring.push_tick(tick_values(k))
            t0 = time.perf_counter()
            while recorder.poll():
                pass
            elapsed += time.perf_counter() - t0
        recorder.close()
    return elapsed / n * 1e6


def recorder_process_ticks_per_s(n: int, out: Path) -> float:
    """End to end: this process pushes as fast as the recorder process drains."""
    with TickRing.create() as ring:
        proc = start_recorder_process(ring.name, out, {"bench": {"ticks": n}})
        ring.push_tick(tick_values(0))
        while ring.recorder_read_seq == 0:  # wait out the interpreter start
            time.sleep(0.001)
        t0 = time.perf_counter()
        k = 1
        while k < n:
            if ring.backlog < ring.capacity:
                ring.push_tick(tick_values(k))
                k += 1
            else:
                time.sleep(0.0005)
        ring.push_end({"ticks": n})
        proc.wait()
        return n / (time.perf_counter() - t0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ticks", type=int, default=40_000)
    args = parser.parse_args()
    n = args.ticks
    with TickRing.create() as ring:
        times = sorted(push_us(ring, n))
        q = statistics.quantiles(times, n=1000)
        print(f"push_tick          mean {statistics.fmean(times):6.2f} µs   p50 {q[499]:.2f}  "
              f"p99 {q[989]:.2f}  p99.9 {q[998]:.2f}  max {times[-1]:.1f} µs")
        print(f"push_tick refused  mean {refused_push_us(ring, n):6.2f} µs (ring full)")
    with TickRing.create() as ring:
        popped, lossy = read_us(ring, n)
        print(f"pop_batch          {popped:6.2f} µs per record (recorder, lossless)")
        print(f"RingReader         {lossy:6.2f} µs per record (telemetry, lossy)")
    with tempfile.TemporaryDirectory() as tmp:
        print(f"Recorder.poll      {recorder_us(n, Path(tmp) / 'a.mcap'):6.2f} µs per tick "
              "message (in-process, to MCAP)")
        rate = recorder_process_ticks_per_s(n, Path(tmp) / "b.mcap")
        print(f"recorder process   {rate:8.0f} ticks/s end to end ({rate / 2000:.1f}× the "
              "2 kHz loop)")


if __name__ == "__main__":
    main()
