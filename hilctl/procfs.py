"""What ``/proc`` says of processes and their threads: the fields of their ``stat`` lines.

One parser for the service (its process groups, its zombies) and the loop's CPU shield (every
thread's parent, flags and start time), because the line has one trap: the command name, in
parentheses, may itself hold spaces and parentheses, so the fields are split after its last
``)``.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

PROC = Path("/proc")


def stat_fields(path: Path) -> list[str] | None:
    """The fields of a ``stat`` file from the state on (``proc(5)``'s field 3 is index 0), or
    None when the process or thread has ended meanwhile."""
    try:
        stat = path.read_text()
    except OSError:
        return None
    return stat[stat.rindex(")") + 2:].split()


def processes() -> Iterator[tuple[int, list[str]]]:
    """Each process now, as (pid, :func:`stat_fields`)."""
    for entry in os.scandir(PROC):
        if entry.name.isdigit() and (fields := stat_fields(Path(entry.path, "stat"))):
            yield int(entry.name), fields
