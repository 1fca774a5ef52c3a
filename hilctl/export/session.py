"""Who and where: what a lab adds to an export that no trial file knows (NWB's session and
subject fields), and the one JSON form every format keeps a trial's metadata in."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any

from hilctl.json_values import json_safe

if TYPE_CHECKING:
    from hilctl.export.trial_stream import StreamedTrial


@dataclass(frozen=True)
class Session:
    """The ``hilctl export`` flags of the same names; None: not said (NWB leaves it out)."""

    experimenter: str | None = None
    lab: str | None = None
    institution: str | None = None
    #: the preparation's label on a bench; a simulated rig's is its seed
    subject_id: str | None = None
    description: str | None = None


def trial_json(trial: StreamedTrial, session: Session) -> dict[str, str]:
    """A trial's metadata, events and parameter changes, and the session's flags that were
    given, as JSON text, keyed as in formats whose metadata are strings (Parquet's, the
    ``.mat`` struct's): nothing of the file lost."""
    return {"hilctl.metadata": _dumps(trial.log.metadata),
            "hilctl.events": _dumps(trial.log.events),
            "hilctl.param_changes": _dumps(trial.log.param_changes),
            "hilctl.trial_row": _dumps(trial.description()),
            "hilctl.session": _dumps({k: v for k, v in asdict(session).items()
                                      if v is not None})}


def _dumps(value: Any) -> str:
    return json.dumps(json_safe(value), allow_nan=False)
