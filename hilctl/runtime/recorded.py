"""A trial recorded by a recorder process, and the trial's account of how that recorder ended.

The file is the trial's record: a trial whose recorder did not finish its file is not ``done``,
whatever the ticks did. A recorder seen gone during the trial ends it on a ``recorder`` fault on
that tick (:meth:`~hilctl.recording.recorder.RecorderLink.reader_gone`); one that died after the
last tick, before finishing the file, is found here when its exit status is read. Either way the
trial is ``failed``, and its ``recorder`` fault says how many ticks the file holds of those the
trial ran, and the command that rebuilds it.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from hilctl.recording.recorder import RecorderLink, exit_text, recording
from hilctl.recording.recovery import survey_trial_log
from hilctl.runtime.interfaces import RecordSink
from hilctl.runtime.rigs import LockstepRing
from hilctl.runtime.safety import with_fault_words
from hilctl.runtime.status import TrialStatus, TrialSummary


def run_recorded(out: Path, metadata: Mapping[str, Mapping[str, Any]], dt_s: float,
                 run: Callable[[RecordSink], TrialSummary], *, lockstep: bool = False,
                 on_start: Callable[[RecorderLink], None] | None = None,
                 start_time_ns: int | None = None) -> TrialSummary:
    """``run`` the trial into a fresh recorder writing ``out``; the summary, failed on a
    ``recorder`` fault if the recorder ended other than cleanly. ``lockstep``: the loop waits for
    a recorder that falls behind (:class:`~hilctl.runtime.rigs.LockstepRing`). ``on_start`` is
    told the link before the first tick (the loop daemon names the ring to the telemetry).
    ``start_time_ns``: where the file's tick 0 sits on the time axis (by default now)."""
    with recording(out, metadata, dt_s, start_time_ns) as link:
        if on_start is not None:
            on_start(link)
        summary = run(LockstepRing(link) if lockstep else link)
    status = link.process.returncode
    if status != 0:
        account_for_lost_recorder(summary, out, status)
    return summary


def account_for_lost_recorder(summary: TrialSummary, out: Path, status: int) -> None:
    """The trial failed: its recorder ended with ``status``; say what the file holds."""
    fault = next((f for f in reversed(summary.faults) if f.get("reason") == "recorder"), None)
    if fault is None:  # it ended after the last tick, before it had finished the file
        fault = {"tick": max(summary.ticks - 1, 0), "reason": "recorder", "driver_faults": 0,
                 "detail": f"{exit_text(status)} after the trial's last tick, before it had "
                           "finished the trial file"}
        summary.faults.append(fault)
    try:
        report = survey_trial_log(out)
        held: int | None = report.ticks
        fault["file"] = (f"{out} holds {report.ticks} of the {summary.ticks} ticks the trial "
                         f"ran ({report.status})")
    except (OSError, ValueError) as exc:
        held = None
        fault["file"] = f"{out} could not be read: {exc}"
    fault["ticks_in_file"] = held
    fault["ticks_run"] = summary.ticks
    fault["recover"] = f"hilctl recover {out}"  # rebuilds the index of what the file holds
    fault.update(with_fault_words(fault))  # its words say all of it
    summary.status = TrialStatus.FAILED
