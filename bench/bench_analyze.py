"""Reading and analysing a 60 s trial (120,000 ticks): target ≤ 2 s (issue 7 item 1).

Writes the trial with ``hilctl simulate --duration-s 60 --out``, then times, in this process,
``read_trial_log`` alone and ``analyze_file`` (read + metrics + hop table + return map), and the
``hilctl analyze --json`` command end to end, against the baseline measured in the same run:
the ``mcap`` library's plain iteration with one ``json.loads`` per message (issue 17 item 5's
target: analyse in at most 0.3× of it); and ``hilctl report`` of the file against ``hilctl analyze
--plots`` (the analysis and its figures rendered; target: the report within 2× of it), both end
to end. Prints figures; never fails on time.

    python bench/bench_analyze.py [--repeats 5] [--json]
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import tempfile
import time
from pathlib import Path

from mcap.reader import make_reader

from hilctl.analysis.scoring import analyze_file
from hilctl.children import python_argv
from hilctl.recording.trial_log import read_trial_log


def best_of(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def run(argv: list[str]) -> None:
    subprocess.run(argv, check=True, capture_output=True)


def plain_read(path: Path) -> list[dict]:
    """The baseline: every message through the mcap reader, each decoded on its own."""
    with path.open("rb") as f:
        return [json.loads(message.data) for _, _, message in make_reader(f).iter_messages()]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    cli = python_argv("hilctl.cli")
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "trial60.mcap"
        subprocess.run([*cli, "simulate", "--duration-s", "60", "--out", str(path)],
                       check=True, capture_output=True)
        res = {
            "ticks": int(read_trial_log(path).columns["tick"].size),
            "file_mb": path.stat().st_size / 1e6,
            "plain_read_s": best_of(lambda: plain_read(path), args.repeats),
            "read_s": best_of(lambda: read_trial_log(path), args.repeats),
            "analyze_s": best_of(lambda: analyze_file(path), args.repeats),
            "cli_s": best_of(lambda: run([*cli, "analyze", str(path), "--json"]), 2),
            "analyze_plots_cli_s": best_of(lambda: run(
                [*cli, "analyze", str(path), "--json", "--plots", str(Path(tmp) / "plots")]), 2),
            "report_cli_s": best_of(lambda: run(
                [*cli, "report", str(path), "--out", str(Path(tmp) / "report.html")]), 2),
            "machine": f"{platform.machine()}, Python {platform.python_version()}",
        }
    res["analyze_x_plain"] = res["analyze_s"] / res["plain_read_s"]
    res["cli_x_plain"] = res["cli_s"] / res["plain_read_s"]
    res["report_x_analyze_plots"] = res["report_cli_s"] / res["analyze_plots_cli_s"]
    if args.json:
        print(json.dumps(res))
        return
    print(f"machine: {res['machine']}; 60 s trial: {res['ticks']} ticks, "
          f"{res['file_mb']:.1f} MB MCAP; best of {args.repeats}")
    print(f"  mcap iteration + json.loads {res['plain_read_s']:.3f} s   (the baseline)")
    print(f"  read_trial_log              {res['read_s']:.3f} s")
    print(f"  read + analyse              {res['analyze_s']:.3f} s   "
          f"{res['analyze_x_plain']:.2f}× the baseline (target ≤ 0.3×)")
    print(f"  `hilctl analyze --json`     {res['cli_s']:.3f} s   {res['cli_x_plain']:.2f}× the "
          "baseline (incl. interpreter start and imports)")
    print(f"  `hilctl analyze --plots`    {res['analyze_plots_cli_s']:.3f} s   (the analysis and "
          "its figures rendered)")
    print(f"  `hilctl report`             {res['report_cli_s']:.3f} s   "
          f"{res['report_x_analyze_plots']:.2f}× `analyze --plots` (target ≤ 2×)")


if __name__ == "__main__":
    main()
