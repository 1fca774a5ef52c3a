"""A protocol's trials predicted before any tissue is used: which of them the rig would stop.

``protocol plan --rig offline`` runs each planned trial on the prediction (the calibration's
fitted preparation through its stimulation map, :func:`hilctl.virtual_env.simulation.simulate`)
and holds it to the rig's limits with the loop's own safety check
(:func:`hilctl.offline.rig_check.rig_outcome`): a cell whose prediction leaves the VCM's travel
or slew, or the load cell's range, is one the rig would end on that fault, so the plan says so,
with the reason and the tick, before a preparation is spent on it. A trial given as ``n_hops``
is judged on its first ``n_hops`` hops, as the run would cut it; a cell planned twice is
predicted once.
"""

from __future__ import annotations

from dataclasses import dataclass

from hilctl.offline.rig_check import rig_outcome
from hilctl.protocols.plan import PlannedTrial, Schedule, describe_step
from hilctl.runs.offline_executor import first_hops
from hilctl.runtime.safety import SafetyLimits
from hilctl.runtime.status import TrialStatus
from hilctl.virtual_env.hil import CouplingParams
from hilctl.virtual_env.preparation import PreparationParams
from hilctl.virtual_env.simulation import simulate
from hilctl.virtual_env.stimulation import StimulationMap


@dataclass(frozen=True)
class CellPrediction:
    """How one planned trial's prediction ends on the rig: ``run --json``'s status and faults."""

    step: PlannedTrial
    status: TrialStatus
    faults: tuple[dict, ...]

    @property
    def stopped(self) -> bool:
        """The rig's safety check would end this trial (the cell is on a rig limit)."""
        return self.status == TrialStatus.FAILED


def predict_schedule(schedule: Schedule, prediction: tuple[PreparationParams, StimulationMap],
                     coupling: CouplingParams, limits: SafetyLimits | None = None
                     ) -> list[CellPrediction]:
    """Each trial of ``schedule``, in order, predicted on ``prediction`` and held to the limits
    of a rig with ``coupling`` and ``limits`` (default: the loop's)."""
    seen: dict[tuple[str, int | None], tuple[TrialStatus, tuple[dict, ...]]] = {}
    cells = []
    for step in schedule.steps:
        if not isinstance(step, PlannedTrial):
            continue
        key = (step.trial.model_dump_json(), step.n_hops)
        if key not in seen:
            series = simulate(step.trial, *prediction)
            if step.n_hops is not None:
                series = first_hops(series, step.n_hops)
            status, faults = rig_outcome(series, coupling, limits)
            seen[key] = status, tuple(faults)
        cells.append(CellPrediction(step, *seen[key]))
    return cells


def format_predictions(cells: list[CellPrediction], what: str) -> str:
    """The plan's prediction section: one line per trial the rig would stop, and the count.
    ``what`` names the prediction (its calibration and coupling)."""
    stopped = [c for c in cells if c.stopped]
    lines = [f"prediction ({what}): {len(stopped)} of {len(cells)} trials end on a rig limit"]
    for cell in stopped:
        fault = cell.faults[0]
        dt = cell.step.trial.params.dt_s
        lines.append(f"  step {cell.step.index:>3}: {fault['reason']} at "
                     f"{fault['tick'] * dt:.2f} s (tick {fault['tick']})  "
                     f"{describe_step(cell.step)}")
    if stopped:
        lines.append("  the rig's safety check would end these trials there; change the cell "
                     "or the coupling (--vcm-zero-mm, --series-elastic) before running them")
    return "\n".join(lines)
