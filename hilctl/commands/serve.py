"""``hilctl serve``: the operator service (API + web page) with the loop running under it."""

from __future__ import annotations

import argparse
import os
import socket
from pathlib import Path
from typing import TYPE_CHECKING

from hilctl.children import lock_data_dir, python_argv
from hilctl.commands.run import add_coupling_arguments, coupling_from_args
from hilctl.echo import echo
from hilctl.errors import UserError
from hilctl.output_paths import output_dir
from hilctl.runtime.rigs import (
    DEFAULT_SIM_PROTOCOL,
    DEFAULT_SIM_TRANSPORT,
    SIM_PROTOCOLS,
    SIM_TRANSPORTS,
)
from hilctl.runtime.safety import OverrunMode

if TYPE_CHECKING:
    from hilctl.runtime.daemon import LoopConfig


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
    p.add_argument("--data-dir", type=output_dir, default=None, metavar="DIR",
                   help="registry, trial files, protocols and the token (default ./data)")
    p.add_argument("--overrun-policy", choices=[m.value for m in OverrunMode],
                   help="the loop's policy for missed deadlines (default: the loop's)")
    p.add_argument("--sample-timeout-ticks", type=int, default=None, metavar="N",
                   help="the loop's sensor-timeout budget (default: the rig configuration's; "
                        "100 on the simulated rig)")
    p.add_argument("--keep-cpu-awake", action="store_true",
                   help="the loop keeps its CPU (and the simulated rig's) from idling during "
                        "trials (see hilctl run --help)")
    p.add_argument("--share-cpu", action="store_true",
                   help="let other tasks run on the loop's CPU during trials (by default they "
                        "are moved off it for each trial; see hilctl run --help)")
    p.add_argument("--start-trial", type=float, default=None, metavar="DURATION_S",
                   help="once the loop is up, run one trial of the default parameters this "
                        "long (see it on the page and in GET /api/v1/trials)")
    p.add_argument("--seed", type=int, default=0,
                   help="with --sim: the simulated preparation (default 0: the default one)")
    p.add_argument("--sim-transport", choices=SIM_TRANSPORTS, default=DEFAULT_SIM_TRANSPORT,
                   help="with --sim: pseudo-terminals, loopback TCP or Unix sockets "
                        "(default %(default)s)")
    p.add_argument("--protocol", choices=SIM_PROTOCOLS, default=DEFAULT_SIM_PROTOCOL,
                   help="with --sim: hilctl's own frames, or CANopen slaves (default "
                        "%(default)s)")
    add_coupling_arguments(p)
    p.add_argument("--foxglove", nargs="?", const="127.0.0.1:8765", default=None,
                   metavar="HOST:PORT",
                   help="also serve the telemetry on Foxglove's WebSocket protocol, on the "
                        "trial file's topics and schemas (default address %(const)s; off "
                        "unless given)")
    p.add_argument("--access-log", action="store_true",
                   help="log every request (off by default: it costs CPU the loop may need)")
    p.set_defaults(run=run)


def loop_command(config: LoopConfig) -> list[str]:
    """``hilctl loop`` for this service (it starts its recorder, and rig-sim for ``sim``),
    its configuration handed over whole."""
    return python_argv("hilctl.cli", "loop", "--config-json", config.model_dump_json())


def service_loop_config(args: argparse.Namespace, rig: str, data_dir: Path, socket_path: Path
                        ) -> LoopConfig:
    from hilctl.runtime.daemon import LoopConfig
    from hilctl.runtime.safety import SafetyLimits

    limits = SafetyLimits() if args.overrun_policy is None else SafetyLimits(
        overrun_mode=args.overrun_policy)
    return LoopConfig(socket_path=socket_path, data_dir=data_dir, rig=rig,
                      coupling=coupling_from_args(args), limits=limits, seed=args.seed,
                      sample_timeout_ticks=args.sample_timeout_ticks,
                      keep_cpu_awake=args.keep_cpu_awake, shield_cpu=not args.share_cpu,
                      sim_transport=args.sim_transport, sim_protocol=args.protocol)


def run(args: argparse.Namespace) -> int:
    import uvicorn

    from hilctl.api.app import create_app
    from hilctl.api.auth import ensure_token
    from hilctl.api.settings import Settings, host_port
    from hilctl.api.transport import JsonRefusalsProtocol

    if args.foxglove is not None:
        try:
            foxglove = host_port(args.foxglove)
        except ValueError as exc:
            raise UserError(f"--foxglove {exc}") from None
    overrides = {k: v for k, v in (("host", args.host), ("port", args.port),
                                   ("data_dir", args.data_dir), ("foxglove", args.foxglove),
                                   ("start_trial_s", args.start_trial)) if v is not None}
    settings = Settings(**overrides)
    settings = settings.model_copy(update={"data_dir": settings.data_dir.resolve()})
    # anything standing there is the rig file loader's to read or refuse by its type
    if args.rig is not None and not Path(args.rig).exists():
        raise UserError(f"--rig {echo(args.rig)}: no such file")
    rig = "sim" if args.sim else str(Path(args.rig).resolve()) if args.rig else None
    # the loop's configuration first: a rig file refused leaves nothing behind
    config = (service_loop_config(args, rig, settings.data_dir, settings.socket_path)
              if rig is not None else None)
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    if config is not None:
        # one service and loop per data directory: the lock is taken before anything starts
        # and kept for the service's life; the loop it starts inherits it
        lock_fd = lock_data_dir(settings.data_dir)
        settings = settings.model_copy(update={
            "loop_command": loop_command(config.model_copy(update={"lock_fd": lock_fd})),
            "loop_lock_fd": lock_fd})
    _check_can_listen(settings.host, settings.port)  # before the loop and the rig are started
    if args.foxglove is not None:
        _check_can_listen(*foxglove, flag="--foxglove")
    token, generated = ensure_token(settings)
    if generated:
        print(f"hilctl serve: API token (shown once; stored in {settings.token_path}, mode "
              f"0600):\n  {token}", flush=True)
    print(f"hilctl serve: http://{settings.host}:{settings.port}/  (API /api/v1, docs /docs)",
          flush=True)
    uvicorn.run(create_app(settings), host=settings.host, port=settings.port,
                log_level="info", access_log=args.access_log, ws="websockets-sansio",
                http=JsonRefusalsProtocol, timeout_graceful_shutdown=5)
    return 0


def _check_can_listen(host: str, port: int, flag: str = "") -> None:
    """A port in use is one clear error, not a loop and a rig started and stopped again."""
    try:
        family = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)[0][0]
        socket.create_server((host, port), family=family).close()
    except OSError as exc:
        reason = os.strerror(exc.errno) if exc.errno else str(exc)
        where = f"{flag} {host}:{port}" if flag else f"--host {host} --port {port}"
        raise UserError(f"{where}: cannot listen there ({reason})") from None
