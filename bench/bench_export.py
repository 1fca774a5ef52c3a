"""Export speed: a 60 s real-time trial to NWB and Parquet against reading it plainly.

The baseline is the ``mcap`` library reading the same file in the same run: every message
iterated (``mcap.reader.make_reader(...).iter_messages()``), and iterated with each JSON
payload decoded, which is what reading a trial means. Each figure is the best of ``--repeat``
runs. The peak memory (max RSS) of a fresh process exporting, against one reading the trial
whole with ``read_trial_log``, shows the exports stream. The trial is recorded here on the
lock-step rig (real-time fields, every tick), unless ``--trial`` names one. Prints figures
and ratios; never pass/fail.

    .venv/bin/python bench/bench_export.py [--duration-s 60] [--repeat 3] [--trial FILE.mcap]

Target (issue 24): exporting takes at most as long as the plain read.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from mcap.reader import make_reader

from hilctl.cli import main as hilctl
from hilctl.export import export


def best_s(run: Callable[[], object], repeat: int) -> float:
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        run()
        times.append(time.perf_counter() - start)
    return min(times)


def iterate(path: Path, decode: bool) -> int:
    n = 0
    with path.open("rb") as f:
        for _, _, message in make_reader(f).iter_messages():
            if decode:
                json.loads(message.data)
            n += 1
    return n


_RSS = ("import resource, sys; from pathlib import Path; {}; "
        "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)")


def peak_rss_mb(statement: str) -> float:
    """The max RSS of a new interpreter that runs ``statement``, in MB."""
    out = subprocess.run([sys.executable, "-c", _RSS.format(statement)], check=True,
                         capture_output=True, text=True).stdout
    return int(out.split()[-1]) / 1024


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration-s", type=float, default=60.0)
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--trial", type=Path, help="an existing trial file instead of a new one")
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as scratch:
        out = Path(scratch)
        trial = args.trial or out / "trial.mcap"
        if args.trial is None and hilctl(["run", "--rig", "lockstep", "--duration-s",
                                          str(args.duration_s), "--out", str(trial)]) != 0:
            raise SystemExit("the lock-step trial failed")
        messages = iterate(trial, decode=False)
        print(f"{trial}: {trial.stat().st_size / 1e6:.1f} MB, {messages} messages")
        figures = {
            "mcap iterate": best_s(lambda: iterate(trial, decode=False), args.repeat),
            "mcap iterate + json": best_s(lambda: iterate(trial, decode=True), args.repeat),
            "export nwb": best_s(lambda: export(trial, "nwb", out / "t.nwb"), args.repeat),
            "export parquet": best_s(lambda: export(trial, "parquet", out / "t.parquet"),
                                     args.repeat),
        }
        rss = {
            "import only": peak_rss_mb("import hilctl.export.nwb, hilctl.export.parquet"),
            "read_trial_log (whole)": peak_rss_mb(
                f"from hilctl.recording.trial_log import read_trial_log; "
                f"read_trial_log({str(trial)!r})"),
            **{f"export {to}": peak_rss_mb(
                f"from hilctl.export import export; "
                f"export({str(trial)!r}, {to!r}, {str(out / ('m.' + to))!r})")
               for to in ("nwb", "parquet")},
        }
    base = figures["mcap iterate + json"]
    for name, seconds in figures.items():
        print(f"  {name:20s} {seconds:6.2f} s   ratio to mcap iterate + json {seconds / base:.2f}")
    print("peak memory of a new process (max RSS):")
    for name, mb in rss.items():
        print(f"  {name:24s} {mb:6.0f} MB")


if __name__ == "__main__":
    main()
