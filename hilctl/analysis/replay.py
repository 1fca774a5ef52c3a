"""Bit-exact replay: re-run the HIL tick on a trial's logged inputs and compare every output.

``update()`` is pure, so the logged force samples and parameter changes must reproduce the logged
phase, height, velocity, stimulation, pulses and length commands exactly. A tick the loop faulted
on carries the safe outputs (no stimulation, the previous command held) instead, and ends the
comparison, as it ended the trial.

A file that is damaged or cut short is refused, naming the first tick it lacks: a replay of part
of a trial must not read as the trial replayed. A readable file that holds less than the trial
ran (rebuilt by ``hilctl recover``, or its end never recorded) is replayed with a note saying so.
"""

from __future__ import annotations

from collections.abc import Callable
from contextlib import closing
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

from hilctl.errors import UserError
from hilctl.recording.trial_log import TrialLog, read_trial_log
from hilctl.runtime.safety import FaultReason
from hilctl.virtual_env.hil import CouplingParams, HilController
from hilctl.virtual_env.params import ModelParams, Trial, with_overrides

#: Outputs compared bit for bit, by their /hil/tick names.
COMPARED = ("phase", "y_m", "ydot_m_per_s", "stim", "pulse", "pulse_amplitude_v", "l_cmd_m")
_LOOP_FAULTS = sum(map(int, FaultReason))  # every loop bit, none of the drivers'
#: The tick columns a replay reads: its inputs and the outputs it compares.
REPLAYED_COLUMNS = ("force_n", "encoder_um", "fault_bits", *COMPARED)
#: Ticks turned into Python numbers at a time: a 10-minute trial's columns as lists of floats
#: would take 30 bytes a value, four times their arrays.
_REPLAY_BLOCK = 1 << 16


@dataclass(frozen=True)
class ReplayReport:
    ticks: int
    mismatched_ticks: int
    first_mismatch_tick: int | None
    first_mismatch_fields: tuple[str, ...] = ()
    note: str | None = None  # why the file may hold less than the trial ran (TrialLog.partial)

    def as_json(self) -> dict:
        return {"ticks": self.ticks, "mismatched_ticks": self.mismatched_ticks,
                "first_mismatch_tick": self.first_mismatch_tick, "complete": self.note is None,
                "note": self.note}


class TickBar(Protocol):
    """Told the ticks as they are replayed, a block at a time (tqdm's bar is one)."""

    def update(self, n: int) -> object: ...

    def close(self) -> object: ...


#: Given the number of ticks to replay, the bar that shows them (``hilctl replay`` passes a
#: progress bar on a terminal).
TickProgress = Callable[[int], TickBar]


class _NoBar:
    """The bar of a replay nobody watches."""

    def __init__(self, total_ticks: int) -> None:
        pass

    def update(self, n: int) -> None:
        pass

    def close(self) -> None:
        pass


def replay(path: str | Path, progress: TickProgress = _NoBar) -> ReplayReport:
    """Replay a real-time trial file; raises UserError if it is not one, or is damaged or cut
    short."""
    try:
        log = read_trial_log(path, REPLAYED_COLUMNS)
    except (OSError, ValueError) as exc:
        raise UserError(f"{path}: cannot read the trial file ({exc})") from None
    if (problem := log.problem()) is not None:
        raise UserError(f"{path}: {problem}")
    return replay_log(log, str(path), progress)


def replay_log(log: TrialLog, name: str = "trial", progress: TickProgress = _NoBar
               ) -> ReplayReport:
    meta = log.metadata
    if "hilctl.loop" not in meta or "l_cmd_m" not in log.columns:
        raise UserError(f"{name}: no real-time tick data (hilctl.loop metadata, l_cmd_m); "
                        f"only files written by 'hilctl run' can be replayed")
    missing = [n for n in ("hilctl.params", "hilctl.trial") if n not in meta] + [
        c for c in REPLAYED_COLUMNS if c not in log.columns]
    if missing:
        raise UserError(f"{name}: {', '.join(missing)} missing (the file is damaged, or "
                        f"'hilctl recover' had to leave it out); it cannot be replayed")
    params = ModelParams.model_validate(meta["hilctl.params"])
    trial_meta = meta["hilctl.trial"]
    trial = Trial(params=params, initial_height_m=trial_meta.get("initial_height_m"),
                  duration_s=trial_meta.get("duration_s"))
    hil = HilController(params, CouplingParams.model_validate(meta["hilctl.loop"].get(
        "coupling")))
    state = hil.initial_state(trial)
    cols = log.columns
    changes = _changes_by_tick(log.param_changes)
    mismatched, first = 0, None
    first_fields: tuple[str, ...] = ()
    n_ticks = len(cols["tick"])
    held_before: float | None = None  # the previous tick's command: what a fault holds
    with closing(progress(n_ticks)) as bar:
        for start in range(0, n_ticks, _REPLAY_BLOCK):
            block = slice(start, start + _REPLAY_BLOCK)
            force = cols["force_n"][block].tolist()
            position_um = cols["encoder_um"][block].tolist()
            ticks = cols["tick"][block].tolist()
            faults = cols["fault_bits"][block].tolist()
            logged = {name: cols[name][block].tolist() for name in COMPARED}
            for j, k in enumerate(ticks):
                i = start + j
                if k != i:
                    raise UserError(f"{name}: ticks are not contiguous (tick {i} missing); "
                                    f"run 'hilctl recover' first if the trial was interrupted")
                for change in changes.get(k, ()):
                    new = with_overrides(hil.params, **{f: v for f, v in change.items()
                                                        if f in ModelParams.model_fields})
                    if new.delay_ticks != hil.controller.delay_ticks:
                        state.controller.resize_delay(new.delay_ticks)
                    hil = hil.with_params(new)
                l_cmd = logged["l_cmd_m"][j]
                if faults[j] & _LOOP_FAULTS:  # the fault tick: safe outputs, and the trial's end
                    held = l_cmd if held_before is None else held_before
                    bad = [n for n, ok in (("stim", logged["stim"][j] == 0.0),
                                           ("pulse", logged["pulse"][j] == 0),
                                           ("pulse_amplitude_v",
                                            logged["pulse_amplitude_v"][j] == 0.0),
                                           ("l_cmd_m", l_cmd == held)) if not ok]
                else:
                    state, out = hil.update(state, force[j], position_um[j])
                    actual = {"phase": int(out.tick.phase), "y_m": out.tick.y_m,
                              "ydot_m_per_s": out.tick.ydot_m_per_s, "stim": out.tick.stim,
                              "pulse": int(out.pulse),
                              "pulse_amplitude_v": out.amplitude_mv * 1e-3 if out.pulse else 0.0,
                              "l_cmd_m": hil.zero_m + out.setpoint_um * 1e-6}
                    bad = [n for n in COMPARED if actual[n] != logged[n][j]]
                held_before = l_cmd
                if bad:
                    mismatched += 1
                    if first is None:
                        first, first_fields = k, tuple(bad)
            bar.update(len(ticks))
    return ReplayReport(n_ticks, mismatched, first, first_fields, log.partial())


def _changes_by_tick(param_changes: list[dict]) -> dict[int, list[dict]]:
    by_tick: dict[int, list[dict]] = {}
    for change in param_changes:
        by_tick.setdefault(int(change["tick"]), []).append(change["changes"])
    return by_tick
