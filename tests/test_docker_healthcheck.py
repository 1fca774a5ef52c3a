"""The image's health check asks the address the running service was given, not a fixed port."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

_PATH = Path(__file__).resolve().parents[1] / "docker" / "healthcheck.py"
_SPEC = importlib.util.spec_from_file_location("healthcheck", _PATH)
healthcheck = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(healthcheck)

SERVE = ["/opt/hilctl/bin/python", "/opt/hilctl/bin/hilctl", "serve"]


def test_the_service_is_found_among_the_containers_processes():
    cmdlines = [["/sbin/docker-init", "--", "hilctl", "serve", "--sim"],
                [*SERVE, "--sim", "--port", "9000"]]
    assert healthcheck.serve_argv(cmdlines) == ["--sim"]
    assert healthcheck.serve_argv(cmdlines[1:]) == ["--sim", "--port", "9000"]
    assert healthcheck.serve_argv([["python", "-m", "hilctl.cli", "loop"], []]) is None


@pytest.mark.parametrize(("argv", "env", "url"), [
    ([], {}, "http://127.0.0.1:8000/api/v1/health"),
    (["--sim", "--host", "0.0.0.0", "--port", "9000"], {"HILCTL_PORT": "8000"},
     "http://127.0.0.1:9000/api/v1/health"),
    (["--port=9001"], {}, "http://127.0.0.1:9001/api/v1/health"),
    (["--rig", "rig.toml"], {"HILCTL_PORT": "8100", "HILCTL_HOST": "10.0.0.2"},
     "http://10.0.0.2:8100/api/v1/health"),
    (["--host", "::"], {}, "http://[::1]:8000/api/v1/health"),
])
def test_the_url_is_the_command_lines_then_the_environments_then_the_default(argv, env, url):
    assert healthcheck.health_url(argv, env) == url
