"""The OpenAPI schema a generated client is built from: stable operation ids, and on each route
only the refusals it can give (a client need not handle a 409 from ``GET /status``)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from api_inprocess import api_client

#: (method, path) -> (operationId, documented error codes). A renamed route function or a new
#: refusal changes a generated client: this list is where that is decided.
OPERATIONS = {
    ("get", "/health"): ("get_health", set()),
    ("get", "/status"): ("get_status", set()),
    ("post", "/estop"): ("estop", {"401", "503"}),
    ("post", "/recover"): ("recover", {"401", "409", "429", "503"}),
    ("get", "/params"): ("get_params", {"503"}),
    ("patch", "/params"): ("set_params", {"401", "413", "422", "429", "503"}),
    ("post", "/trials"): ("start_trial", {"401", "409", "413", "422", "429", "503"}),
    ("get", "/trials"): ("list_trials", {"422"}),
    ("post", "/trials/{trial_id}/stop"): ("stop_trial",
                                          {"401", "404", "409", "422", "429", "503"}),
    ("get", "/trials/{trial_id}"): ("get_trial", {"404", "422"}),
    ("get", "/trials/{trial_id}/mcap"): ("get_trial_mcap", {"404", "422"}),
    ("get", "/protocols"): ("list_protocols", set()),
    ("post", "/protocols"): ("create_protocol", {"401", "409", "413", "422", "429"}),
    ("get", "/protocols/{name}"): ("get_protocol", {"404", "422"}),
    ("put", "/protocols/{name}"): ("replace_protocol", {"401", "409", "413", "422", "429"}),
    ("delete", "/protocols/{name}"): ("delete_protocol", {"401", "404", "409", "422", "429"}),
    ("get", "/calibrations"): ("list_calibrations", set()),
    ("get", "/calibrations/{calibration_id}"): ("get_calibration", {"404", "409", "422"}),
    ("get", "/protocol-runs/{run_id}"): ("get_protocol_run", {"404", "422"}),
    ("post", "/protocol-runs/{run_id}/stop"): ("stop_protocol_run",
                                               {"401", "404", "409", "422", "429", "503"}),
}
HTTP_API_DOC = Path(__file__).resolve().parent.parent / "docs" / "reference" / "http-api.md"
#: A row of the reference's route table: | GET/PUT | `/protocols/{name}` | ...
_ROUTE_ROW = re.compile(r"^\| ([A-Z/]+) \| `([^`?]+)[^`]*` \|", re.MULTILINE)


@pytest.fixture(scope="module")
def operations(tmp_path_factory):
    with api_client(tmp_path_factory.mktemp("openapi")) as c:
        spec = c.get("/openapi.json").json()
    return {(method, path.removeprefix("/api/v1")): op
            for path, ops in spec["paths"].items() for method, op in ops.items()}


def test_every_route_has_its_named_operation_id(operations):
    assert {k: op["operationId"] for k, op in operations.items()} == {
        k: op_id for k, (op_id, _) in OPERATIONS.items()}


def test_operation_ids_are_unique(operations):
    ids = [op["operationId"] for op in operations.values()]
    assert len(ids) == len(set(ids))


def test_each_route_documents_only_the_refusals_it_can_give(operations):
    errors = {k: {c for c in op["responses"] if c >= "400"} for k, op in operations.items()}
    assert errors == {k: codes for k, (_, codes) in OPERATIONS.items()}


def test_status_documents_no_conflict_and_needs_no_token(operations):
    assert "409" not in operations[("get", "/status")]["responses"]
    assert "401" not in operations[("get", "/status")]["responses"]


def test_a_refusal_is_described_with_the_problem_shape(operations):
    refusal = operations[("post", "/trials")]["responses"]["422"]
    assert refusal["content"]["application/json"]["schema"] == {
        "$ref": "#/components/schemas/Problem"}


def test_the_reference_names_every_route_as_the_openapi_does(operations):
    """The reference's route table and the OpenAPI list the same methods and paths, with the
    same path parameters (the docs once wrote /calibrations/{run_id} for {calibration_id})."""
    documented = {(method.lower(), path)
                  for methods, path in _ROUTE_ROW.findall(HTTP_API_DOC.read_text())
                  for method in methods.split("/") if method != "WS"}
    assert documented == set(operations)
