"""Request and response models; parameter fields carry the CLI's names and the model's ranges."""

from __future__ import annotations

from typing import Annotated, Any, Literal, get_args

from pydantic import BaseModel, ConfigDict, Field, Strict, create_model

from hilctl.api.loop_process import LoopProcessState
from hilctl.api.run_progress import ProgressState
from hilctl.registry import RecordStatus
from hilctl.runtime.manager import LIVE_LIMIT_FIELDS, LIVE_MODEL_FIELDS
from hilctl.runtime.safety import SafetyLimits
from hilctl.runtime.status import LoopState
from hilctl.virtual_env.params import FIXED_PER_RIG, ModelParams, Trial
from hilctl.virtual_env.stimulation import Calibration, StimCode

#: What GET /status says of the loop: its own lifecycle state, or unavailable when it does not
#: answer.
ReportedLoopState = LoopState | Literal["unavailable"]
#: Trial ids are generated hex; the pattern keeps any path built from one inside the data dir.
TRIAL_ID_PATTERN = r"^[0-9a-f]{32}$"
#: A protocol run's id: its directory's name, ``<UTC stamp>-<protocol>-<8 hex>[-n]``
#: (hilctl.protocols.runner.ProtocolRunner.new_run).
RUN_ID_PATTERN = r"^[0-9]{8}T[0-9]{6}Z-[a-z0-9][a-z0-9_\-]*-[0-9a-f]{8}(-[0-9]+)?$"
RUN_ID_MAX_CHARS = 128
PROTOCOL_NAME_PATTERN = r"^[a-z0-9][a-z0-9_\-]*$"
ProtocolName = Annotated[str, Field(pattern=PROTOCOL_NAME_PATTERN, max_length=80)]

START_FIELDS = ("initial_height_m", "duration_s")
#: The model fields an operator gives in an override: every one but the live knobs (fields of
#: their own) and those fixed per rig (refused, saying why).
OVERRIDE_FIELDS = tuple(name for name in ModelParams.model_fields
                        if name not in LIVE_MODEL_FIELDS and name not in FIXED_PER_RIG)
_NUMBERS = (float, int)


def _optional(model: type[BaseModel], names: tuple[str, ...]) -> dict[str, Any]:
    """``create_model``'s definitions of ``model``'s fields ``names``, each optional with the same
    type, range and description (typed Any: ``create_model`` takes them as ``**kwargs`` beside its
    own ``__config__`` and ``__base__``).

    A number is strict: an operator's ``true`` is no gain of 1 and ``"2"`` no gain of 2 (the
    model's own lax mode would take both); a whole number still counts as a float.
    """
    fields: dict[str, Any] = {}
    for name in names:
        info = model.model_fields[name]
        annotation: Any = info.annotation  # None only for a field without one: ours have one
        kind = annotation | None
        strict = [Strict()] if set(get_args(kind)) & set(_NUMBERS) else []
        metadata = [*strict, *info.metadata]
        fields[name] = (Annotated[kind, *metadata] if metadata else kind,
                        Field(None, description=info.description))
    return fields


class _Closed(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


#: A live change: the model fields and safety limits the loop accepts during a trial.
ParamsPatch = create_model(
    "ParamsPatch", __base__=_Closed,
    **_optional(ModelParams, LIVE_MODEL_FIELDS), **_optional(SafetyLimits, LIVE_LIMIT_FIELDS),
)

_TrialFields = create_model(
    "_TrialFields", __base__=_Closed,
    **_optional(ModelParams, LIVE_MODEL_FIELDS), **_optional(Trial, START_FIELDS),
)
#: A trial's overrides, each checked as strictly as a field of its own.
Overrides = create_model("Overrides", __base__=_Closed, **_optional(ModelParams, OVERRIDE_FIELDS))


class TrialRequest(_TrialFields):
    """An ad-hoc trial (CLI names plus ``overrides`` for any other model field), or a protocol."""

    overrides: dict[str, Any] = Field(
        default_factory=dict, max_length=64,
        description="any other ModelParams field by name (e.g. f_max_n), for this trial only; "
                    "not dt_s (the tick period is fixed per rig)")
    protocol: ProtocolName | None = Field(
        None, description="run this protocol's trials in order instead of one ad-hoc trial")

    def trial_fields(self) -> dict[str, Any]:
        return self.model_dump(exclude_none=True, exclude={"overrides", "protocol"})


# -- responses -------------------------------------------------------------------------------------


class Health(BaseModel):
    ok: bool
    version: str
    loop: Literal["connected", "unavailable"]


class Timing(BaseModel):
    model_config = ConfigDict(extra="allow")

    lateness_us: dict[str, float | None] = {}
    tet_us: dict[str, float | None] = {}
    overruns: int | None = Field(None, description="the last trial's (last_trial.overruns); "
                                                   "null while a trial runs or before the first")
    ring_drops: int | None = Field(None, description="the last trial's (last_trial.ring_drops)")


class TrialOut(BaseModel):
    id: str
    status: RecordStatus
    created_at: str
    started_at: str | None
    finished_at: str | None
    params: dict[str, Any] = Field(description="the full Trial: params, initial_height_m, ...")
    protocol_run_id: str | None
    protocol_step: int | None
    protocol_name: str | None
    protocol_hash: str | None
    metrics: dict[str, Any] | None
    events: list[Any] | None
    start_tick: int | None
    error: str | None
    mcap_url: str | None = None


class ServiceEvent(BaseModel):
    time: str = Field(description="ISO 8601, UTC")
    event: Literal["loop_exited", "loop_restarting", "loop_restarted", "loop_restart_failed",
                   "loop_down"]
    detail: str


class LoopInfo(BaseModel):
    """The loop process as the service sees it (``state`` above is the loop's own lifecycle)."""

    state: LoopProcessState = Field(
        description="up: it answers; restarting: it exited and is being started again; down: "
                    "not answering and no restart pending")
    managed: bool = Field(description="the service started this loop and restarts it if it exits")
    pid: int | None = None
    restarts: int = Field(0, description="times the service started the loop again")
    last_exit: str | None = Field(None, description="how the loop last ended, e.g. "
                                                    "'killed by SIGKILL', 'exit status 1'")
    events: list[ServiceEvent] = Field(
        default_factory=list, description="the service's loop events, oldest first (bounded)")


class StimulationInUse(BaseModel):
    """How the loop turns the reflex's u into pulses: the code and the calibration it inverts."""

    code: StimCode
    calibration_id: str = Field(description="a run id (GET /calibrations/{calibration_id})")


class Status(BaseModel):
    state: ReportedLoopState
    loop: LoopInfo
    loop_error: str | None = Field(None, description="why the loop is unavailable")
    tick: int | None = None
    phase: str | None = None
    faults: list[Any] = []
    timing: Timing | None = None
    guarantees: dict[str, Any] | None = Field(
        None, description="real-time guarantees the loop obtained (SCHED_FIFO, mlockall...)")
    stimulation: StimulationInUse | None = Field(
        None, description="the stimulation code and calibration the loop's trials use")
    loop_trial: dict[str, Any] | None = Field(None, description="the loop's own view")
    last_trial: dict[str, Any] | None = None
    active_trial: TrialOut | None = None
    protocol_run: ProtocolRunOut | None = Field(
        None, description="the protocol run going now, with its progress")
    status_age_s: float | None = Field(None, description="age of the loop status shown")


class TrialCreated(BaseModel):
    id: str = Field(description="the (first) trial's id")
    status: RecordStatus
    tick: int | None = Field(None, description="the loop tick the trial started at")
    protocol_run_id: str | None = None
    trial_ids: list[str] = Field(description="every trial created (one unless a protocol)")


class TrialList(BaseModel):
    trials: list[TrialOut]
    total: int
    limit: int
    offset: int


class ParamsOut(BaseModel):
    params: dict[str, Any]
    limits: dict[str, Any] | None = Field(None, description="the loop's safety limits")
    tick: int | None = Field(None, description="for a change: the first tick it applies to")


class CommandResult(BaseModel):
    ok: bool = True
    tick: int | None = None


class StopResult(CommandResult):
    """What a stop did (``tick``: the loop tick the running trial stopped at)."""

    stopped_trial_id: str | None = Field(description="the trial that was running, or null")
    protocol_run_id: str | None = Field(description="the protocol run stopped with it, or null")
    dropped_trial_ids: list[str] = Field(description="queued trials that will not run")
    message: str


class RunProgress(BaseModel):
    """Where a protocol run is (docs/reference/http-api.md#protocol-runs)."""

    state: ProgressState
    step: int = Field(description="the step now, 1-based (n_steps once finished)")
    n_steps: int
    step_index: int = Field(description="0-based: the trials' protocol_step")
    kind: str = Field(description="trial, twitch, tetanus or rest")
    label: str
    steps_done: int
    trial_id: str | None = Field(description="the step's trial while one runs")
    rest_remaining_s: float | None = Field(description="while a rest")
    elapsed_s: float = Field(description="since the run started (wall clock)")
    remaining_s: float = Field(description="planned time left, 0 once the run has ended")
    eta: str | None = Field(description="ISO 8601: now + remaining_s; null once ended")
    planned_total_s: float
    message: str = Field(description="why it was aborted or failed, else empty")


class ProtocolRunOut(BaseModel):
    id: str = Field(description="the run's one id: its directory under protocol_runs/")
    protocol: str
    protocol_hash: str
    status: RecordStatus
    created_at: str
    finished_at: str | None
    error: str | None
    trial_ids: list[str] = Field(description="its trials and contractions, in step order")
    progress: RunProgress | None = Field(
        description="null before its first step, and for a run this service did not start")


class EStopResult(CommandResult):
    delivered: bool = Field(True, description="the loop received it; false: no loop process "
                                              "is running, see message")
    message: str | None = Field(None, description="when not delivered: why the rig is safe")


class ProtocolUpload(_Closed):
    yaml: str = Field(max_length=256 * 1024, description="the protocol file's text")


class ProtocolSummary(BaseModel):
    name: str
    version: str
    description: str
    source: Literal["library", "user"]
    sha256: str
    trials: int
    total_duration_s: float


class ProtocolDetail(ProtocolSummary):
    yaml: str
    protocol: dict[str, Any]
    steps: list[str] = Field(description="the expanded schedule, one line per step")


CalibrationSource = Literal["registry", "default"]
_SOURCE = Field(description="registry: measured by a stimulation_calibration run in this data "
                            "directory; default: the shipped default preparation's, which the "
                            "simulated rigs use unless told otherwise")


class CalibrationSummary(BaseModel):
    """One line of the list: enough to choose a calibration without fetching every curve."""

    run_id: str
    created: str = Field(description="ISO 8601")
    rig: str
    source: CalibrationSource = _SOURCE
    pulse_width_us: int
    amplitude_v: float
    max_rate_pps: float = Field(description="the force–frequency curve's highest rate")
    max_force_n: float = Field(description="the force–frequency curve's highest plateau")
    twitch_peak_force_n: float
    rms_error_n: float | None = Field(description="the model fit's RMS error (None: not fitted)")
    url: str


class CalibrationOut(Calibration):
    """A whole calibration as measured (hilctl.virtual_env.stimulation.Calibration) and where it is
    kept."""

    source: CalibrationSource = _SOURCE


class Problem(BaseModel):
    """Every refusal: ``message`` is readable; ``detail`` keeps FastAPI's shape."""

    message: str | None = None
    detail: Any = None


_REFUSALS: dict[int, dict[str, Any]] = {
    401: {"model": Problem, "description": "missing or wrong bearer token (nothing changed)"},
    404: {"model": Problem, "description": "no such trial, protocol, calibration or file"},
    409: {"model": Problem, "description": "conflicts with the loop's or the store's state"},
    413: {"model": Problem, "description": "request body too large"},
    422: {"model": Problem, "description": "invalid input: every problem, each with its field, "
                                           "value and allowed range"},
    429: {"model": Problem, "description": "too many mutating calls (never for e-stop)"},
    503: {"model": Problem, "description": "the loop is not running or not answering"},
}
#: What every mutating call may be refused for before its route runs (token, rate).
MUTATING_REFUSALS = (401, 429)


def refusals(*codes: int) -> dict[int | str, dict[str, Any]]:
    """The OpenAPI responses of the refusals a route can give: only those, so that a generated
    client (and its reader) need not handle a 409 where none can come."""
    return {code: _REFUSALS[code] for code in sorted(codes)}
