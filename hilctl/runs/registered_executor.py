"""A :class:`~hilctl.protocols.runner.TrialExecutor` wrapper that gives every step its registry row.

Used where no service owns the registry (``hilctl protocol run`` from a shell): each trial or
contraction becomes a ``trials`` row linked to its ``protocol_runs`` row and the protocol file's
hash, ``running`` while it executes, then ``done`` (metrics attached) or ``failed``. The service
keeps its own rows and does not use this.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from hilctl.protocols.plan import PlannedIsometric, PlannedTrial
from hilctl.protocols.runner import Provenance, TrialExecutor, TrialOutcome
from hilctl.registry import RecordStatus, Registry
from hilctl.runtime.status import record_of_outcome


class RegisteredExecutor:
    def __init__(self, inner: TrialExecutor, registry: Registry) -> None:
        self.inner = inner
        self.registry = registry
        self.simulated = inner.simulated

    def run_trial(self, step: PlannedTrial, out_path: Path, provenance: Provenance
                  ) -> TrialOutcome:
        params = step.trial.model_dump(mode="json")
        return self._recorded(params, out_path, provenance,
                              lambda: self.inner.run_trial(step, out_path, provenance))

    def run_isometric(self, step: PlannedIsometric, out_path: Path, provenance: Provenance
                      ) -> TrialOutcome:
        params = {"isometric": step.model_dump(mode="json", exclude={"field_sources"})}
        return self._recorded(params, out_path, provenance,
                              lambda: self.inner.run_isometric(step, out_path, provenance))

    def rest(self, duration_s: float, wait_s: float) -> None:
        self.inner.rest(duration_s, wait_s)

    def recover(self) -> None:
        """The rig's fault acknowledged, where its executor has one to acknowledge."""
        recover = getattr(self.inner, "recover", None)
        if recover is not None:
            recover()

    def _recorded(self, params: dict[str, Any], out_path: Path, provenance: Provenance,
                  run: Any) -> TrialOutcome:
        reg = self.registry
        if reg.get_protocol_run(provenance.run_id) is None:
            reg.create_protocol_run(provenance.run_id, provenance.protocol_name,
                                    provenance.protocol_sha256)
        reg.set_protocol_run(provenance.run_id, RecordStatus.RUNNING)
        trial_id = provenance.trial_id
        reg.create_trial(trial_id, params, protocol_run_id=provenance.run_id,
                         protocol_step=provenance.step_index,
                         protocol_name=provenance.protocol_name,
                         protocol_hash=provenance.protocol_sha256)
        reg.mark_running(trial_id, str(out_path), None)
        try:
            outcome = run()
        except BaseException as exc:
            reg.finish(trial_id, RecordStatus.FAILED, error=f"{type(exc).__name__}: {exc}")
            raise
        reg.finish(trial_id, record_of_outcome(outcome.status),
                   metrics=finite(outcome.metrics))
        return outcome


def finite(value: Any) -> Any:
    """``value`` with NaN and infinities as None, so it is strict JSON (the registry's rule)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [finite(v) for v in value]
    return value
