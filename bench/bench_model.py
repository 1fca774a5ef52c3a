"""µs per tick of ``update()`` plus the software muscle, and simulated seconds per wall second.

Compares the production tick, and the compiled engine that ``hilctl simulate`` runs (its
``wall_s``: issue 17 item 2, ≥ 20×), with the straightforward transcription in
tests/straightforward.py, the plain reference model (same numbers, checked bit for bit by the
tests), all in this run; and times writing the trial's MCAP (``simulate --out``) against the
model and against what the write was before (tests/library_mcap.py: the ``mcap`` library's
writer, one ``json.dumps`` a tick; the same bytes). Prints figures; never fails on time.

    python bench/bench_model.py [--duration-s 15] [--repeats 5]
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from library_mcap import LibraryLog
from straightforward import simulate_straightforward

from hilctl.offline.sweep_engine import COMPILED
from hilctl.offline.trials import run_offline, trial_metadata, write_offline_log
from hilctl.recording.trial_log import EVENTS_TOPIC, TICK_FIELDS, TICK_TOPIC
from hilctl.virtual_env.controller import HopperController
from hilctl.virtual_env.params import ModelParams, Trial
from hilctl.virtual_env.simulation import SoftwareMuscle, simulate


def tick_loop_us(trial: Trial) -> float:
    """The bare loop a rig-less run executes: read, update, write — nothing recorded."""
    controller = HopperController(trial.params)
    state = controller.initial_state(trial)
    plant = SoftwareMuscle(trial.params, state.l_mtc_frozen_m)
    update, read, write = controller.update, plant.read, plant.write
    ticks = trial.ticks
    start = time.perf_counter()
    for _ in range(ticks):
        state, out = update(state, read())
        write(out.l_mtc_cmd_m, out.stim)
    return (time.perf_counter() - start) / ticks * 1e6


def write_by_library(path: Path, trial: Trial, series) -> None:
    """The write as it was before hilctl/recording/mcap_writer.py: one record at a time."""
    log = LibraryLog(path, trial.params.dt_s, 0)
    for name, values in trial_metadata(trial, "simulate").items():
        log.write_metadata(name, values)
    for row in zip(*(series.columns[n].tolist() for n in TICK_FIELDS), strict=True):
        log.write(TICK_TOPIC, row[0], dict(zip(TICK_FIELDS, row, strict=True)))
    for tick, kind in series.events:
        log.write(EVENTS_TOPIC, tick, {"tick": tick, "kind": kind})
    log.close()


def best_of(fn, repeats: int) -> float:
    return min(fn() for _ in range(repeats))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration-s", type=float, default=15.0)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    trial = Trial(params=ModelParams(gain=1.0, offset=0.05), duration_s=args.duration_s)

    def timed(fn):
        def run():
            start = time.perf_counter()
            fn(trial)
            return (time.perf_counter() - start) / trial.ticks * 1e6
        return run

    results = {
        "tick_us": best_of(lambda: tick_loop_us(trial), args.repeats),
        "simulate_us_per_tick": best_of(timed(simulate), args.repeats),
        "straightforward_us_per_tick": best_of(timed(simulate_straightforward), args.repeats),
    }
    results["engine_wall_s"] = min(run_offline(trial).wall_s for _ in range(args.repeats))
    results["engine_us_per_tick"] = results["engine_wall_s"] / trial.ticks * 1e6
    results["engine_x_straightforward"] = (
        results["straightforward_us_per_tick"] / results["engine_us_per_tick"])
    series = run_offline(trial).series
    with tempfile.TemporaryDirectory() as tmp:
        def timed_write(write) -> float:
            start = time.perf_counter()
            write(Path(tmp) / "trial.mcap", trial, series)
            return time.perf_counter() - start
        results["write_mcap_s"] = best_of(lambda: timed_write(
            lambda *a: write_offline_log(*a, "simulate")), min(args.repeats, 3))
        results["write_mcap_before_s"] = best_of(lambda: timed_write(write_by_library),
                                                 min(args.repeats, 3))
    results["tick_x_real_time"] = trial.params.dt_s * 1e6 / results["tick_us"]
    results["simulate_x_real_time"] = trial.params.dt_s * 1e6 / results["simulate_us_per_tick"]
    results["speedup_vs_straightforward"] = (
        results["straightforward_us_per_tick"] / results["simulate_us_per_tick"])
    results["machine"] = (f"{platform.node()} {platform.machine()} "
                          f"Python {platform.python_version()}")
    samples = [tick_loop_us(trial) for _ in range(args.repeats)]
    results["tick_us_median"] = statistics.median(samples)
    if args.json:
        print(json.dumps(results))
        return
    print(f"machine: {results['machine']}, {trial.ticks} ticks per run, best of {args.repeats}")
    print(f"  update() + software muscle  {results['tick_us']:6.2f} µs/tick "
          f"(median {results['tick_us_median']:.2f})  "
          f"{results['tick_x_real_time']:5.1f}× real time")
    print(f"  simulate() with recording   {results['simulate_us_per_tick']:6.2f} µs/tick  "
          f"{results['simulate_x_real_time']:5.1f}× real time")
    print(f"  straightforward version     {results['straightforward_us_per_tick']:6.2f} µs/tick  "
          f"(×{results['speedup_vs_straightforward']:.2f} slower)")
    print(f"  engine ({'compiled' if COMPILED else 'interpreted'}), `simulate` wall_s "
          f"{results['engine_wall_s'] * 1e3:6.1f} ms = {results['engine_us_per_tick']:.3f} µs/tick"
          f"  {results['engine_x_straightforward']:5.1f}× the straightforward version")
    print(f"  writing its MCAP (`simulate --out`)  {results['write_mcap_s']:.3f} s "
          f"({results['write_mcap_s'] / results['engine_wall_s']:.0f}× the model's time); "
          f"before, with the mcap library's writer: {results['write_mcap_before_s']:.3f} s "
          f"({results['write_mcap_before_s'] / results['write_mcap_s']:.1f}× slower)")


if __name__ == "__main__":
    main()
