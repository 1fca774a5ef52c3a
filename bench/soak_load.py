"""Soak under load: consecutive real-time trials on the simulated rig while the machine is busy.

Runs one trial with no load (the baseline of this run), then starts load — two CPU-bound
processes, one forking short Python programs in a loop, one writing to disk with fsync — and runs
``--trials`` consecutive ``hilctl run --rig sim`` trials, then ``--api-trials`` trials started
through the API of ``hilctl serve --sim`` while ``--clients`` clients poll ``GET /status`` and one
telemetry WebSocket stays open. Per trial it prints the status, faults, ticks, lost ticks (the
recorder's ring drops and the ticks missing from the file), the lateness p99.9 and the TET p99 of
every tick (read from the trial's file), and their ratio to the baseline.

    .venv/bin/python bench/soak_load.py [--trials 10] [--duration-s 15] [--api-trials 5]
                                        [--clients 40] [--no-load] [--sim-transport pty|tcp]
                                        [--json]

``--sim-transport`` picks what carries the simulated rig's links for every trial of the run,
the baseline's included (docs/reference/rig-sim.md); run the script once per transport to
compare them.

A measurement, not a pass/fail test: it exits 0 whatever the trials did. Load processes exit with
this script (they watch their parent), and every one is ended by its pid.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import httpx
from bench_api_load import RawHttp, percentiles, start_server

from hilctl.children import python_argv
from hilctl.recording.trial_log import SUMMARY_METADATA, read_trial_log
from hilctl.runtime.rigs import DEFAULT_SIM_TRANSPORT, SIM_TRANSPORTS

TOKEN = "soak-" + os.urandom(8).hex()
#: Each load process: ``{parent}`` is this script's pid; it stops once that is gone.
_SPIN = "import os\nwhile os.getppid() == {parent}:\n    for _ in range(100_000): pass\n"
_FORK = ("import os, subprocess, sys\nwhile os.getppid() == {parent}:\n"
         "    subprocess.run([sys.executable, '-c', 'import json, decimal'], check=False)\n")
_DISK = ("import os\nchunk = os.urandom(1 << 20)\n"
         "with open({path!r}, 'wb') as f:\n"
         "    while os.getppid() == {parent}:\n"
         "        for _ in range(16):\n"
         "            f.write(chunk)\n"
         "        f.flush(); os.fsync(f.fileno())\n"
         "        if f.tell() > 256 << 20: f.seek(0); f.truncate()\n")


@dataclass
class TrialFigures:
    label: str
    status: str
    faults: list = field(default_factory=list)
    ticks: int = 0
    expected_ticks: int | None = None
    ring_drops: int | None = None
    missing_ticks: int = 0
    overruns: int | None = None
    lateness_p999_us: float | None = None
    tet_p99_us: float | None = None
    error: str | None = None
    guarantees: dict | None = None


def start_load(tmp: Path, cpus: set[int] | None = None) -> list[subprocess.Popen]:
    """The four load processes; on ``cpus`` only, if given (what the programs they start
    inherit)."""
    parent = os.getpid()
    programs = [_SPIN, _SPIN, _FORK, _DISK]
    procs = [subprocess.Popen([sys.executable, "-c", p.format(parent=parent,
                                                              path=str(tmp / "disk_load.bin"))],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
             for p in programs]
    if cpus is not None:
        for proc in procs:
            os.sched_setaffinity(proc.pid, cpus)
    return procs


def stop_all(procs: list[subprocess.Popen]) -> None:
    for proc in procs:
        proc.terminate()
    for proc in procs:
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def file_figures(figures: TrialFigures, path: Path) -> TrialFigures:
    """Ticks, lost ticks and timing of every tick, from the trial's own file."""
    try:
        log = read_trial_log(path)
    except Exception as exc:  # a file that is not there or cannot be read: say so, go on
        figures.error = f"{path.name}: {exc}"
        return figures
    ticks = log.columns.get("tick")
    summary = log.metadata.get(SUMMARY_METADATA) or {}
    figures.ticks = 0 if ticks is None else len(ticks)
    figures.expected_ticks = log.expected_ticks()
    figures.ring_drops = summary.get("ring_drops")
    figures.overruns = summary.get("overruns")
    figures.guarantees = (log.metadata.get("hilctl.loop") or {}).get("guarantees")
    if ticks is not None and len(ticks):
        figures.missing_ticks = int(ticks[-1]) + 1 - len(ticks)  # gaps inside the file
        figures.lateness_p999_us = percentiles(log.columns["lateness_us"], (99.9,))["p99.9"]
        figures.tet_p99_us = percentiles(log.columns["tet_us"], (99,))["p99"]
    figures.error = figures.error or log.problem()
    return figures


def cli_trial(label: str, out: Path, duration_s: float, transport: str) -> TrialFigures:
    argv = python_argv("hilctl.cli", "run", "--rig", "sim", "--sim-transport", transport,
                       "--duration-s", f"{duration_s:g}", "--out", str(out), "--json")
    done = subprocess.run(argv, capture_output=True, text=True, timeout=duration_s + 300,
                          check=False)
    try:
        result = json.loads(done.stdout.strip().splitlines()[-1])
    except (json.JSONDecodeError, IndexError):
        return file_figures(TrialFigures(label, f"exit {done.returncode}",
                                         error=done.stderr.strip()[-300:]), out)
    return file_figures(TrialFigures(label, result.get("status", "?"),
                                     faults=result.get("faults") or []), out)


async def poll_status(base: str, stop: asyncio.Event, rate_hz: float, latencies: list[float],
                      errors: list[str]) -> None:
    host, port = base.removeprefix("http://").split(":")
    http = RawHttp(host, int(port))
    try:
        while not stop.is_set():
            began = time.monotonic()
            try:
                if await asyncio.wait_for(http.get("/api/v1/status"), 10.0) != 200:
                    errors.append("status != 200")
            except (OSError, asyncio.IncompleteReadError, TimeoutError) as exc:
                errors.append(type(exc).__name__)
                http.close()
                http = RawHttp(host, int(port))
            latencies.append((time.monotonic() - began) * 1e3)
            await asyncio.sleep(max(0.0, 1 / rate_hz - (time.monotonic() - began)))
    finally:
        http.close()


async def telemetry(base: str, stop: asyncio.Event, counts: dict[str, Any]) -> None:
    """One socket at the default rate; how it ended, if before the soak did, is in ``error``."""
    from websockets.asyncio.client import connect

    try:
        async with connect(base.replace("http", "ws") + "/api/v1/telemetry",
                           open_timeout=60) as ws:
            while not stop.is_set():
                try:
                    msg = json.loads(await asyncio.wait_for(ws.recv(), 1.0))
                except TimeoutError:
                    continue
                counts["samples"] += len(msg.get("ticks", ()))
                counts["dropped"] = msg.get("dropped", 0)
                counts["ring_lost"] = msg.get("ring_lost", 0)
    except Exception as exc:  # reported, not raised: the trials' figures still count
        counts["error"] = f"{type(exc).__name__}: {exc}"


async def api_trials(base: str, data_dir: Path, args: argparse.Namespace) -> dict:
    stop = asyncio.Event()
    latencies: list[float] = []
    errors: list[str] = []
    counts: dict[str, Any] = {"samples": 0, "dropped": 0, "ring_lost": 0}
    load = [asyncio.create_task(poll_status(base, stop, args.poll_hz, latencies, errors))
            for _ in range(args.clients)]
    load.append(asyncio.create_task(telemetry(base, stop, counts)))
    trials = []
    async with httpx.AsyncClient(base_url=base + "/api/v1", timeout=args.duration_s + 300,
                                 headers={"Authorization": f"Bearer {TOKEN}"}) as api:
        for i in range(args.api_trials):
            label = f"api {i + 1}"
            r = await api.post("/trials", json={"duration_s": args.duration_s})
            if r.status_code != 201:
                trials.append(TrialFigures(label, f"refused {r.status_code}",
                                           error=r.json().get("message")))
                continue
            trial_id = r.json()["id"]
            row = (await api.get(f"/trials/{trial_id}", params={"wait_s": 300})).json()
            figures = TrialFigures(label, row["status"], error=row.get("error"))
            trials.append(file_figures(figures, data_dir / "trials" / f"{trial_id}.mcap"))
            if row["status"] != "done":
                await api.post("/recover")  # a faulted loop refuses the next start
    stop.set()
    await asyncio.gather(*load, return_exceptions=True)
    return {"trials": trials, "status_ms": percentiles(latencies, (50, 99)),
            "status_requests": len(latencies), "status_errors": len(errors),
            "telemetry": counts}


def print_table(title: str, rows: list[TrialFigures], base: TrialFigures | None) -> None:
    print(f"\n{title}")
    print(f"{'trial':>9} {'status':>10} {'faults':>6} {'ticks':>12} {'ring drops':>10} "
          f"{'missing':>7} {'overruns':>8} {'late p99.9 µs':>13} {'TET p99 µs':>10} "
          f"{'× base':>13}")
    for t in rows:
        ticks = f"{t.ticks}/{t.expected_ticks}" if t.expected_ticks else str(t.ticks)
        ratio = "–"
        if base is not None and base.lateness_p999_us and t.lateness_p999_us is not None \
                and base.tet_p99_us and t.tet_p99_us is not None:
            ratio = (f"{t.lateness_p999_us / base.lateness_p999_us:.2f}/"
                     f"{t.tet_p99_us / base.tet_p99_us:.2f}")
        print(f"{t.label:>9} {t.status:>10} {len(t.faults):>6} {ticks:>12} "
              f"{_n(t.ring_drops):>10} {t.missing_ticks:>7} {_n(t.overruns):>8} "
              f"{_n(t.lateness_p999_us, '.1f'):>13} {_n(t.tet_p99_us, '.1f'):>10} {ratio:>13}")
        for problem in [*map(str, t.faults), *([t.error] if t.error else [])]:
            print(f"{'':>9}   {problem[:160]}")


def _n(value: float | int | None, fmt: str = "") -> str:
    return "–" if value is None else format(value, fmt)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--trials", type=int, default=10, help="hilctl run trials (default 10)")
    p.add_argument("--duration-s", type=float, default=15.0, help="each trial (default 15)")
    p.add_argument("--api-trials", type=int, default=5, help="trials through the API (5)")
    p.add_argument("--clients", type=int, default=40, help="GET /status pollers (default 40)")
    p.add_argument("--poll-hz", type=float, default=4.0, help="each poller's rate (default 4)")
    p.add_argument("--no-load", action="store_true", help="no load processes")
    p.add_argument("--sim-transport", choices=SIM_TRANSPORTS, default=DEFAULT_SIM_TRANSPORT,
                   help="the simulated rig's links (default %(default)s)")
    p.add_argument("--json", action="store_true", help="also print the figures as JSON")
    args = p.parse_args()
    if not (0 <= args.trials <= 100 and 0 <= args.api_trials <= 50
            and 1 <= args.duration_s <= 600 and 0 <= args.clients <= 200
            and 0 < args.poll_hz <= 50):
        raise SystemExit("--trials must be in [0, 100], --api-trials in [0, 50], --duration-s "
                         "in [1, 600], --clients in [0, 200] and --poll-hz in (0, 50]")
    print(f"soak: {os.cpu_count()} CPUs, load {'off' if args.no_load else 'on'}, "
          f"{args.trials} CLI + {args.api_trials} API trials of {args.duration_s:g} s, "
          f"rig-sim over {args.sim_transport}; load average "
          f"{' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    with tempfile.TemporaryDirectory(prefix="soak-") as name:
        tmp = Path(name)
        base = cli_trial("base", tmp / "base.mcap", args.duration_s, args.sim_transport)
        load = [] if args.no_load else start_load(tmp)
        try:
            cli = [cli_trial(f"cli {i + 1}", tmp / f"cli_{i + 1}.mcap", args.duration_s,
                             args.sim_transport) for i in range(args.trials)]
            api: dict = {"trials": []}
            if args.api_trials:
                # the default overrun policy: faults are what is counted
                proc, url = start_server(tmp / "serve", TOKEN, "--sim-transport",
                                         args.sim_transport)
                try:
                    api = asyncio.run(api_trials(url, tmp / "serve", args))
                finally:
                    stop_all([proc])
        finally:
            stop_all(load)
    print_table("baseline (no load)", [base], None)
    print(f"the loop's real-time guarantees: {json.dumps(base.guarantees)}")
    print_table(f"hilctl run --rig sim --sim-transport {args.sim_transport}"
                + ("" if args.no_load else ", under load"), cli, base)
    if args.api_trials:
        print_table(f"through the API ({args.clients} /status pollers at {args.poll_hz:g} Hz, "
                    f"one telemetry socket)", api["trials"], base)
        print(f"GET /status: {api['status_requests']} requests, {api['status_errors']} errors, "
              f"ms {json.dumps({k: round(v, 1) for k, v in api['status_ms'].items()})}; "
              f"telemetry: {api['telemetry']}")
    if args.json:
        print(json.dumps({"base": asdict(base), "cli": [asdict(t) for t in cli],
                          "api": {**api, "trials": [asdict(t) for t in api["trials"]]}},
                         default=str))


if __name__ == "__main__":
    main()
