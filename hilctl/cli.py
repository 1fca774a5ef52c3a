"""The ``hilctl`` command: one sub-command per module in :mod:`hilctl.commands`.

Each command module exposes ``configure(parser)``, which adds its arguments and sets ``run`` to a
function of the parsed arguments returning the exit status (and may set ``log_prefix``, the name
its process's log lines start with, ``hilctl COMMAND`` by default: :mod:`hilctl.logs`). Only the
module of the command being run is imported: the others would load pydantic, numpy, numba,
matplotlib, scipy or FastAPI for nothing, and ``hilctl --help`` would take seconds instead of a
few tens of milliseconds. Errors the user can fix are printed as one message, never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import signal
import sys
import threading
from collections.abc import Sequence

import hilctl

#: name -> (module in hilctl.commands, one-line help), in the order ``hilctl --help`` lists them.
COMMANDS: dict[str, tuple[str, str]] = {
    "simulate": ("simulate", "run one trial offline (the thesis's simulation study)"),
    "run": ("run", "run one real-time trial on a rig"),
    "serve": ("serve", "run the operator service (API, web page) with the loop under it"),
    "protocol": ("protocol", "list, validate, plan and run experiment protocols"),
    "study": ("study", "run a study (the thesis's campaign), each trial predicted first"),
    "calibration": ("calibration", "list and show stimulation calibrations"),
    "analyze": ("analyze", "metrics, hop table, return map and timing of a trial log"),
    "report": ("report", "write an HTML report (figures and tables) of a trial or a run"),
    "export": ("export", "write a trial or a run as NWB, Parquet, MATLAB .mat or CSV"),
    "sweep": ("sweep", "run a grid of offline trials (thesis Figs 4-4, 4-5, D-1 – D-4)"),
    "replay": ("replay", "re-run a real-time trial from its log and compare every output"),
    "recover": ("recover", "rebuild the index of a trial file cut short by a crash"),
    "ddf": ("ddf", "import an Aurora Scientific .ddf file (work loop, twitch, tetanus)"),
    "workloop": ("workloop", "work and power per cycle of an Aurora .ddf work-loop trial"),
    "rig-sim": ("rig_sim", "simulated rig on pseudo-terminals (SLCAN + stimulator)"),
    "canopen": ("canopen", "the CANopen nodes on a rig's bus, one node's identity and state"),
    "loop": ("loop", "the loop process: one rig, trials on command (started by hilctl serve)"),
    "bench": ("bench", "benchmarks that print figures"),
}


class _VersionAction(argparse.Action):
    """``--version``, reading the installed version only when asked (importlib.metadata is slow
    to import)."""

    def __init__(self, option_strings: Sequence[str], dest: str = argparse.SUPPRESS,
                 **kwargs: object) -> None:
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS,
                         help="show program's version number and exit")

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        parser.exit(message=f"hilctl {hilctl.__version__}\n")


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The full parser, or with ``command`` one whose other sub-commands are names only."""
    parser = argparse.ArgumentParser(prog="hilctl", description=hilctl.__doc__)
    parser.add_argument("--version", action=_VersionAction)
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (module, help_text) in COMMANDS.items():
        p = subparsers.add_parser(name, help=help_text)
        if command is None or name == command:
            importlib.import_module(f"hilctl.commands.{module}").configure(p)
    return parser


def _command_in(argv: Sequence[str]) -> str:
    """The sub-command ``argv`` names: its first word not an option (``hilctl``'s own options,
    -h and --version, take no value), or '' for none."""
    return next((a for a in argv if not a.startswith("-")), "")


def main(argv: Sequence[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser(_command_in(argv)).parse_args(argv)
    from hilctl import logs

    logs.configure(getattr(args, "log_prefix", f"hilctl {args.command}"))
    # SIGTERM (docker stop, systemd, the service) stops a command like Ctrl-C: its finally
    # blocks make the rig safe and finish the trial file (uvicorn and rig-sim install their own)
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, signal.default_int_handler)
    try:
        return int(args.run(args) or 0)
    except KeyboardInterrupt:
        print(f"hilctl {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:
        message = _user_message(exc)
        if message is None:
            raise
        print(f"hilctl {args.command}: {message}", file=sys.stderr)
        return 2


def _user_message(exc: Exception) -> str | None:
    """The message of an error the user can fix, or None for a bug (shown with its traceback).
    The error types are imported here, once one was raised: they load pydantic."""
    from pydantic import ValidationError

    from hilctl.drivers.interfaces import ConfigurationError
    from hilctl.errors import UserError
    from hilctl.input_files import InputFileError
    from hilctl.output_paths import OutputPathError
    from hilctl.protocols.errors import ProtocolInputError

    if isinstance(exc, ValidationError):
        from hilctl.runtime.safety import SafetyLimits
        from hilctl.virtual_env.hil import CouplingParams
        from hilctl.virtual_env.params import describe_validation_error

        # the models commands build from flags, so each message gives the allowed range
        return "invalid parameters:\n" + describe_validation_error(
            exc, (CouplingParams, SafetyLimits))
    # a rig file's or a protocol's problems, one line each
    if isinstance(exc, UserError | ConfigurationError | ProtocolInputError | OutputPathError
                  | InputFileError):
        return str(exc)
    return None


if __name__ == "__main__":
    sys.exit(main())
