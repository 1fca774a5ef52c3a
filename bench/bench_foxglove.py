"""Does a Foxglove live view cost the loop? Tick time with and without a connected client.

Starts ``hilctl serve --sim --foxglove`` on free loopback ports and runs trials side by side,
alternating: one with no Foxglove client, one with a client subscribed to every channel and
reading all it is sent (``foxglove.sdk.v1`` over ``websockets``). Prints, per condition, the
loop's TET and lateness percentiles read from the trials' own MCAP files (every tick), and the
ratio of each figure with the client to without. Prints figures; never pass/fail.

    .venv/bin/python bench/bench_foxglove.py [--duration-s 20] [--pairs 2]

Target (issue 24): the tick time changes by at most 5 % with a client connected.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import tempfile
from pathlib import Path

import httpx
import numpy as np
from bench_api_load import TOKEN, free_port, percentiles, run_trial, start_server, wait_trial
from websockets.asyncio.client import connect

from hilctl.recording.trial_log import read_trial_log


async def foxglove_client(port: int, counts: dict[str, int]) -> None:
    """Subscribe to every channel and read until cancelled."""
    async with connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"]) as ws:
        await ws.recv()  # serverInfo
        channels = json.loads(await ws.recv())["channels"]
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
            {"id": i, "channelId": c["id"]} for i, c in enumerate(channels, start=1)]}))
        async for frame in ws:
            counts["messages"] += isinstance(frame, bytes)


async def one_trial(api: httpx.AsyncClient, duration_s: float, port: int | None
                    ) -> tuple[dict, int]:
    counts = {"messages": 0}
    client = asyncio.create_task(foxglove_client(port, counts)) if port else None
    created = await run_trial(api, duration_s)
    trial = await wait_trial(api, created["id"])
    if client is not None:
        client.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await client
    return trial, counts["messages"]


async def tick_columns(api: httpx.AsyncClient, trial: dict, scratch: Path
                       ) -> dict[str, np.ndarray]:
    """The trial's columns, from its file as the API serves it."""
    path = scratch / f"{trial['id']}.mcap"
    path.write_bytes((await api.get(trial["mcap_url"].removeprefix("/api/v1"))).content)
    return read_trial_log(path).columns


async def bench(base: str, port: int, scratch: Path, args: argparse.Namespace) -> None:
    headers = {"Authorization": f"Bearer {TOKEN}"}
    columns: dict[str, dict[str, list[np.ndarray]]] = {"no client": {}, "client": {}}
    messages = 0
    async with httpx.AsyncClient(base_url=base + "/api/v1", headers=headers,
                                 timeout=args.duration_s + 300) as api:
        for _ in range(args.pairs):
            for label, fox in (("no client", None), ("client", port)):
                trial, n = await one_trial(api, args.duration_s, fox)
                messages += n
                if trial["status"] != "done":
                    raise SystemExit(f"trial {trial['id']}: {trial['status']}: {trial}")
                cols = await tick_columns(api, trial, scratch)
                for name in ("tet_us", "lateness_us"):
                    columns[label].setdefault(name, []).append(cols[name])
    figures = {label: {name: percentiles(np.concatenate(parts), (50, 99))
                       for name, parts in by_name.items()} for label, by_name in columns.items()}
    print(f"{args.pairs} pair(s) of {args.duration_s:g} s trials; the client received "
          f"{messages} messages")
    for name in ("tet_us", "lateness_us"):
        for q in ("p50", "p99"):
            without, with_ = figures["no client"][name][q], figures["client"][name][q]
            ratio = with_ / without if without else float("nan")
            print(f"  {name} {q}: no client {without:7.2f}  client {with_:7.2f}  "
                  f"ratio {ratio:.3f}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration-s", type=float, default=20.0)
    p.add_argument("--pairs", type=int, default=2)
    args = p.parse_args()
    port = free_port()
    with tempfile.TemporaryDirectory() as data:
        # a shared machine's stalls must not end a trial: the figures are what is compared
        proc, base = start_server(Path(data), TOKEN, "--foxglove", f"127.0.0.1:{port}",
                                  "--overrun-policy", "skip", "--sample-timeout-ticks", "4000")
        try:
            asyncio.run(bench(base, port, Path(data), args))
        finally:
            proc.terminate()
            proc.wait(30)


if __name__ == "__main__":
    main()
