"""Expand a protocol into its flat schedule of concrete steps, and refuse what a rig cannot do.

The schedule is what a run walks and journals: each entry is one trial, rest or isometric
contraction with every value resolved, its wall-clock duration, the file path it came from and
a content hash (the resume key, with its index). Planning runs nothing.
"""

from __future__ import annotations

import hashlib
import itertools
import json
from collections.abc import Iterator, Mapping, Sequence
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from hilctl.protocols.schema import (
    STIM_FIELDS,
    AmplitudeStep,
    ForceFrequencyStep,
    LoadedProtocol,
    ProtocolError,
    RepeatStep,
    RestStep,
    SetStep,
    Sourced,
    TetanusStep,
    TrialStep,
    TwitchStep,
    merge_layers,
    resolve_trial,
    sourced_fields,
)
from hilctl.virtual_env.params import ModelParams, Trial

#: Conservative wall-clock length of one hop, for trials given as ``n_hops`` (the thesis's hops
#: take 0.3–0.9 s of flight plus ≈ 0.1 s of stance; 1.5 s covers the slowest with margin).
HOP_ESTIMATE_S = 1.5
#: Recording after the last pulse of a tetanus, for relaxation, when ``record_s`` is not given.
RELAXATION_RECORD_S = 0.3


class RigLimits(BaseModel):
    """What the rig may be asked to do; the loop fills it from the rig configuration."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    max_pulse_rate_pps: float = Field(120.0, gt=0.0)  # stimulator's f_max (DESIGN: u·f_max)
    max_amplitude_v: float = Field(10.0, gt=0.0)
    max_pulse_width_ms: float = Field(1.0, gt=0.0)
    load_cell_range_n: float = Field(5.0, gt=0.0)
    max_trial_s: float = Field(600.0, gt=0.0)
    max_train_s: float = Field(1.0, gt=0.0)  # longest tetanic train the tissue is exposed to
    max_initial_height_m: float = Field(2.0, gt=0.0)
    max_protocol_s: float = Field(12 * 3600.0, gt=0.0)


class _Planned(BaseModel):
    model_config = ConfigDict(frozen=True)

    index: int
    source: str  # path of the step in the file, e.g. ``steps[2].values.offset[1]``
    label: str | None = None
    duration_s: float
    field_sources: dict[str, str] = {}

    def content_hash(self) -> str:
        """Hash of what the step does (not where it sits), so an edit elsewhere keeps it done."""
        body = self.model_dump(mode="json", exclude={"index", "source", "field_sources"})
        return hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()[:16]

    def path_of(self, name: str) -> str:
        return self.field_sources.get(name, f"{self.source}.{name}")


class PlannedTrial(_Planned):
    kind: Literal["trial"] = "trial"
    trial: Trial
    n_hops: int | None = None  # stop after this many hops; duration_s is then an estimate
    pulse_width_ms: float | None = None  # None: the rig's configured value
    amplitude_v: float | None = None

    @property
    def duration_estimated(self) -> bool:
        return self.n_hops is not None


class PlannedRest(_Planned):
    kind: Literal["rest"] = "rest"


class PlannedIsometric(_Planned):
    """A twitch (one pulse, ``rate_pps`` None) or a tetanus, at the reference length."""

    kind: Literal["twitch", "tetanus"]
    rate_pps: float | None = None
    train_s: float | None = None
    pulse_width_ms: float | None = None
    amplitude_v: float | None = None
    reference: bool = False  # a fatigue reference twitch


PlannedStep = Annotated[PlannedTrial | PlannedRest | PlannedIsometric, Field(discriminator="kind")]


class Schedule(BaseModel):
    model_config = ConfigDict(frozen=True)

    loaded: LoadedProtocol
    steps: list[PlannedStep]

    @property
    def total_duration_s(self) -> float:
        return sum(s.duration_s for s in self.steps)

    @property
    def has_estimates(self) -> bool:
        return any(isinstance(s, PlannedTrial) and s.duration_estimated for s in self.steps)

    def count(self, kind: str) -> int:
        return sum(s.kind == kind for s in self.steps)


# -- expansion -------------------------------------------------------------------------------------


def expand(loaded: LoadedProtocol) -> Schedule:
    """The flat schedule; raise :class:`ProtocolError` listing every invalid trial value."""
    protocol = loaded.protocol
    defaults = sourced_fields(protocol.defaults.trial_fields(), "defaults")
    stim = _stim_of(protocol.defaults, "defaults")
    errors: list[str] = []
    items = list(_walk(protocol.steps, "steps", defaults, stim, errors))
    source = str(loaded.path) if loaded.path else protocol.metadata.name
    if errors:
        raise ProtocolError(source, errors)
    steps = [item.model_copy(update={"index": i}) for i, item in enumerate(items)]
    return Schedule(loaded=loaded, steps=steps)


def _walk(steps: Sequence[Any], path: str, defaults: Mapping[str, Sourced],
          stim: Mapping[str, Sourced], errors: list[str]) -> Iterator[_Planned]:
    for i, step in enumerate(steps):
        yield from _expand_step(step, f"{path}[{i}]", defaults, stim, errors)


def _expand_step(step: Any, path: str, defaults: Mapping[str, Sourced],
                 stim: Mapping[str, Sourced], errors: list[str]) -> Iterator[_Planned]:
    own_stim = {**stim, **_stim_of(step, path)}
    if isinstance(step, TrialStep):
        fields = merge_layers(defaults, sourced_fields(step.trial_fields(), path))
        yield from _trial(fields, path, step.label, own_stim, errors)
    elif isinstance(step, SetStep):
        template = merge_layers(defaults, sourced_fields(step.trial_fields(), path))
        for n, combo in enumerate(_combinations(step, path)):
            if n:
                yield from _walk(step.between, f"{path}.between", defaults, stim, errors)
            yield from _trial(merge_layers(template, combo), path, step.label, own_stim, errors)
    elif isinstance(step, RepeatStep):
        for n in range(step.count):
            if n:
                yield from _walk(step.between, f"{path}.between", defaults, stim, errors)
            yield from _walk(step.steps, f"{path}.steps", defaults, stim, errors)
    elif isinstance(step, RestStep):
        yield PlannedRest(index=0, source=path, label=step.label, duration_s=step.duration_s)
    elif isinstance(step, TwitchStep):
        yield _isometric(path, step.label, own_stim, record_s=step.record_s,
                         reference=step.reference)
    elif isinstance(step, TetanusStep):
        yield _isometric(path, step.label,
                         {**own_stim, "rate_pps": (step.rate_pps, f"{path}.rate_pps")},
                         train_s=step.train_s, record_s=step.record_s)
    elif isinstance(step, ForceFrequencyStep):
        for n, rate in enumerate(step.rates_pps):
            if n and step.rest_s:
                yield PlannedRest(index=0, source=path, duration_s=step.rest_s)
            yield _isometric(path, step.label,
                             {**own_stim, "rate_pps": (rate, f"{path}.rates_pps[{n}]")},
                             train_s=step.train_s, record_s=step.record_s)
    elif isinstance(step, AmplitudeStep):
        for n, amplitude in enumerate(step.amplitudes_v):
            if n and step.rest_s:
                yield PlannedRest(index=0, source=path, duration_s=step.rest_s)
            train = {"rate_pps": (step.rate_pps, f"{path}.rate_pps")} if step.rate_pps else {}
            yield _isometric(path, step.label,
                             {**own_stim, **train,
                              "amplitude_v": (amplitude, f"{path}.amplitudes_v[{n}]")},
                             train_s=step.train_s if step.rate_pps else None,
                             record_s=step.record_s)
    else:  # pragma: no cover - the schema's union is closed
        raise TypeError(f"unknown step {step!r}")


def _stim_of(step: Any, path: str) -> dict[str, Sourced]:
    """The stimulator settings a step writes, with their paths."""
    return {k: (getattr(step, k), f"{path}.{k}") for k in STIM_FIELDS
            if getattr(step, k, None) is not None}


def _combinations(step: SetStep, path: str) -> Iterator[dict[str, Sourced]]:
    names = list(step.values)
    columns = [list(enumerate(step.values[n])) for n in names]
    rows = zip(*columns, strict=True) if step.mode == "zip" else itertools.product(*columns)
    for row in rows:
        yield {name: (value, f"{path}.values.{name}[{i}]") for name, (i, value) in zip(names, row,
                                                                                       strict=True)}


def _trial(fields: Mapping[str, Sourced], path: str, label: str | None,
           stim: Mapping[str, Sourced], errors: list[str]) -> Iterator[PlannedTrial]:
    resolved, problems = resolve_trial(fields, HOP_ESTIMATE_S)
    errors += problems
    if resolved is None:
        return
    yield PlannedTrial(
        index=0, source=path, label=label, duration_s=resolved.trial.duration_s,
        field_sources={name: p for name, (_, p) in {**fields, **stim}.items()},
        trial=resolved.trial, n_hops=resolved.n_hops, **{k: v for k, (v, _) in stim.items()},
    )


def _isometric(path: str, label: str | None, settings: Mapping[str, Sourced], *,
               train_s: float | None = None, record_s: float | None = None,
               reference: bool = False) -> PlannedIsometric:
    """``settings``: the stimulator fields and ``rate_pps`` (absent for a twitch), sourced."""
    if record_s is None:
        record_s = (train_s or 0.0) + RELAXATION_RECORD_S
    return PlannedIsometric(
        index=0, source=path, label=label, kind="tetanus" if "rate_pps" in settings else "twitch",
        duration_s=record_s, train_s=train_s, reference=reference,
        field_sources={k: p for k, (_, p) in settings.items()},
        **{k: v for k, (v, _) in settings.items()},
    )


# -- rig limits ------------------------------------------------------------------------------------


def check_limits(schedule: Schedule, limits: RigLimits) -> list[str]:
    """One path-qualified line per request beyond the rig's limits."""
    errors = []
    abort = schedule.loaded.protocol.abort
    if abort.force_limit_n is not None and abort.force_limit_n > limits.load_cell_range_n:
        errors.append(f"abort.force_limit_n: must be ≤ {limits.load_cell_range_n:g} N "
                      f"(the load cell's range), got {abort.force_limit_n:g}")
    for step in schedule.steps:
        errors += _step_limits(step, limits)
    total = schedule.total_duration_s
    if total > limits.max_protocol_s:
        errors.append(f"steps: total duration must be ≤ {limits.max_protocol_s:g} s "
                      f"(rig limit max_protocol_s), got {total:g}")
    return errors


def _step_limits(step: _Planned, limits: RigLimits) -> list[str]:
    checks: list[tuple[str, float | None, float, str]] = []  # field, value, bound, what
    if isinstance(step, PlannedTrial):
        length = "n_hops" if step.duration_estimated else "duration_s"
        checks += [
            (length, step.duration_s, limits.max_trial_s, "s of trial (max_trial_s)"),
            ("initial_height_m", step.trial.initial_height_m, limits.max_initial_height_m,
             "m of initial height (max_initial_height_m)"),
        ]
    if isinstance(step, PlannedIsometric):
        checks += [
            ("rate_pps", step.rate_pps, limits.max_pulse_rate_pps,
             "pps, the stimulator's max pulse rate (max_pulse_rate_pps)"),
            ("train_s", step.train_s, limits.max_train_s, "s of tetanic train (max_train_s)"),
        ]
    if isinstance(step, PlannedTrial | PlannedIsometric):
        checks += [
            ("amplitude_v", step.amplitude_v, limits.max_amplitude_v,
             "V of pulse amplitude (max_amplitude_v)"),
            ("pulse_width_ms", step.pulse_width_ms, limits.max_pulse_width_ms,
             "ms of pulse width (max_pulse_width_ms)"),
        ]
    errors = []
    for name, value, bound, what in checks:
        if value is not None and value > bound:
            shown = (f"{step.n_hops} hops ≈ {value:g} s" if name == "n_hops"  # type: ignore
                     else f"{value:g}")
            errors.append(f"{step.path_of(name)}: must be ≤ {bound:g} {what}, got {shown}")
    return errors


def plan_protocol(loaded: LoadedProtocol, limits: RigLimits | None = None) -> Schedule:
    """Expand and check against ``limits``; raise :class:`ProtocolError` listing every problem."""
    schedule = expand(loaded)
    errors = check_limits(schedule, limits or RigLimits())
    if errors:
        raise ProtocolError(str(loaded.path) if loaded.path else loaded.protocol.metadata.name,
                            errors)
    return schedule


# -- rendering -------------------------------------------------------------------------------------

_DEFAULTS = ModelParams()


def describe_step(step: _Planned) -> str:
    """One line: what the step does, with the values that differ from the model's defaults."""
    if isinstance(step, PlannedTrial):
        t = step.trial
        changed = {k: v for k, v in t.params.model_dump().items()
                   if v != getattr(_DEFAULTS, k) or k in ("gain", "offset")}
        parts = [f"{k}={_short(v)}" for k, v in changed.items()]
        parts.append(f"initial_height_m={_short(t.initial_height_m)}")
        length = f"n_hops={step.n_hops}" if step.n_hops else f"duration_s={_short(t.duration_s)}"
        parts.append(length)
    elif isinstance(step, PlannedIsometric):
        parts = [f"rate_pps={_short(step.rate_pps)}", f"train_s={_short(step.train_s)}"] \
            if step.rate_pps else ["single pulse"]
        parts += [f"{k}={_short(getattr(step, k))}" for k in ("amplitude_v", "pulse_width_ms")
                  if getattr(step, k) is not None]
        parts += ["reference"] if step.reference else []
    else:
        parts = []
    label = f"[{step.label}] " if step.label else ""
    return label + " ".join(parts)


def _short(value: Any) -> str:
    return format(value, ".6g") if isinstance(value, float) else str(value)


def format_duration(seconds: float) -> str:
    minutes, s = divmod(round(seconds), 60)
    hours, m = divmod(minutes, 60)
    return f"{hours} h {m:02d} min {s:02d} s" if hours else f"{m} min {s:02d} s"


def format_schedule(schedule: Schedule) -> str:
    meta = schedule.loaded.protocol.metadata
    lines = [f"{meta.name} v{meta.version}  sha256 {schedule.loaded.sha256[:16]}",
             f"{'#':>4}  {'kind':<8} {'duration':>10}  step"]
    for s in schedule.steps:
        est = "~" if isinstance(s, PlannedTrial) and s.duration_estimated else " "
        lines.append(f"{s.index:>4}  {s.kind:<8} {est}{s.duration_s:>8.1f} s  {describe_step(s)}")
    total = schedule.total_duration_s
    lines.append(
        f"total: {len(schedule.steps)} steps ({schedule.count('trial')} trials, "
        f"{schedule.count('twitch') + schedule.count('tetanus')} isometric, "
        f"{schedule.count('rest')} rests), {total:.1f} s = {format_duration(total)}"
    )
    if schedule.has_estimates:
        lines.append(f"note: ~ marks trials given as n_hops, estimated at {HOP_ESTIMATE_S:g} s "
                     "per hop (+ t_ext_s per hop); the real length is shorter or equal")
    abort = schedule.loaded.protocol.abort
    if abort.force_limit_n is not None or abort.fatigue is not None:
        rules = []
        if abort.force_limit_n is not None:
            rules.append(f"peak force > {abort.force_limit_n:g} N")
        if abort.fatigue is not None:
            rules.append(f"reference twitch < {abort.fatigue.min_fraction:g} × the first")
        lines.append("abort if: " + "; ".join(rules))
    return "\n".join(lines)
