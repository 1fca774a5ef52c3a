"""Start-up of ``hilctl --help`` and ``hilctl simulate --help`` against a bare interpreter that
imports argparse (issue 17 item 3: within 5× of it), measured in the same run.

Bytecode caching is on for every process (``PYTHONDONTWRITEBYTECODE`` removed from their
environment), as on an installed system; one warm-up run each fills the cache. Prints figures;
never fails on time.

    python bench/bench_cli.py [--repeats 10] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time

COMMANDS = {
    "python -c 'import argparse' (baseline)": [sys.executable, "-c", "import argparse"],
    "hilctl --help": [sys.executable, "-m", "hilctl.cli", "--help"],
    "hilctl simulate --help": [sys.executable, "-m", "hilctl.cli", "simulate", "--help"],
    "hilctl --version": [sys.executable, "-m", "hilctl.cli", "--version"],
}


def best_s(argv: list[str], repeats: int, env: dict[str, str]) -> float:
    subprocess.run(argv, env=env, check=True, capture_output=True)  # fill the bytecode cache
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        subprocess.run(argv, env=env, check=True, capture_output=True)
        times.append(time.perf_counter() - start)
    return min(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    res = {name: best_s(argv, args.repeats, env) for name, argv in COMMANDS.items()}
    baseline = next(iter(res.values()))
    if args.json:
        print(json.dumps({"seconds": res, "x_baseline": {k: v / baseline for k, v in res.items()},
                          "python": platform.python_version()}))
        return
    print(f"Python {platform.python_version()}, {os.cpu_count()} CPUs; best of {args.repeats}, "
          "bytecode cache on")
    for name, seconds in res.items():
        print(f"  {name:42s} {seconds * 1e3:7.1f} ms  {seconds / baseline:5.2f}× the baseline")


if __name__ == "__main__":
    main()
