"""Other processes, seen through ``/proc``: a command's descendants (rig-sim runs in a session of
its own, so a process group does not hold them all), and waiting for them to end."""

from __future__ import annotations

import os
import time
from collections.abc import Iterable
from pathlib import Path

GUARD_S = 60.0  # a failure guard only: every wait is for a condition


def _stat(pid: int) -> tuple[str, int] | None:
    """(state, parent pid) of ``pid``, or None if it is gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return fields[0], int(fields[1])


def alive(pid: int) -> bool:
    """``pid`` runs (a zombie has ended: only its exit status waits to be collected)."""
    stat = _stat(pid)
    return stat is not None and stat[0] != "Z"


def descendants(pid: int) -> dict[int, str]:
    """Every live descendant of ``pid``: pid → command line (arguments joined by spaces)."""
    children: dict[int, list[int]] = {}
    for entry in os.scandir("/proc"):
        if entry.name.isdigit() and (stat := _stat(int(entry.name))) and stat[0] != "Z":
            children.setdefault(stat[1], []).append(int(entry.name))
    found: dict[int, str] = {}
    todo = [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            try:
                cmdline = Path(f"/proc/{child}/cmdline").read_bytes()
            except OSError:  # it ended while we looked
                continue
            found[child] = cmdline.replace(b"\0", b" ").decode(errors="replace")
            todo.append(child)
    return found


def wait_until(condition, what: str) -> None:
    """Poll a condition another process makes true (there is no event for another's state)."""
    deadline = time.monotonic() + GUARD_S
    while not condition():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.01)


def wait_until_gone(pids: Iterable[int], what: str) -> None:
    pids = list(pids)
    wait_until(lambda: not any(map(alive, pids)), what)


def names_a_lost_link(detail: str) -> bool:
    """A link-down fault's detail names the link that went: rig-sim's death takes both, and the
    loop reports the one it read first (the CAN adapter or the stimulator)."""
    return "adapter disconnected" in detail or (
        "stimulator" in detail and "disconnected" in detail)
