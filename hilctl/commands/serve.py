"""``hilctl serve``: the operator service (API + web page) with the loop running under it."""

from __future__ import annotations

import argparse
import os
import socket
from pathlib import Path

from hilctl.children import check_data_dir_free, python_argv
from hilctl.commands.run import add_coupling_arguments, coupling_argv, coupling_from_args
from hilctl.errors import UserError
from hilctl.safety import OverrunMode
from virtual_env.hil import CouplingParams


def configure(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Start the API process and, under it, the real-time loop (which starts its "
        "recorder, and rig-sim with --sim). Binds loopback unless told otherwise. "
        "Without --sim or --rig no loop is started: the service attaches to a loop "
        "already listening on the data dir's socket, or serves the registry alone.")
    rig = p.add_mutually_exclusive_group()
    rig.add_argument("--sim", action="store_true",
                     help="simulated rig: rig-sim on pseudo-terminals, same wire protocols")
    rig.add_argument("--rig", metavar="CONFIG.toml", help="bench rig configuration")
    p.add_argument("--host", default=None, help="bind address (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=None, help="port (default 8000)")
    p.add_argument("--data-dir", default=None, metavar="DIR",
                   help="registry, trial files, protocols and the token (default ./data)")
    p.add_argument("--overrun-policy", choices=[m.value for m in OverrunMode],
                   help="the loop's policy for missed deadlines (default: the loop's)")
    p.add_argument("--sample-timeout-ticks", type=int, default=None, metavar="N",
                   help="the loop's sensor-timeout budget (default: the rig configuration's; "
                        "100 on the simulated rig)")
    p.add_argument("--keep-cpu-awake", action="store_true",
                   help="the loop keeps its CPU (and the simulated rig's) from idling during "
                        "trials (see hilctl run --help)")
    p.add_argument("--start-trial", type=float, default=None, metavar="DURATION_S",
                   help="once the loop is up, run one trial of the default parameters this "
                        "long (see it on the page and in GET /api/v1/trials)")
    p.add_argument("--seed", type=int, default=0,
                   help="with --sim: the simulated preparation (default 0: the default one)")
    add_coupling_arguments(p)
    p.add_argument("--access-log", action="store_true",
                   help="log every request (off by default: it costs CPU the loop may need)")
    p.set_defaults(run=run)


def loop_command(rig: str, data_dir: Path, socket: Path, coupling: CouplingParams,
                 overrun_policy: str | None = None, sample_timeout_ticks: int | None = None,
                 keep_cpu_awake: bool = False, seed: int = 0) -> list[str]:
    """``hilctl loop`` for this service (it starts its recorder, and rig-sim for ``sim``)."""
    extra = [*coupling_argv(coupling), "--seed", str(seed)]
    if overrun_policy:
        extra += ["--overrun-policy", overrun_policy]
    if sample_timeout_ticks is not None:
        extra += ["--sample-timeout-ticks", str(sample_timeout_ticks)]
    if keep_cpu_awake:
        extra.append("--keep-cpu-awake")
    return python_argv("hilctl.cli", "loop", "--socket", str(socket), "--data-dir",
                       str(data_dir), "--rig", rig, *extra)


def run(args: argparse.Namespace) -> int:
    import uvicorn

    from hilctl.api.app import create_app
    from hilctl.api.auth import ensure_token
    from hilctl.api.settings import Settings

    overrides = {k: v for k, v in (("host", args.host), ("port", args.port),
                                   ("data_dir", args.data_dir),
                                   ("start_trial_s", args.start_trial)) if v is not None}
    settings = Settings(**overrides)
    settings = settings.model_copy(update={"data_dir": settings.data_dir.resolve()})
    if args.rig is not None and not Path(args.rig).is_file():
        raise UserError(f"--rig {args.rig}: no such file")
    rig = "sim" if args.sim else str(Path(args.rig).resolve()) if args.rig else None
    if rig is not None:
        settings = settings.model_copy(update={
            "loop_command": loop_command(rig, settings.data_dir, settings.socket_path,
                                         coupling_from_args(args), args.overrun_policy,
                                         args.sample_timeout_ticks, args.keep_cpu_awake,
                                         args.seed)})
    _check_can_listen(settings.host, settings.port)  # before the loop and the rig are started
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    if rig is not None:  # one loop per data directory (the loop holds the lock)
        check_data_dir_free(settings.data_dir)
    token, generated = ensure_token(settings)
    if generated:
        print(f"hilctl serve: API token (shown once; stored in {settings.token_path}, mode "
              f"0600):\n  {token}", flush=True)
    print(f"hilctl serve: http://{settings.host}:{settings.port}/  (API /api/v1, docs /docs)",
          flush=True)
    uvicorn.run(create_app(settings), host=settings.host, port=settings.port,
                log_level="info", access_log=args.access_log, ws="websockets-sansio",
                timeout_graceful_shutdown=5)
    return 0


def _check_can_listen(host: str, port: int) -> None:
    """A port in use is one clear error, not a loop and a rig started and stopped again."""
    try:
        family = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)[0][0]
        socket.create_server((host, port), family=family).close()
    except OSError as exc:
        reason = os.strerror(exc.errno) if exc.errno else str(exc)
        raise UserError(f"--host {host} --port {port}: cannot listen there ({reason})") from None
