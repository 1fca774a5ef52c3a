"""Security of the operator service, against a real ``hilctl serve`` on loopback.

Run without a loop: authentication, limits and CORS are decided before any command reaches it.
"""

from __future__ import annotations

import stat

import httpx
import pytest
from api_harness import Server

from hilctl.api.settings import Settings

PROTOCOL = """
metadata: {name: auth_probe, version: "1.0", description: probe}
steps:
  - {kind: trial, gain: 1.0, duration_s: 1.0}
"""
ANY_ID = "0" * 32
MUTATING = [
    ("POST", "/trials", {"gain": 1.0}),
    ("POST", f"/trials/{ANY_ID}/stop", None),
    ("PATCH", "/params", {"gain": 2.0}),
    ("POST", "/protocols", {"yaml": PROTOCOL}),
    ("PUT", "/protocols/auth_probe", {"yaml": PROTOCOL}),
    ("DELETE", "/protocols/auth_probe", None),
    ("POST", "/estop", None),
    ("POST", "/recover", None),
]


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with Server(tmp_path_factory.mktemp("auth")) as s:
        yield s


@pytest.mark.parametrize(("method", "path", "body"), MUTATING)
@pytest.mark.parametrize("header", [None, "Bearer wrong-token", "Basic dXNlcjpwYXNz", "Bearer"])
def test_mutating_calls_need_the_token(server, method, path, body, header):
    headers = {"Authorization": header} if header else {}
    with server.client() as c:
        r = c.request(method, path, json=body, headers=headers)
    assert r.status_code == 401, r.text
    assert r.headers["www-authenticate"] == "Bearer"


def test_refused_calls_change_nothing(server):
    with server.client() as c:
        assert c.post("/protocols", json={"yaml": PROTOCOL},
                      headers={"Authorization": "Bearer nope"}).status_code == 401
        assert c.get("/protocols/auth_probe").status_code == 404
        assert c.post("/protocols", json={"yaml": PROTOCOL.replace("auth_probe", "kept")},
                      headers=server.auth).status_code == 201
        assert c.delete("/protocols/kept").status_code == 401
        assert c.get("/protocols/kept").status_code == 200
        assert not (server.data_dir / "protocols" / "auth_probe.yaml").exists()


def test_reads_need_no_token(server):
    with server.client() as c:
        for path in ("/health", "/status", "/trials", "/protocols"):
            assert c.get(path).status_code == 200, path


def test_cors_closed_by_default(server):
    origin = {"Origin": "http://evil.example"}
    with server.client() as c:
        pre = c.options("/estop", headers={**origin, "Access-Control-Request-Method": "POST"})
        get = c.get("/status", headers=origin)
    assert "access-control-allow-origin" not in pre.headers
    assert "access-control-allow-origin" not in get.headers


def test_body_size_limit(server):
    big = {"yaml": "# " + "x" * (2 << 20)}
    with server.client() as c:
        r = c.post("/protocols", json=big, headers=server.auth)
    assert r.status_code == 413
    assert "limit of 1048576 bytes" in r.json()["message"]


def test_security_headers(server):
    with server.client() as c:
        r = c.get("/health")
    assert r.headers["x-content-type-options"] == "nosniff"
    assert "default-src 'self'" in r.headers["content-security-policy"]


def test_binds_loopback_by_default():
    assert Settings().host == "127.0.0.1"
    assert Settings().cors_origins == []


def test_generated_token_printed_once_and_private(tmp_path):
    with Server(tmp_path, token=None) as first:
        pass
    path = tmp_path / "api_token"
    token = path.read_text().strip()
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert token in "".join(first.stdout)
    second = Server(tmp_path, token=None)
    second.token = token
    with second, second.client() as c:
        assert c.post("/recover", headers={"Authorization": "Bearer x"}).status_code == 401
        # past auth: no loop runs, so the command itself is refused with 503
        assert c.post("/recover", headers=second.auth).status_code == 503
    assert token not in "".join(second.stdout)


def test_empty_token_setting_means_generate_not_open(tmp_path):
    s = Server(tmp_path, token=None, env={"HILCTL_API_TOKEN": ""})
    s.env["HILCTL_API_TOKEN"] = ""
    with s, s.client() as c:
        assert c.post("/recover").status_code == 401
        assert c.post("/recover", headers={"Authorization": "Bearer"}).status_code == 401
    assert (tmp_path / "api_token").read_text().strip() in "".join(s.stdout)


def test_estop_is_never_rate_limited(tmp_path):
    env = {"HILCTL_RATE_LIMIT_PER_S": "0.001", "HILCTL_RATE_LIMIT_BURST": "3"}
    with Server(tmp_path, env=env) as s, s.client() as c:
        recover = [c.post("/recover", headers=s.auth).status_code for _ in range(6)]
        estop = [c.post("/estop", headers=s.auth).status_code for _ in range(30)]
    assert recover == [503, 503, 503, 429, 429, 429]
    assert set(estop) == {503}  # every e-stop reached the loop client (none runs here)


def test_wrong_token_is_not_rate_limited_into_success(tmp_path):
    """Auth comes first: a flood of bad tokens is refused with 401, never 429 or 2xx."""
    env = {"HILCTL_RATE_LIMIT_PER_S": "0.001", "HILCTL_RATE_LIMIT_BURST": "1"}
    with Server(tmp_path, env=env) as s, s.client() as c:
        codes = {c.post("/recover", headers={"Authorization": "Bearer bad"}).status_code
                 for _ in range(5)}
    assert codes == {401}


def test_server_refuses_non_loopback_by_default(server):
    with pytest.raises(httpx.ConnectError):
        httpx.get(f"http://127.0.0.2:{server.port}/api/v1/health", timeout=2)
