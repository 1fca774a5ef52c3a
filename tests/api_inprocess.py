"""The API app in this process (FastAPI's TestClient), without a loop: for input-handling tests.

Requests are validated before any command reaches the loop, so without one a valid request is
answered 503 and an invalid one with its 4xx; server exceptions become answers (a 500 is a
failure the tests can see) instead of being raised into the test.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from fastapi.testclient import TestClient

from hilctl.api.app import create_app
from hilctl.api.settings import Settings

TOKEN = "inprocess-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


@contextmanager
def api_client(data_dir: Path, **settings: object) -> Iterator[TestClient]:
    app = create_app(Settings(data_dir=data_dir, api_token=TOKEN, **settings))
    with TestClient(app, raise_server_exceptions=False, base_url="http://testserver") as client:
        yield client
