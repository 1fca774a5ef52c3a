"""Sweep throughput: the 5 × 5 grid of 15 s trials (issues 7 and 17), against the baseline.

Times ``run_sweep`` (compiled batch engine, metrics and the cell files included) with 1 and 2
jobs in fresh output directories; a new process's import and first call with the kernel built
ahead of time, on numba's JIT (``HILCTL_KERNEL=jit``, its cache warm) and building the module
into an empty cache; the ``hilctl sweep`` command end to end (interpreter start included) on
the built module and on the JIT; the same grid on a Dask
``LocalCluster`` when ``distributed`` is installed, and — as the baseline measured in the same
run — the plain reference model (tests/straightforward.py) and ``simulate()`` on one cell. Issue
17's target: end to end ≥ 20× the reference's throughput on the machine's cores (one cell per
core at a time). Prints figures; never fails on time.

    python bench/bench_sweep.py [--repeats 3] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from importlib.util import find_spec
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from straightforward import simulate_straightforward

from hilctl.children import python_argv
from hilctl.offline.sweep import SweepSpec, parse_values, run_sweep
from hilctl.offline.sweep_engine import COMPILED
from hilctl.virtual_env.params import ModelParams, Trial
from hilctl.virtual_env.simulation import simulate

BASELINE_TICKS_PER_S = 22_000.0
GAINS, OFFSETS, DURATION_S = "1:4:5", "0.01:0.2:5", 15.0


def _spec() -> SweepSpec:
    return SweepSpec({"gain": parse_values("--gain", GAINS),
                      "offset": parse_values("--offset", OFFSETS),
                      "delay_ms": [20.0], "initial_height_m": [1.2]}, DURATION_S, {})


def timed_sweep(jobs: int) -> tuple[float, int]:
    with tempfile.TemporaryDirectory() as out:
        start = time.perf_counter()
        result = run_sweep(_spec(), out, jobs=jobs, progress=False)
        return time.perf_counter() - start, sum(r["ticks"] for r in result.rows)


#: The kernels a new process may start with: the environment that selects each.
KERNELS = {"built ahead of time": {}, "numba's JIT, cached": {"HILCTL_KERNEL": "jit"}}


def first_call_s(env_extra: dict[str, str]) -> float:
    """A fresh interpreter's import of the engine and its first batch call."""
    code = ("import time; t = time.perf_counter()\n"
            "from hilctl.offline.sweep_engine import simulate_batch\n"
            "from hilctl.virtual_env.params import Trial\n"
            "simulate_batch([Trial(duration_s=0.01)]); print(time.perf_counter() - t)")
    out = subprocess.run([sys.executable, "-c", code], env={**os.environ, **env_extra},
                         capture_output=True, text=True, check=True)
    return float(out.stdout)


def cli_s(jobs: int, env_extra: dict[str, str]) -> float:
    with tempfile.TemporaryDirectory() as out:
        start = time.perf_counter()
        subprocess.run(python_argv("hilctl.cli", "sweep", "--gain", GAINS, "--offset", OFFSETS,
                                   "--duration-s", str(DURATION_S), "--jobs", str(jobs), "--out",
                                   out, "--no-plots", "--json"), check=True, capture_output=True,
                       env={**os.environ, **env_extra})
        return time.perf_counter() - start


def dask_s() -> float | None:
    """The grid on a 2-worker ``LocalCluster`` (cluster start excluded), or None without Dask."""
    if find_spec("distributed") is None:
        return None
    from dask.distributed import LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1) as cluster, \
            tempfile.TemporaryDirectory() as out:
        start = time.perf_counter()
        run_sweep(_spec(), out, jobs=2, scheduler=cluster.scheduler_address, progress=False)
        return time.perf_counter() - start


def ticks_per_s(simulate_fn, trial: Trial) -> float:
    start = time.perf_counter()
    simulate_fn(trial)
    return trial.ticks / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()

    timed_sweep(1)  # load the kernel in this process
    res: dict = {"compiled": COMPILED, "cpus": os.cpu_count(),
                 "machine": f"{platform.processor() or platform.machine()}, "
                            f"Python {platform.python_version()}"}
    for jobs in (1, 2):
        runs = [timed_sweep(jobs) for _ in range(args.repeats)]
        wall = min(w for w, _ in runs)
        ticks = runs[0][1]
        res[f"jobs{jobs}"] = {"wall_s": wall, "ticks": ticks, "ticks_per_s": ticks / wall,
                              "x_baseline": ticks / wall / BASELINE_TICKS_PER_S}
    trial = Trial(params=ModelParams(gain=2.5, offset=0.105), duration_s=DURATION_S)
    res["simulate_ticks_per_s"] = max(ticks_per_s(simulate, trial) for _ in range(args.repeats))
    res["reference_ticks_per_s"] = max(ticks_per_s(simulate_straightforward, trial)
                                       for _ in range(args.repeats))
    res["first_call_s"] = {name: min(first_call_s(env) for _ in range(args.repeats))
                           for name, env in KERNELS.items()}
    with tempfile.TemporaryDirectory() as cache:
        res["first_call_building_s"] = first_call_s({"HILCTL_CACHE_DIR": cache})
    res["cli_jobs2_s"] = {name: min(cli_s(2, env) for _ in range(args.repeats))
                          for name, env in KERNELS.items()}
    reference_s = res["jobs1"]["ticks"] / res["reference_ticks_per_s"]
    res["reference_grid_s_one_core"] = reference_s
    cores = min(2, res["cpus"])
    res["cli_jobs2_x_reference_on_cores"] = {
        name: reference_s / cores / wall for name, wall in res["cli_jobs2_s"].items()}
    res["dask_local_s"] = dask_s()
    if args.json:
        print(json.dumps(res))
        return
    print(f"machine: {res['machine']}, {res['cpus']} CPUs, engine "
          f"{'compiled (numba)' if COMPILED else 'interpreted (no numba)'}")
    print(f"5 × 5 grid ({GAINS} × {OFFSETS}), {DURATION_S:g} s each, "
          f"{res['jobs1']['ticks']} ticks simulated (collapsed cells stop early), "
          f"best of {args.repeats}")
    for jobs in (1, 2):
        r = res[f"jobs{jobs}"]
        print(f"  --jobs {jobs}: {r['wall_s']:6.3f} s  {r['ticks_per_s']:>11,.0f} ticks/s  "
              f"{r['x_baseline']:6.1f}× the 22,000 ticks/s baseline")
    print(f"  simulate() on one cell here: {res['simulate_ticks_per_s']:,.0f} ticks/s")
    print("  a new process's engine import and first call: " + ", ".join(
        f"{wall:.2f} s ({name})" for name, wall in res["first_call_s"].items())
        + f", {res['first_call_building_s']:.2f} s (building the module, empty cache)")
    print(f"  the plain reference model here: {res['reference_ticks_per_s']:,.0f} ticks/s, the "
          f"grid {res['reference_grid_s_one_core']:.1f} s on one core")
    jit_s = res["cli_jobs2_s"]["numba's JIT, cached"]
    for name, wall in res["cli_jobs2_s"].items():
        print(f"  `hilctl sweep --jobs 2` end to end (interpreter start, imports), kernel {name}: "
              f"{wall:.2f} s, {res['cli_jobs2_x_reference_on_cores'][name]:.1f}× the reference's "
              f"throughput on {cores} cores ({jit_s / wall:.2f}× the JIT's speed)")
    print("  Dask LocalCluster, 2 workers: " + (
        "not measured (distributed is not installed)" if res["dask_local_s"] is None
        else f"{res['dask_local_s']:.2f} s"))


if __name__ == "__main__":
    main()
