"""The ``hilctl`` command: one sub-command per module in :mod:`hilctl.commands`.

Each command module exposes ``register(subparsers)``, which adds its parser and sets ``run`` to a
function of the parsed arguments returning the exit status. Errors the user can fix are printed as
one message, never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import signal
import sys
import threading
from collections.abc import Sequence

from pydantic import ValidationError

import hilctl
from drivers.interfaces import ConfigurationError
from hilctl import __version__
from hilctl.errors import UserError
from hilctl.safety import SafetyLimits
from virtual_env.hil import CouplingParams
from virtual_env.params import describe_validation_error

#: Command modules, in the order ``hilctl --help`` lists them.
COMMANDS = [
    "hilctl.commands.simulate",
    "hilctl.commands.run",
    "hilctl.commands.serve",
    "hilctl.commands.protocol",
    "hilctl.commands.calibration",
    "hilctl.commands.analyze",
    "hilctl.commands.report",
    "hilctl.commands.sweep",
    "hilctl.commands.replay",
    "hilctl.commands.recover",
    "hilctl.commands.ddf",
    "hilctl.commands.workloop",
    "hilctl.commands.rig_sim",
    "hilctl.commands.loop",
    "hilctl.commands.bench",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="hilctl", description=hilctl.__doc__)
    parser.add_argument("--version", action="version", version=f"hilctl {__version__}")
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMANDS:
        importlib.import_module(name).register(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    # SIGTERM (docker stop, systemd, the service) stops a command like Ctrl-C: its finally
    # blocks make the rig safe and finish the trial file (uvicorn and rig-sim install their own)
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, signal.default_int_handler)
    try:
        return int(args.run(args) or 0)
    except ValidationError as exc:
        # the models commands build from flags, so each message gives the allowed range
        details = describe_validation_error(exc, (CouplingParams, SafetyLimits))
        print(f"hilctl {args.command}: invalid parameters:\n{details}", file=sys.stderr)
    except (UserError, ConfigurationError) as exc:  # a rig file's problems, one line each
        print(f"hilctl {args.command}: {exc}", file=sys.stderr)
    except KeyboardInterrupt:
        print(f"hilctl {args.command}: interrupted", file=sys.stderr)
        return 130
    return 2


if __name__ == "__main__":
    sys.exit(main())
