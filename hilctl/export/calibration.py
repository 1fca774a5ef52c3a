"""The calibration a trial ran with: the whole one when it can be found, else what its file
logged.

A real-time trial's file logs the stimulation map its stimulation code used (the curves and
the calibration's run id, ``hilctl.loop``); the twitch and the fitted preparation model are in
the calibration itself, which the run id finds: the default preparation's ships with hilctl,
the others are in the data directory's registry.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from hilctl.errors import UserError


def trial_calibration(metadata: dict[str, dict[str, Any]], data_dir: Path
                      ) -> dict[str, Any] | None:
    """The calibration (:class:`~hilctl.virtual_env.stimulation.Calibration` as JSON) if its
    run id is found, else the logged stimulation map (``calibration_id`` names it); None for a
    trial that used none (an offline one)."""
    stimulation = metadata.get("hilctl.loop", {}).get("coupling", {}).get("stimulation")
    if not stimulation:
        return None
    from hilctl.runs.calibration import resolve_calibration
    from hilctl.virtual_env.calibration_data import default_calibration

    ref = str(stimulation.get("calibration_id", ""))
    default = default_calibration()
    if ref == default.run_id:
        return default.model_dump(mode="json")
    try:
        return resolve_calibration(ref, data_dir).model_dump(mode="json")
    except UserError:  # not in this data directory: the file's own record of it
        return dict(stimulation)
