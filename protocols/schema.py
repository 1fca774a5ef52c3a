"""The protocol file format: pydantic models of a YAML protocol, and its path-qualified errors.

A protocol is data so that a run can be repeated and its provenance logged. Checking happens in two
passes that report in the same form (``steps[3].gain: must be ≥ 0, got -1``):

1. structure (:func:`load_protocol`): step kinds, types, the protocol's own ranges (rates, counts,
   rest durations) — pydantic's errors with their location turned into a path;
2. trial values (:func:`resolve_trial`): the merged fields of each concrete trial go through
   :func:`hilctl.virtual_env.params.with_overrides` and :class:`hilctl.virtual_env.params.Trial`,
   so the model's own ranges apply, and each error is reported at the path where the offending
   value was written.

Trial-like mappings (``defaults``, ``trial`` steps, the template of a ``set``) are flat: any
:class:`~hilctl.virtual_env.params.ModelParams` name may appear beside ``initial_height_m``,
``duration_s``/``n_hops`` and the stimulator fields.
"""

from __future__ import annotations

import hashlib
import math
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError, model_validator

from hilctl.echo import echo
from hilctl.input_files import InputFileError, read_input
from hilctl.protocols.errors import ProtocolError
from hilctl.virtual_env.params import ModelParams, Trial, with_overrides

#: Trial fields that are not model parameters; everything else must be a ModelParams name.
TRIAL_ONLY_FIELDS = ("initial_height_m", "duration_s", "n_hops")
#: Stimulator settings, meaningful on a rig; they apply to trials and isometric steps alike.
STIM_FIELDS = ("pulse_width_ms", "amplitude_v")
#: Bounds that keep a hostile or mistaken file cheap to refuse: checked before anything is built.
MAX_PROTOCOL_BYTES = 256 * 1024  # the largest shipped protocol is under 4 KiB
MAX_YAML_DEPTH = 32  # nested YAML collections (a step nested 8 deep uses 17)
MAX_YAML_NODES = 100_000  # YAML nodes, aliases counted as the nodes they repeat
MAX_STEP_DEPTH = 8  # levels of steps: the top list is 1, each repeat or set holding steps adds 1
MAX_EXPANDED_STEPS = 10_000  # planned steps after expansion (a 12 h day has a few hundred)
MAX_LABEL_CHARS = 200  # one step's label
MAX_DESCRIPTION_CHARS = 4_000  # the metadata's description (and reproduces)
#: Label characters over every planned step: each carries its step's label into the plan, the
#: API's answer and the run's journal, so a label under a repeat is multiplied by its count.
MAX_EXPANDED_LABEL_CHARS = 200_000
#: Keys of a step that are not trial fields.
_STEP_KEYS = ("kind", "label")
_SET_KEYS = (*_STEP_KEYS, "mode", "values", "between")


# -- building blocks -------------------------------------------------------------------------------


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class _TrialLike(BaseModel):
    """A flat mapping of trial fields; unknown names are checked later, against ModelParams."""

    model_config = ConfigDict(extra="allow", frozen=True, allow_inf_nan=False)

    initial_height_m: float | None = None
    duration_s: float | None = None
    n_hops: int | None = Field(None, ge=1, le=10000)
    pulse_width_ms: float | None = Field(None, gt=0.0, le=10.0)
    amplitude_v: float | None = Field(None, gt=0.0, le=100.0)

    @model_validator(mode="after")
    def _one_length(self) -> _TrialLike:
        if self.duration_s is not None and self.n_hops is not None:
            raise ValueError("duration_s and n_hops are exclusive: give one")
        return self

    def trial_fields(self) -> dict[str, Any]:
        """The fields written here (stimulator fields excluded), by name."""
        own_keys = set(type(self).model_fields) & set(_SET_KEYS)
        written = self.model_dump(exclude_unset=True, exclude=own_keys | set(STIM_FIELDS))
        return {k: v for k, v in written.items() if v is not None}


class _Stim(_Strict):
    pulse_width_ms: float | None = Field(None, gt=0.0, le=10.0)
    amplitude_v: float | None = Field(None, gt=0.0, le=100.0)


# -- steps -----------------------------------------------------------------------------------------

Label = Annotated[str, Field(max_length=MAX_LABEL_CHARS)] | None


class TrialStep(_TrialLike):
    """One hopping trial: the protocol defaults overridden by the fields given here."""

    kind: Literal["trial"]
    label: Label = None


class RestStep(_Strict):
    """Wall-clock rest against fatigue and potentiation (the thesis waited ≈ 5 min per trial)."""

    kind: Literal["rest"]
    label: Label = None
    duration_s: float = Field(ge=0.0, le=86400.0)


class SetStep(_TrialLike):
    """Trials over value lists: their cartesian product or their element-wise zip.

    The flat fields beside ``values`` are the template every trial of the set starts from;
    ``between`` is inserted between consecutive trials (a rest, a reference twitch...).
    """

    kind: Literal["set"]
    label: Label = None
    mode: Literal["product", "zip"] = "product"
    values: dict[str, Annotated[list[Any], Field(min_length=1)]] = Field(min_length=1)
    between: list[Step] = []

    @model_validator(mode="after")
    def _check_values(self) -> SetStep:
        reserved = [k for k in self.values if k in _SET_KEYS or k in STIM_FIELDS]
        if reserved:
            raise ValueError(f"values: {', '.join(reserved)} cannot be swept (not trial fields)")
        if "duration_s" in self.values and "n_hops" in self.values:
            raise ValueError("values: duration_s and n_hops are exclusive: sweep one")
        lengths = {k: len(v) for k, v in self.values.items()}
        if self.mode == "zip" and len(set(lengths.values())) > 1:
            shown = ", ".join(f"{k}: {n}" for k, n in lengths.items())
            raise ValueError(f"values: zip needs lists of equal length, got {shown}")
        return self


class RepeatStep(_Strict):
    """``count`` passes over ``steps``, with ``between`` inserted between passes."""

    kind: Literal["repeat"]
    label: Label = None
    count: int = Field(ge=1, le=1000)
    steps: list[Step] = Field(min_length=1)
    between: list[Step] = []


class TwitchStep(_Stim):
    """An isometric single-pulse twitch at the reference length.

    ``reference: true`` marks it as a fatigue reference: the abort rule compares its peak force
    with the first reference twitch of the run.
    """

    kind: Literal["twitch"]
    label: Label = None
    record_s: float = Field(0.3, gt=0.0, le=10.0)
    reference: bool = False


class TetanusStep(_Stim):
    """An isometric pulse train at ``rate_pps`` for ``train_s``, recorded until ``record_s``."""

    kind: Literal["tetanus"]
    label: Label = None
    rate_pps: float = Field(gt=0.0, le=1000.0)
    train_s: float = Field(0.2, gt=0.0, le=10.0)
    record_s: float | None = Field(None, gt=0.0, le=20.0)


class ForceFrequencyStep(_Stim):
    """A tetanus at each pulse rate, in order, with ``rest_s`` between them (tetanic fusion)."""

    kind: Literal["force_frequency"]
    label: Label = None
    rates_pps: list[Annotated[float, Field(gt=0.0, le=1000.0)]] = Field(min_length=1)
    train_s: float = Field(0.2, gt=0.0, le=10.0)
    record_s: float | None = Field(None, gt=0.0, le=20.0)
    rest_s: float = Field(60.0, ge=0.0, le=3600.0)


class AmplitudeStep(_Strict):
    """A contraction at each pulse amplitude: twitches, or tetani when ``rate_pps`` is given."""

    kind: Literal["amplitude"]
    label: Label = None
    amplitudes_v: list[Annotated[float, Field(gt=0.0, le=100.0)]] = Field(min_length=1)
    pulse_width_ms: float | None = Field(None, gt=0.0, le=10.0)
    rate_pps: float | None = Field(None, gt=0.0, le=1000.0)
    train_s: float = Field(0.2, gt=0.0, le=10.0)
    record_s: float | None = Field(None, gt=0.0, le=20.0)
    rest_s: float = Field(60.0, ge=0.0, le=3600.0)


Step = Annotated[
    TrialStep | RestStep | SetStep | RepeatStep | TwitchStep | TetanusStep | ForceFrequencyStep
    | AmplitudeStep,
    Field(discriminator="kind"),
]
STEP_KINDS = ("trial", "rest", "set", "repeat", "twitch", "tetanus", "force_frequency", "amplitude")
SetStep.model_rebuild()
RepeatStep.model_rebuild()


# -- the file --------------------------------------------------------------------------------------


class Metadata(_Strict):
    name: str = Field(pattern=r"^[a-z0-9][a-z0-9_\-]*$", max_length=80)
    version: str = Field(pattern=r"^\d+(\.\d+){0,2}$")
    description: str = Field(min_length=1, max_length=MAX_DESCRIPTION_CHARS)
    # the thesis section / figure the protocol rebuilds
    reproduces: Annotated[str, Field(max_length=MAX_DESCRIPTION_CHARS)] | None = None


class Defaults(_TrialLike):
    """Trial fields and stimulator settings every step starts from."""


class FatigueAbort(_Strict):
    """Abort when a reference twitch falls below ``min_fraction`` of the run's first one."""

    min_fraction: float = Field(gt=0.0, le=1.0)


class AbortConditions(_Strict):
    force_limit_n: float | None = Field(None, gt=0.0)  # peak force of any step above this aborts
    fatigue: FatigueAbort | None = None


class Protocol(_Strict):
    metadata: Metadata
    defaults: Defaults = Defaults()
    abort: AbortConditions = AbortConditions()
    steps: list[Step] = Field(min_length=1)

    @model_validator(mode="after")
    def _bounded_expansion(self) -> Protocol:
        """Refuse a schedule too deep or too long from the counts alone, before it is built:
        expansion costs time and memory per planned step, so a counting bomb must never reach it.
        """
        depth = step_depth(self.steps)
        if depth > MAX_STEP_DEPTH:
            raise ValueError(f"steps: nested {depth} levels deep (repeat and set steps hold "
                             f"steps); the limit is {MAX_STEP_DEPTH} levels (MAX_STEP_DEPTH)")
        size = expansion(self.steps)
        if size.steps > MAX_EXPANDED_STEPS:
            raise ValueError(f"steps: expands to {size.steps} planned steps; the limit is "
                             f"{MAX_EXPANDED_STEPS} (MAX_EXPANDED_STEPS): lower a repeat count "
                             "or split the protocol")
        if size.label_chars > MAX_EXPANDED_LABEL_CHARS:
            raise ValueError(f"steps: their labels come to {size.label_chars} characters over "
                             f"the planned steps; the limit is {MAX_EXPANDED_LABEL_CHARS} "
                             "(MAX_EXPANDED_LABEL_CHARS): shorten the labels under repeats and "
                             "sets")
        return self


def step_depth(steps: Iterable[Any]) -> int:
    """How deep steps nest: 1 for a flat list, +1 per repeat or set holding steps."""
    return max((1 + step_depth(_children(s)) if _children(s) else 1 for s in steps), default=0)


def _children(step: Any) -> list[Any]:
    if isinstance(step, RepeatStep):
        return [*step.steps, *step.between]
    if isinstance(step, SetStep):
        return list(step.between)
    return []


@dataclass(frozen=True)
class Expansion:
    """What :func:`hilctl.protocols.plan.expand` makes of some steps, counted without making
    them (exact: a test holds the two equal): planned steps, and label characters over them."""

    steps: int
    label_chars: int

    def __add__(self, other: Expansion) -> Expansion:
        return Expansion(self.steps + other.steps, self.label_chars + other.label_chars)

    def __mul__(self, times: int) -> Expansion:
        return Expansion(self.steps * times, self.label_chars * times)


def expansion(steps: Iterable[Any]) -> Expansion:
    return sum((_step_expansion(s) for s in steps), Expansion(0, 0))


def expanded_step_count(steps: Iterable[Any]) -> int:
    """The number of planned steps :func:`hilctl.protocols.plan.expand` makes of ``steps``."""
    return expansion(steps).steps


def _step_expansion(step: Any) -> Expansion:
    labelled = Expansion(1, len(step.label or ""))  # one planned step carrying the label
    if isinstance(step, RepeatStep):
        passes = step.count
        return expansion(step.steps) * passes + expansion(step.between) * (passes - 1)
    if isinstance(step, SetStep):
        lengths = [len(v) for v in step.values.values()]
        trials = lengths[0] if step.mode == "zip" else math.prod(lengths)
        return labelled * trials + expansion(step.between) * (trials - 1)
    if isinstance(step, ForceFrequencyStep | AmplitudeStep):
        contractions = len(step.rates_pps if isinstance(step, ForceFrequencyStep)
                           else step.amplitudes_v)
        return labelled * contractions + Expansion(contractions - 1 if step.rest_s else 0, 0)
    return labelled  # trial, rest, twitch, tetanus


class LoadedProtocol(BaseModel):
    """A parsed protocol with the provenance a run records: where it came from and its hash."""

    model_config = ConfigDict(frozen=True)

    protocol: Protocol
    path: Path | None
    sha256: str  # of the file's bytes


# -- loading ---------------------------------------------------------------------------------------


def load_protocol(path: str | Path) -> LoadedProtocol:
    """Read and structurally validate one YAML file; raise :class:`ProtocolError` listing all."""
    path = Path(path)
    try:
        raw = read_input(path, "protocol", MAX_PROTOCOL_BYTES)
    except InputFileError as exc:
        raise ProtocolError(str(path), [f"(file): {exc.reason}"]) from None
    return parse_protocol(raw, source=str(path), path=path)


def parse_protocol(raw: bytes | str, source: str = "<protocol>", path: Path | None = None
                   ) -> LoadedProtocol:
    data = raw.encode() if isinstance(raw, str) else raw
    doc = load_yaml(data, source)
    if not isinstance(doc, dict):
        raise ProtocolError(source, [f"must be a mapping with metadata and steps, got {_fmt(doc)}"])
    try:
        protocol = Protocol.model_validate(doc)
    except ValidationError as exc:
        raise ProtocolError(source, describe_errors(exc)) from exc
    return LoadedProtocol(protocol=protocol, path=path, sha256=hashlib.sha256(data).hexdigest())


def load_yaml(data: bytes, source: str) -> Any:
    """The YAML document in ``data``, within the size, depth and node bounds, or a
    :class:`ProtocolError` saying which bound or what syntax error (never RecursionError)."""
    if len(data) > MAX_PROTOCOL_BYTES:
        raise ProtocolError(source, [f"(file): larger than {MAX_PROTOCOL_BYTES} bytes "
                                     "(MAX_PROTOCOL_BYTES); a protocol is a few KiB"])
    try:
        return yaml.load(data, Loader=_BoundedLoader)  # a SafeLoader: no tags run code
    except _TooLarge as exc:
        raise ProtocolError(source, [f"(file): {exc}"]) from None
    except yaml.YAMLError as exc:
        raise ProtocolError(source, [f"not valid YAML: {exc}"]) from exc


class _TooLarge(Exception):
    """The YAML document passes a bound of :class:`_BoundedLoader`."""


class _BoundedLoader(yaml.SafeLoader):
    """PyYAML's safe loader, refusing a document too deep or with too many nodes as it composes.

    The composer recurses once per nesting level, so a deep file would end in RecursionError; and
    an alias repeats a whole subtree, so a few lines of aliases can stand for billions of nodes
    that validation would then walk. Both are counted here, before any Python object is built.
    """

    def __init__(self, stream: bytes) -> None:
        super().__init__(stream)
        self._depth = 0
        self._nodes = 0  # nodes composed so far, an alias counting as the subtree it names
        self._sizes: dict[int, int] = {}  # id(node) -> nodes in its subtree, once complete

    def compose_node(self, parent: Any, index: Any) -> Any:
        if self.check_event(yaml.AliasEvent):
            anchored = self.anchors.get(self.peek_event().anchor)
            if anchored is not None:
                self._count(self._alias_size(anchored))
            return super().compose_node(parent, index)
        self._depth += 1
        if self._depth > MAX_YAML_DEPTH:
            raise _TooLarge(f"YAML nested more than {MAX_YAML_DEPTH} deep (MAX_YAML_DEPTH)")
        before = self._nodes
        try:
            node = super().compose_node(parent, index)
        finally:
            self._depth -= 1
        self._count(1)
        self._sizes[id(node)] = self._nodes - before
        return node

    def _alias_size(self, node: Any) -> int:
        size = self._sizes.get(id(node))
        if size is None:  # the anchor's own node is still being composed
            raise _TooLarge("an alias refers to the collection that contains it (recursive)")
        return size

    def _count(self, nodes: int) -> None:
        self._nodes += nodes
        if self._nodes > MAX_YAML_NODES:
            raise _TooLarge(f"more than {MAX_YAML_NODES} YAML nodes, aliases expanded "
                            "(MAX_YAML_NODES)")


# -- trial resolution ------------------------------------------------------------------------------

#: A trial field's value and the path it was written at.
Sourced = tuple[Any, str]


def sourced_fields(fields: Mapping[str, Any], path: str) -> dict[str, Sourced]:
    return {name: (value, f"{path}.{name}" if path else name) for name, value in fields.items()}


def merge_layers(*layers: Mapping[str, Sourced]) -> dict[str, Sourced]:
    """Later layers win; a layer giving ``duration_s`` or ``n_hops`` cancels the other one."""
    merged: dict[str, Sourced] = {}
    for layer in layers:
        for name in ("duration_s", "n_hops"):
            if name in layer:
                merged.pop("n_hops" if name == "duration_s" else "duration_s", None)
        merged.update(layer)
    return merged


class ResolvedTrial(BaseModel):
    """A concrete trial: the validated model and start, and how its length was decided."""

    model_config = ConfigDict(frozen=True)

    trial: Trial
    n_hops: int | None = None  # run until this many hops; trial.duration_s is then an estimate


_N_HOPS: TypeAdapter[int] = TypeAdapter(Annotated[int, Field(strict=True, ge=1, le=10000)])


def resolve_trial(fields: Mapping[str, Sourced], hop_estimate_s: float
                  ) -> tuple[ResolvedTrial | None, list[str]]:
    """The validated trial for merged ``fields``, or the errors, each at its value's path.

    With ``n_hops`` the trial length is estimated as ``n_hops · (hop_estimate_s + t_ext_s)``.
    """
    paths = {name: path for name, (_, path) in fields.items()}
    values = {name: value for name, (value, _) in fields.items()}
    model = {k: v for k, v in values.items() if k not in TRIAL_ONLY_FIELDS}
    errors: list[str] = []
    params = ModelParams()
    # pydantic runs cross-field checks only once every field is valid: retry without the bad ones
    # so that one pass lists both kinds
    while model:
        try:
            params = with_overrides(ModelParams(), **model)
            break
        except ValidationError as exc:
            errors += describe_errors(exc, field_paths=paths)
            bad = {e["loc"][0] for e in exc.errors() if e["loc"]}
            if not bad:
                break
            model = {k: v for k, v in model.items() if k not in bad}
    n_hops = values.get("n_hops")
    start = {k: values[k] for k in ("initial_height_m", "duration_s") if k in values}
    if n_hops is not None:
        try:
            n_hops = _N_HOPS.validate_python(n_hops)
            start["duration_s"] = n_hops * (hop_estimate_s + params.t_ext_s)
            paths["duration_s"] = paths["n_hops"]
        except ValidationError as exc:
            errors += [
                f"{paths['n_hops']}: {_problem(e['type'], e['msg'], e.get('ctx') or {}, n_hops)}"
                for e in exc.errors()
            ]
    try:
        trial = Trial.model_validate({"params": params, **start})
    except ValidationError as exc:
        return None, errors + describe_errors(exc, field_paths=paths)
    if errors:
        return None, errors
    return ResolvedTrial(trial=trial, n_hops=n_hops), []


# -- error formatting ------------------------------------------------------------------------------

_BOUNDS = {
    "greater_than": ("gt", ">"),
    "greater_than_equal": ("ge", "≥"),
    "less_than": ("lt", "<"),
    "less_than_equal": ("le", "≤"),
}
#: ``name = value: rest`` — the form of the model's own cross-field messages.
_NAMED_MESSAGE = re.compile(r"^(\w+) = (.+?): (.*)$", re.S)
#: ``name: problem`` — a structural check naming the field it is about.
_FIELD_MESSAGE = re.compile(r"^(\w+): (.*)$", re.S)


def _fmt(value: Any) -> str:
    if isinstance(value, bool) or value is None:
        return repr(value)
    if isinstance(value, int | float):
        return format(value, ".12g")
    return echo(value)


def loc_path(loc: Iterable[Any]) -> str:
    """``('steps', 3, 'trial', 'gain')`` → ``steps[3].gain``: the union tag after an index goes."""
    out = ""
    previous: Any = None
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        elif not (isinstance(previous, int) and part in STEP_KINDS):
            out += f".{part}" if out else str(part)
        previous = part
    return out


def describe_errors(exc: ValidationError, field_paths: Mapping[str, str] | None = None,
                    prefix: str = "") -> list[str]:
    """One ``path: problem, got value`` line per pydantic error.

    ``field_paths`` maps a top-level field name to the path its value was written at (for trial
    resolution); otherwise the error's own location is the path, under ``prefix``.
    """
    paths = field_paths or {}
    lines = []
    for err in exc.errors():
        loc = tuple(err["loc"])
        if loc and loc[0] == "params":  # Trial wraps ModelParams
            loc = loc[1:]
        kind = err["type"]
        msg = err["msg"].removeprefix("Value error, ")
        value = err.get("input")
        if kind == "value_error" and (named := _NAMED_MESSAGE.match(msg)):
            field, shown, rest = named.groups()
            lines.append(f"{paths.get(field, _join(prefix, field))}: {rest}, got {shown}")
            continue
        if kind == "value_error" and (sub := _FIELD_MESSAGE.match(msg)):
            loc, msg = (*loc, sub[1]), sub[2]
        if loc and isinstance(loc[0], str) and loc[0] in paths:
            rest = loc_path(loc[1:])
            path = paths[loc[0]] + (rest if rest[:1] in ("", "[") else f".{rest}")
        else:
            path = _join(prefix, loc_path(loc)) or "(file)"
        if kind in ("union_tag_invalid", "union_tag_not_found"):
            path += ".kind"
        if kind == "extra_forbidden":  # a swept unknown name: the name is wrong, not one value
            path = re.sub(r"\[\d+\]$", "", path)
        lines.append(f"{path}: {_problem(kind, msg, err.get('ctx') or {}, value)}")
    return lines


def _join(prefix: str, path: str) -> str:
    return f"{prefix}.{path}" if prefix and path else prefix or path


def _problem(kind: str, msg: str, ctx: Mapping[str, Any], value: Any) -> str:
    if kind in _BOUNDS:
        key, sign = _BOUNDS[kind]
        return f"must be {sign} {_fmt(ctx[key])}, got {_fmt(value)}"
    if kind == "extra_forbidden":
        return "unknown field"
    if kind == "missing":
        return "required field missing"
    if kind in ("union_tag_invalid", "union_tag_not_found"):
        got = value.get("kind") if isinstance(value, dict) else value
        return f"must be one of {', '.join(STEP_KINDS)}, got {_fmt(got)}"
    if kind == "value_error":
        return msg
    return f"{msg[0].lower()}{msg[1:]}, got {_fmt(value)}"
