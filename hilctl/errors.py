"""Errors a user can act on: the CLI prints them as one message and exits non-zero."""

from __future__ import annotations

import re
from collections.abc import Mapping
from typing import Any

from pydantic import BaseModel, ValidationError

from hilctl.virtual_env.params import ModelParams, Trial, describe_validation_error


class UserError(Exception):
    """Bad input or configuration; the message names the field, the value and what is allowed."""


class RigStartError(UserError):
    """The rig did not come up for a trial: a device did not answer its configuration (the
    stimulator's STATUS, a CAN node). No tick ran; the message names the device and what it did
    not answer (``hilctl run`` keeps the attempt as a failed trial, its file included)."""


#: The project's cross-field messages start with the field they blame: ``delay_ms = 0.3: ...``.
_BLAMED_FIELD = re.compile(r"^(?:Value error, )?(\w+) = ")


def validate_all(model: type[BaseModel], fields: Mapping[str, Any]
                 ) -> tuple[BaseModel, list[ValidationError]]:
    """``model`` built from ``fields``, with every error of theirs, field and cross-field alike.

    pydantic runs a model's cross-field validators only once every field is valid, so a bad
    ``offset`` would hide an inconsistent ``delay_ms``. This validates again without the fields
    an error blames (its location, or the field a cross-field message starts with) until what
    remains passes; the model returned is built from that rest (and the defaults), so the checks
    that depend on it (a trial's start above the landing height) see the values given.
    """
    remaining = dict(fields)
    errors: list[ValidationError] = []
    while True:
        try:
            return model.model_validate(remaining), errors
        except ValidationError as exc:
            errors.append(exc)
            bad = {e["loc"][0] if e["loc"] else _blamed(e["msg"]) for e in exc.errors()}
            if not bad & remaining.keys():  # blames nothing given: the defaults are at fault
                return model.model_construct(**remaining), errors
            remaining = {k: v for k, v in remaining.items() if k not in bad}


def _blamed(message: str) -> str | None:
    match = _BLAMED_FIELD.match(message)
    return match[1] if match else None


def trial_problems(changes: Mapping[str, Any], initial_height_m: float, duration_s: float
                   ) -> tuple[Trial | None, list[str]]:
    """The trial of model ``changes`` and its start, or one line per problem (all of them)."""
    params, errors = validate_all(ModelParams, changes)
    trial, trial_errors = validate_all(Trial, {"params": params,
                                               "initial_height_m": initial_height_m,
                                               "duration_s": duration_s})
    lines = [line for e in errors + trial_errors
             for line in describe_validation_error(e).split("\n")]
    # the trial checks its params again: a problem of theirs is said once
    return (None, list(dict.fromkeys(lines))) if lines else (trial, [])  # type: ignore[return-value]
