"""The web page is served by the app, with everything it loads vendored (no CDN)."""

from __future__ import annotations

import re

import pytest
from api_harness import Server


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with Server(tmp_path_factory.mktemp("web")) as s:
        yield s


def test_page_and_its_assets_are_served_locally(server):
    with server.client(base_url=server.url) as c:
        page = c.get("/")
        assert page.status_code == 200 and "text/html" in page.headers["content-type"]
        assets = re.findall(r'(?:src|href)="([^"]+)"', page.text)
        assert "vendor/uPlot.iife.min.js" in assets and "app.js" in assets
        for asset in assets:
            assert not asset.startswith(("http:", "https:", "//")), asset
            assert c.get("/" + asset).status_code == 200, asset
        script = c.get("/app.js").text
    assert "https://" not in script and "http://" not in script
    assert "/api/v1/telemetry" in script or "${API}/telemetry" in script


def test_openapi_docs_use_vendored_assets(server):
    with server.client(base_url=server.url) as c:
        docs = c.get("/docs")
        assert docs.status_code == 200
        assets = re.findall(r'(?:src|href)="([^"]+)"', docs.text)
        assert "/vendor/swagger-ui-bundle.js" in assets
        for asset in assets:
            assert not asset.startswith(("http:", "https:", "//")), asset
            if not asset.startswith("data:"):
                assert c.get(asset).status_code == 200, asset
        assert c.get("/redoc").status_code == 404  # ReDoc would need a CDN
        schema = c.get("/openapi.json").json()
    paths = schema["paths"]
    for path in ("/api/v1/health", "/api/v1/status", "/api/v1/params", "/api/v1/trials",
                 "/api/v1/trials/{trial_id}", "/api/v1/trials/{trial_id}/mcap",
                 "/api/v1/trials/{trial_id}/stop", "/api/v1/protocols",
                 "/api/v1/protocols/{name}", "/api/v1/estop", "/api/v1/recover",
                 "/api/v1/calibrations", "/api/v1/calibrations/{calibration_id}"):
        assert path in paths, path
    gain = schema["components"]["schemas"]["TrialRequest"]["properties"]["gain"]
    assert {"minimum": 0.0, "maximum": 100.0}.items() <= gain["anyOf"][0].items()
