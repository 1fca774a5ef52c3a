"""How hilctl's processes say what happens to them: one ``configure(prefix)`` at each entry point.

Modules log through ``logging.getLogger(__name__)``; the process that runs them (the loop, the
service, rig-sim, a recorder) decides where the lines go. They go to stderr as the processes'
messages always read, ``recorder: 1200 ticks to trial.mcap, ring drops 0`` or ``hilctl loop:
warning: SCHED_FIFO priority 80 refused: ...``, so an operator reading a terminal, the service's
log or a test grepping stderr sees the same text. What a command answers stays a ``print`` to
stdout.

Only our own packages log their information lines; other libraries keep logging's default of
warnings and above, so a dependency's chatter does not join the operator's terminal.
"""

from __future__ import annotations

import logging
import sys

#: The loggers whose information lines are shown: our packages, and the module a process runs as
#: ``python -m`` (its ``__name__`` is ``__main__``: the recorder).
OWN_LOGGERS = ("hilctl", "__main__")


class _PrefixFormatter(logging.Formatter):
    """``prefix: message``; a warning or worse also names its level, ``prefix: warning: ...``."""

    def __init__(self, prefix: str) -> None:
        super().__init__()
        self.prefix = prefix

    def format(self, record: logging.LogRecord) -> str:
        level = f"{record.levelname.lower()}: " if record.levelno >= logging.WARNING else ""
        return f"{self.prefix}: {level}{super().format(record)}"


class _StderrHandler(logging.Handler):
    """Writes to the ``sys.stderr`` of the moment, not the one of configure(): a test that
    redirects stderr around ``hilctl.cli.main`` reads the lines."""

    def emit(self, record: logging.LogRecord) -> None:
        try:
            sys.stderr.write(self.format(record) + "\n")
            sys.stderr.flush()
        except Exception:
            self.handleError(record)


def configure(prefix: str) -> None:
    """Send this process's log lines to stderr as ``prefix: ...``.

    A second call (a test running several commands in one process) replaces the first's handler
    instead of printing every line twice.
    """
    root = logging.getLogger()
    for handler in [h for h in root.handlers if isinstance(h, _StderrHandler)]:
        root.removeHandler(handler)
    handler = _StderrHandler()
    handler.setFormatter(_PrefixFormatter(prefix))
    root.addHandler(handler)
    for name in OWN_LOGGERS:
        logging.getLogger(name).setLevel(logging.INFO)
