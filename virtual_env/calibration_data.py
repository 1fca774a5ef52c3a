"""The default preparation's calibration, shipped so that the simulated rigs need none made.

``default_calibration.json`` is what ``stimulation_calibration`` measures on the default
preparation (seed 0) on the offline rig, model fit included; a test makes it again and compares,
and ``hilctl.runs.calibration.write_default_calibration()`` rewrites it after a model change.
"""

from __future__ import annotations

import json
from functools import cache
from pathlib import Path

from hilctl.virtual_env.stimulation import Calibration

DEFAULT_CALIBRATION_PATH = Path(__file__).with_name("default_calibration.json")
DEFAULT_CALIBRATION_ID = "default-preparation"


@cache
def default_calibration() -> Calibration:
    return Calibration.model_validate(json.loads(DEFAULT_CALIBRATION_PATH.read_text()))
