"""Schemathesis over the service's own OpenAPI schema: generated requests never get a 5xx.

The one 5xx the service gives on purpose is 503 "the loop is not running": without a loop it is
accepted only with that message; against ``serve --sim`` no 5xx at all. Every response must also
match its documented status code, content type and schema.
"""

from __future__ import annotations

import pytest
import schemathesis
from api_harness import Server, loop_available
from hypothesis import HealthCheck, given, settings
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    response_schema_conformance,
    status_code_conformance,
)

_UNLIMITED = {"HILCTL_RATE_LIMIT_PER_S": "100000", "HILCTL_RATE_LIMIT_BURST": "100000"}


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with Server(tmp_path_factory.mktemp("schema"), env=_UNLIMITED) as s:
        yield s


def _operations(server):
    loaded = schemathesis.openapi.from_url(server.url + "/openapi.json")
    return [result.ok() for result in loaded.get_all_operations()]


def _fuzz(server, examples: int, allow_503: bool) -> None:
    operations = _operations(server)
    assert len(operations) >= 13
    for operation in operations:
        @given(case=operation.as_strategy())
        @settings(max_examples=examples, deadline=None, derandomize=True, database=None,
                  suppress_health_check=list(HealthCheck))
        def check(case):
            response = case.call(base_url=server.url, headers=server.auth, timeout=30)
            where = f"{case.method} {case.formatted_path}: {response.status_code}"
            if allow_503 and response.status_code == 503:
                assert "loop not reachable" in response.json()["message"], where
            else:
                assert response.status_code < 500, f"{where} {response.text}"
            case.validate_response(response, checks=[
                status_code_conformance, content_type_conformance, response_schema_conformance])

        check()


def test_no_server_errors(server):
    """Every operation, 25 generated requests each (deterministic: derandomized)."""
    _fuzz(server, 25, allow_503=True)


@pytest.mark.skipif(not loop_available(),
                    reason="needs the real loop: `hilctl loop` is not available yet")
def test_no_server_errors_with_the_loop(tmp_path):
    """The same against ``serve --sim``: trials start, e-stops fault the loop; still no 5xx."""
    with Server(tmp_path, sim=True, env=_UNLIMITED) as s:
        _fuzz(s, 10, allow_503=False)
