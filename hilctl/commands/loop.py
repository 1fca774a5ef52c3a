"""``hilctl loop``: the long-lived loop process (the operator service starts it)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

from hilctl.commands.run import add_rig_arguments, loop_settings_from_args
from hilctl.errors import UserError
from hilctl.output_paths import output_dir, socket_path

if TYPE_CHECKING:
    from hilctl.runtime.daemon import LoopConfig


def configure(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Own one rig and run trials on command over a Unix socket (newline-"
        "delimited JSON: status, start_trial, set_params, estop, recover, stop_trial, "
        "shutdown).")
    p.add_argument("--socket", type=socket_path, metavar="PATH", help="command socket to create")
    p.add_argument("--data-dir", type=output_dir, default="data", metavar="DIR",
                   help="trial files must lie inside it (default ./data)")
    p.add_argument("--config-json", metavar="JSON",
                   help="the whole configuration as one JSON object (how hilctl serve starts "
                        "the loop); replaces every other flag")
    add_rig_arguments(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from hilctl.runtime.daemon import run_daemon

    return run_daemon(loop_config(args))


def loop_config(args: argparse.Namespace) -> LoopConfig:
    """The loop's configuration: the JSON given whole, or built from the flags."""
    from hilctl.runtime.daemon import LoopConfig

    if args.config_json is not None:
        return LoopConfig.model_validate_json(args.config_json)
    if args.socket is None:
        raise UserError("--socket is required (or --config-json)")
    return LoopConfig(**dict(loop_settings_from_args(args)), socket_path=Path(args.socket),
                      data_dir=Path(args.data_dir))
