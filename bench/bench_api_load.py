"""Isolation under load: does a busy API disturb the 2 kHz loop?

Starts ``hilctl serve --sim`` on a free loopback port (or uses ``--url``), runs one trial with no
API load and one with N concurrent HTTP clients (plus one WebSocket telemetry client at 500 Hz),
and prints, per trial, the loop's lateness and TET percentiles read from the trial's own MCAP
(every tick, not a sample) and the API's latency. Also prints ``GET /status`` timing before and
during load. Traffic goes to loopback only; every client loop is bounded in count and time.

    .venv/bin/python bench/bench_api_load.py [--clients 50] [--duration-s 20] [--rate-hz 4]

Targets (issue 5): loop p99.9 lateness within +20 % of the unloaded figure; API p99 ≤ 20 ms.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import random
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np

from hilctl.children import python_argv
from hilctl.recording.trial_log import read_trial_log

TOKEN = "bench-" + os.urandom(8).hex()
MAX_REQUESTS_PER_CLIENT = 5000


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(data_dir: Path, token: str, *serve_flags: str) -> tuple[subprocess.Popen, str]:
    """``hilctl serve --sim`` with ``serve_flags``, once it listens; its URL."""
    port = free_port()
    proc = subprocess.Popen(python_argv("hilctl.cli", "serve", "--sim", "--port", str(port),
                                        "--data-dir", str(data_dir), *serve_flags),
                            env={**os.environ, "HILCTL_API_TOKEN": token},
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    for line in proc.stderr:  # the line uvicorn prints once the lifespan is done
        if "Uvicorn running on" in line:
            break
    else:
        raise SystemExit(f"hilctl serve exited with {proc.wait()}")
    threading.Thread(target=proc.stderr.read, daemon=True).start()  # keep the pipe drained
    return proc, f"http://127.0.0.1:{port}"


def percentiles(values, qs=(50, 99, 99.9)) -> dict[str, float]:
    a = np.asarray(values, dtype=float)
    if a.size == 0:
        return {}
    out = {f"p{q:g}": float(np.percentile(a, q)) for q in qs}
    out["max"] = float(a.max())
    return out


async def run_trial(api: httpx.AsyncClient, duration_s: float) -> dict:
    r = await api.post("/trials", json={"duration_s": duration_s})
    if r.status_code != 201:
        raise SystemExit(f"POST /trials: {r.status_code} {r.text}")
    return r.json()


async def wait_trial(api: httpx.AsyncClient, trial_id: str) -> dict:
    r = await api.get(f"/trials/{trial_id}", params={"wait_s": 300})
    return r.json()


class RawHttp:
    """A minimal keep-alive HTTP/1.1 GET client: the load generator must cost far less CPU than
    the server it measures (httpx costs ~ms per request, as much as the api itself)."""

    def __init__(self, host: str, port: int) -> None:
        self.host, self.port = host, port
        self.reader: asyncio.StreamReader | None = None
        self.writer: asyncio.StreamWriter | None = None

    async def get(self, path: str) -> int:
        if self.writer is None:
            self.reader, self.writer = await asyncio.open_connection(self.host, self.port)
        self.writer.write(f"GET {path} HTTP/1.1\r\nHost: {self.host}\r\n\r\n".encode())
        head = await self.reader.readuntil(b"\r\n\r\n")
        status = int(head.split(b" ", 2)[1])
        length = 0
        for line in head.split(b"\r\n"):
            if line[:15].lower() == b"content-length:":
                length = int(line[15:])
        await self.reader.readexactly(length)
        return status

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


async def client_loop(base: str, trial_id: str, stop_at: float, rate_hz: float, seed: int,
                      latencies: list[float], errors: list[str], warmup_s: float = 1.0) -> None:
    """One client: requests on a fixed schedule (open loop), latency from the scheduled time.

    The first ``warmup_s`` (50 connections opening at once) is not counted.
    """
    rng = random.Random(seed)
    paths = ["/status"] * 6 + ["/trials?limit=20"] * 2 + ["/params", f"/trials/{trial_id}"]
    host, port = base.removeprefix("http://").split(":")
    http = RawHttp(host, int(port))
    due = time.monotonic() + rng.uniform(0, 1 / rate_hz)  # spread the clients' phases
    counted_from = time.monotonic() + warmup_s
    try:
        for _ in range(MAX_REQUESTS_PER_CLIENT):
            if due >= stop_at:
                return
            await asyncio.sleep(max(0.0, due - time.monotonic()))
            path = "/api/v1" + rng.choice(paths)
            try:
                status = await asyncio.wait_for(http.get(path), timeout=10.0)
                if status != 200:
                    errors.append(f"{path}: {status}")
            except (OSError, asyncio.IncompleteReadError, TimeoutError) as exc:
                errors.append(f"{path}: {type(exc).__name__}")
                http.close()
                http = RawHttp(host, int(port))
            if due >= counted_from:
                latencies.append((time.monotonic() - due) * 1e3)
            due += 1 / rate_hz
    finally:
        http.close()


async def telemetry_client(base: str, stop_at: float, counts: dict) -> None:
    from websockets.asyncio.client import connect

    url = base.replace("http", "ws") + "/api/v1/telemetry?rate_hz=500"
    async with connect(url) as ws:
        while time.monotonic() < stop_at:
            try:
                msg = json.loads(await asyncio.wait_for(ws.recv(), timeout=1.0))
            except TimeoutError:
                continue
            counts["samples"] += len(msg.get("ticks", []))
            counts["dropped"] = msg.get("dropped", 0)


def loop_figures(trial: dict) -> dict:
    log = read_trial_log(trial["mcap_path_local"])
    cols = log.columns
    return {"ticks": len(cols["tick"]), "lateness_us": percentiles(cols["lateness_us"]),
            "tet_us": percentiles(cols["tet_us"])}


async def bench(base: str, data_dir: Path, args: argparse.Namespace) -> dict:
    headers = {"Authorization": f"Bearer {TOKEN}"}
    async with httpx.AsyncClient(base_url=base + "/api/v1", headers=headers,
                                 timeout=330.0) as api:
        results = {}
        for label, load in (("no load", False), (f"{args.clients} clients", True)):
            status_before = (await api.get("/status")).json().get("timing")
            created = await run_trial(api, args.duration_s)
            latencies: list[float] = []
            errors: list[str] = []
            counts = {"samples": 0, "dropped": 0}
            tasks = []
            if load:
                stop_at = time.monotonic() + args.duration_s
                tasks = [asyncio.create_task(client_loop(base, created["id"], stop_at,
                                                         args.rate_hz, i, latencies, errors))
                         for i in range(args.clients)]
                tasks.append(asyncio.create_task(telemetry_client(base, stop_at, counts)))
            status_during = None
            if load:
                await asyncio.sleep(args.duration_s / 2)  # a mid-trial reading for the report
                status_during = (await api.get("/status")).json().get("timing")
            await asyncio.gather(*tasks)
            trial = await wait_trial(api, created["id"])
            if trial["status"] != "done":
                print(f"{label}: trial {trial['status']}: {trial['error']}", file=sys.stderr)
                await api.post("/recover")  # the figures of a faulted trial still count
            trial["mcap_path_local"] = Path(data_dir) / "trials" / f"{created['id']}.mcap"
            results[label] = {
                "trial": trial["status"], "loop": loop_figures(trial),
                "status_before": status_before, "status_during": status_during,
                "api_ms": percentiles(latencies, (50, 90, 99)), "requests": len(latencies),
                "errors": len(errors), "telemetry": counts,
            }
        return results


def report(results: dict, args: argparse.Namespace) -> None:
    print(f"hilctl API isolation: {args.clients} clients × {args.rate_hz:g} req/s, "
          f"{args.duration_s:g} s trials, simulated rig, loopback")
    print(f"{'condition':<14} {'ticks':>7} {'late p50':>9} {'late p99':>9} {'late p99.9':>10} "
          f"{'late max':>9} {'TET p99':>8} {'API p50':>8} {'API p99':>8} {'req':>7} {'err':>4}")
    for label, r in results.items():
        late, tet, api = r["loop"]["lateness_us"], r["loop"]["tet_us"], r["api_ms"]
        print(f"{label:<14} {r['loop']['ticks']:>7} {late['p50']:>8.1f}µ {late['p99']:>8.1f}µ "
              f"{late['p99.9']:>9.1f}µ {late['max']:>8.0f}µ {tet['p99']:>7.1f}µ "
              f"{api.get('p50', float('nan')):>6.2f}ms {api.get('p99', float('nan')):>6.2f}ms "
              f"{r['requests']:>7} {r['errors']:>4}")
    base, loaded = results["no load"], results[f"{args.clients} clients"]
    ratio = loaded["loop"]["lateness_us"]["p99.9"] / base["loop"]["lateness_us"]["p99.9"]
    print(f"loop p99.9 lateness under load: {ratio:.2f}× unloaded (target ≤ 1.20×); "
          f"API p99 {loaded['api_ms']['p99']:.2f} ms (target ≤ 20 ms)")
    tel = loaded["telemetry"]
    print(f"telemetry client at 500 Hz: {tel['samples']} samples, {tel['dropped']} dropped")
    print("GET /status timing (cumulative, loop's own histograms): before load "
          f"{json.dumps(loaded['status_before'])}; during {json.dumps(loaded['status_during'])}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--clients", type=int, default=50)
    p.add_argument("--duration-s", type=float, default=20.0)
    p.add_argument("--rate-hz", type=float, default=4.0,
                   help="requests per second of each client (default 4: 200/s for 50)")
    p.add_argument("--client-nice", type=int, default=10, choices=range(20), metavar="0..19",
                   help="niceness of this load generator (default 10)")
    p.add_argument("--json", action="store_true", help="also print the raw results as JSON")
    args = p.parse_args()
    if not (1 <= args.clients <= 200 and 1 <= args.duration_s <= 120
            and 0 < args.rate_hz <= 100):
        raise SystemExit("--clients must be in [1, 200], --duration-s in [1, 120] and "
                         "--rate-hz in (0, 100]")
    with tempfile.TemporaryDirectory() as tmp:
        # overruns are what is measured here, so they are counted, not turned into faults
        proc, base = start_server(Path(tmp), TOKEN, "--overrun-policy", "skip")
        # the clients would be other machines; here they share two cores with the rig, so the
        # generator yields to it (the api itself runs at nice 5, the loop SCHED_FIFO)
        os.setpriority(os.PRIO_PROCESS, 0, args.client_nice)
        try:
            results = asyncio.run(bench(base, Path(tmp), args))
        finally:
            proc.terminate()
            proc.wait(30)
    report(results, args)
    if args.json:
        print(json.dumps(results, default=str))


if __name__ == "__main__":
    main()
