"""Fuzzing the input boundaries: every input is accepted or refused with the project's own errors
(a message), never an uncaught exception; the API answers a documented status, never a 500.

Covered: the protocol loader and planner, the rig TOML loader, the ``.ddf`` reader with
``hilctl ddf``'s analysis, and the API's bodies, paths and queries. Deterministic (the
``deterministic`` profile of conftest.py derandomizes) and bounded in examples. The counts of
inputs tried and of clean refusals are printed at the end of the module (``pytest -s``) and are
quoted in the README's Reliability section.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import tempfile
from collections import Counter
from pathlib import Path
from urllib.parse import quote

import pytest
import yaml
from api_inprocess import AUTH, api_client
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hilctl.cli import main
from hilctl.drivers.config import RigConfig, load_rig_config
from hilctl.drivers.interfaces import ConfigurationError
from hilctl.errors import UserError
from hilctl.protocols.plan import plan_protocol
from hilctl.protocols.schema import STEP_KINDS, ProtocolError, parse_protocol

TRIED: Counter[str] = Counter()
REFUSED: Counter[str] = Counter()
FUZZ = settings(max_examples=250, suppress_health_check=[HealthCheck.too_slow])
TWITCH = Path(__file__).resolve().parent / "data" / "workloopR" / "twitch.ddf"


@pytest.fixture(scope="module", autouse=True)
def report_counts():
    yield
    for target in sorted(TRIED):
        print(f"\nfuzz {target}: {TRIED[target]} inputs, {REFUSED[target]} refused cleanly, "
              f"{TRIED[target] - REFUSED[target]} accepted")


def _outcome(target: str, refused: bool) -> None:
    TRIED[target] += 1
    REFUSED[target] += refused


@pytest.fixture(scope="module")
def scratch():
    with tempfile.TemporaryDirectory() as folder:
        yield Path(folder)


# -- values ----------------------------------------------------------------------------------------

NUMBERS = st.one_of(st.integers(-10**6, 10**6), st.integers(), st.floats(),
                    st.sampled_from([0, 1, -1, 0.5, 1e999, -1e999, 1e-320]))
SCALARS = st.one_of(st.none(), st.booleans(), NUMBERS, st.text(max_size=12))


# -- protocols -------------------------------------------------------------------------------------

STEP_KEYS = ["kind", "label", "count", "steps", "between", "values", "mode", "duration_s",
             "n_hops", "gain", "offset", "delay_ms", "initial_height_m", "rate_pps",
             "rates_pps", "amplitudes_v", "train_s", "record_s", "rest_s", "reference",
             "pulse_width_ms", "amplitude_v"]


def _steps(children):
    value = st.one_of(SCALARS, st.sampled_from(STEP_KINDS), st.lists(SCALARS, max_size=4),
                      children, st.dictionaries(st.sampled_from(["gain", "offset", "n_hops"]),
                                                st.lists(SCALARS, max_size=4), max_size=2))
    step = st.dictionaries(st.sampled_from(STEP_KEYS), value, max_size=6).map(
        lambda d: {"kind": d.pop("kind", "trial"), **d})
    return st.lists(step, max_size=3)


STEPS = st.recursive(st.just([{"kind": "rest", "duration_s": 1}]), _steps, max_leaves=12)
PROTOCOLS = st.fixed_dictionaries({
    "metadata": st.fixed_dictionaries({"name": st.sampled_from(["p", "gain_set", "Bad Name", ""]),
                                       "version": st.sampled_from(["1", "1.0.0", "x", 1]),
                                       "description": st.sampled_from(["d", ""])}),
    "steps": STEPS,
}, optional={"defaults": st.dictionaries(st.sampled_from(STEP_KEYS), SCALARS, max_size=4),
             "abort": st.dictionaries(st.sampled_from(["force_limit_n", "fatigue"]), SCALARS,
                                      max_size=2)})


def _plan(text: str | bytes) -> None:
    try:
        plan_protocol(parse_protocol(text))
    except (ProtocolError, UserError) as exc:
        assert str(exc)
        _outcome("protocol", refused=True)
    else:
        _outcome("protocol", refused=False)


@FUZZ
@given(PROTOCOLS)
def test_fuzz_protocol_documents(doc):
    _plan(yaml.safe_dump(doc))


@FUZZ
@given(st.one_of(st.text(max_size=300), st.binary(max_size=300)))
def test_fuzz_protocol_text(text):
    _plan(text)


# -- rig TOML --------------------------------------------------------------------------------------

RIG_TABLES = {name: list(info.annotation.model_fields)  # type: ignore[union-attr]
              for name, info in RigConfig.model_fields.items()
              if hasattr(info.annotation, "model_fields")}


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, float) and math.isnan(value):
        return "nan"
    if isinstance(value, float) and math.isinf(value):
        return "inf" if value > 0 else "-inf"
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if value is None:
        return '""'
    return json.dumps(value) if isinstance(value, str) else repr(value)


TOML_VALUES = st.one_of(SCALARS, st.lists(st.one_of(st.integers(), st.text(max_size=4)),
                                          max_size=3))
RIG_FILES = st.dictionaries(
    st.sampled_from([*RIG_TABLES, "bogus"]),
    st.dictionaries(st.sampled_from([f for fs in RIG_TABLES.values() for f in fs] + ["x"]),
                    TOML_VALUES, max_size=4),
    max_size=4)


def _load_rig(folder: Path, raw: bytes) -> None:
    path = folder / "rig.toml"
    path.write_bytes(raw)
    try:
        load_rig_config(path)
    except ConfigurationError as exc:
        assert str(exc)
        _outcome("rig TOML", refused=True)
    else:
        _outcome("rig TOML", refused=False)


@FUZZ
@given(RIG_FILES)
def test_fuzz_rig_toml_documents(scratch, tables):
    text = "".join(f"[{table}]\n" + "".join(f"{k} = {_toml_value(v)}\n" for k, v in
                                              fields.items()) for table, fields in tables.items())
    _load_rig(scratch, text.encode())


@FUZZ
@given(st.one_of(st.binary(max_size=200), st.text(max_size=200).map(str.encode)))
def test_fuzz_rig_toml_bytes(scratch, raw):
    _load_rig(scratch, raw)


# -- .ddf ------------------------------------------------------------------------------------------


def _small_twitch() -> list[str]:
    """twitch.ddf with its data cut to the 400 samples around the pulse (fast to mutate)."""
    lines = TWITCH.read_text().splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("Sample\t")) + 1
    pulse = next(i for i in range(start, len(lines)) if lines[i].rstrip().endswith("\t1"))
    return lines[:start] + lines[pulse - 100:pulse + 300]


SMALL_TWITCH = _small_twitch()
TOKENS = st.sampled_from(["nan", "NaN", "inf", "-inf", "1e999", "", "x", "-0", "1e-320", "0",
                          "1", "\t", "Stimulus-Twitch", "Stimulus-Train", "Sine Wave", ":"])
EDITS = st.lists(st.tuples(st.sampled_from(["cell", "line", "delete", "duplicate", "cut"]),
                           st.integers(0, len(SMALL_TWITCH) - 1), st.integers(0, 12),
                           st.one_of(TOKENS, st.text(max_size=8))), min_size=1, max_size=4)


def _edited(lines: list[str], edits) -> str:
    lines = list(lines)
    for op, row, column, token in edits:
        row %= len(lines) or 1
        if not lines:
            break
        if op == "cell":
            cells = lines[row].split("\t")
            cells[column % len(cells)] = token
            lines[row] = "\t".join(cells)
        elif op == "line":
            lines[row] = token
        elif op == "delete":
            del lines[row]
        elif op == "duplicate":
            lines.insert(row, lines[row])
        else:
            lines = lines[:row]
    return "\n".join(lines) + "\n"


@FUZZ
@given(EDITS)
def test_fuzz_ddf_files_and_the_ddf_command(scratch, edits):
    path = scratch / "fuzz.ddf"
    path.write_text(_edited(SMALL_TWITCH, edits), encoding="latin-1", errors="replace")
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        status = main(["ddf", str(path), "--json"])  # read_ddf, then the twitch analysis
    assert status in (0, 2)
    _outcome(".ddf", refused=status == 2)


# -- API -------------------------------------------------------------------------------------------

DOCUMENTED = {200, 201, 204, 400, 401, 404, 405, 409, 413, 422, 429, 503}
RUN_ID = "20261221T205839Z-gain_set-2a89a194"  # a protocol run's id, well formed
FIELDS = ["gain", "offset", "delay_ms", "t_ext_s", "initial_height_m", "duration_s",
          "overrides", "protocol", "yaml", "f_max_n", "max_force_n", "colour",
          "dt_s", "allowed_overruns", "flight_muscle", "force_max_n"]  # fixed, int, enum, limit
JSON_VALUES = st.recursive(SCALARS, lambda inner: st.one_of(
    st.lists(inner, max_size=3), st.dictionaries(st.sampled_from(FIELDS), inner, max_size=3)),
    max_leaves=8)
BODIES = st.one_of(st.dictionaries(st.sampled_from(FIELDS), JSON_VALUES, max_size=4),
                   JSON_VALUES, PROTOCOLS.map(lambda d: {"yaml": yaml.safe_dump(d)}))
REQUESTS = st.one_of(
    st.tuples(st.sampled_from(["PATCH /params", "POST /trials", "POST /protocols",
                               "PUT /protocols/p"]),
              st.one_of(BODIES.map(lambda b: json.dumps(b).encode()), st.binary(max_size=40))),
    st.tuples(st.sampled_from(["GET /trials/", "GET /protocols/", "GET /trials?limit=",
                               "GET /trials?since=", "GET /trials/" + "0" * 32 + "?wait_s=",
                               "GET /protocol-runs/", "GET /trials?protocol_run_id=",
                               "POST /protocol-runs/", "POST /trials/"]),
              st.one_of(st.text(max_size=20), st.just(RUN_ID)).map(lambda t: t.encode())),
)


@pytest.fixture(scope="module")
def api(tmp_path_factory):
    with api_client(tmp_path_factory.mktemp("fuzz-api"), rate_limit_per_s=1e6,
                    rate_limit_burst=10**6) as client:
        yield client


@FUZZ
@given(REQUESTS)
def test_fuzz_api_requests(api, request_and_payload):
    route, payload = request_and_payload
    method, path = route.split(" ")
    if method == "GET" or path.endswith("/"):  # the payload is in the path (a stop)
        tail = "/stop" if method == "POST" else ""
        response = api.request(method, "/api/v1" + path + quote(payload.decode(), safe="")
                               + tail, headers=AUTH)
    else:
        response = api.request(method, "/api/v1" + path, content=payload,
                               headers={**AUTH, "content-type": "application/json"})
    assert response.status_code in DOCUMENTED, (response.status_code, response.text)
    if response.status_code >= 400:
        assert response.json()["message"]
    _outcome("API", refused=400 <= response.status_code < 500)
