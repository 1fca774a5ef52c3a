"""The FastAPI application: ``create_app(settings)``.

Start-up order matters: the registry opens first, the loop is started (or attached), then trials
a crash interrupted are marked and their files recovered, then status polling begins. Shut-down
reverses it, stopping the loop last so the rig is left safe by its own process.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import APIRouter, FastAPI
from fastapi.middleware.cors import CORSMiddleware
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import HTMLResponse
from fastapi.routing import APIRoute
from fastapi.staticfiles import StaticFiles

from hilctl import __version__
from hilctl.api import (
    calibrations,
    control,
    errors,
    params,
    protocol_runs,
    protocols,
    telemetry,
    trials,
)
from hilctl.api.auth import ensure_token
from hilctl.api.guard import DOCS_PATH, Guard
from hilctl.api.loop_client import LoopClient
from hilctl.api.loop_process import LoopProcess
from hilctl.api.protocol_store import ProtocolStore
from hilctl.api.ratelimit import RateLimiter
from hilctl.api.settings import Settings, host_port
from hilctl.api.supervisor import Supervisor
from hilctl.api.telemetry_hub import TelemetryHub
from hilctl.registry import Registry
from hilctl.virtual_env.params import ModelParams, Trial


def _lower_priority(nice: int) -> None:
    """The api yields to the loop, the recorder and rig-sim (spawned before this, unaffected).

    Linux applies niceness per thread; the event loop's thread calls this before any worker
    thread exists, and those inherit it.
    """
    with contextlib.suppress(OSError):
        os.setpriority(os.PRIO_PROCESS, 0, max(nice, os.getpriority(os.PRIO_PROCESS, 0)))


def _say_start_trial(outcome: str) -> None:
    """The terminal that started ``hilctl serve --start-trial`` learns how that trial ended."""
    print(f"hilctl serve: start {outcome}", flush=True)


def operation_id(route: APIRoute) -> str:
    """The route function's name (``start_trial``, ``get_status``): a generated client's method
    names, stable as long as the function keeps its name (tests/test_api_operations.py lists
    them)."""
    return route.name


WEB_DIR = Path(__file__).resolve().parent.parent / "web"
API_PREFIX = "/api/v1"
OPENAPI_PATH = "/openapi.json"  # FastAPI's default, named for the docs page that loads it


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or Settings()
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    token, _ = ensure_token(settings)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        registry = Registry(settings.registry_path)
        client = LoopClient(settings.socket_path, settings.loop_timeout_s)
        held = () if settings.loop_lock_fd is None else (settings.loop_lock_fd,)
        child = LoopProcess(settings.loop_command, held) if settings.loop_command else None
        supervisor = Supervisor(settings, registry, client)
        app.state.registry = registry
        app.state.supervisor = supervisor
        app.state.telemetry = TelemetryHub(
            lambda: (supervisor.status or {}).get("ring"))
        foxglove = None
        try:
            if settings.foxglove is not None:  # foxglove-sdk loads only when asked for
                from hilctl.api.foxglove_bridge import FoxgloveBridge

                foxglove = FoxgloveBridge(app.state.telemetry, *host_port(settings.foxglove))
            if child is not None:
                await child.start(client)  # spawned before nice(): it keeps normal priority
            _lower_priority(settings.api_nice)
            await supervisor.start()
            if settings.start_trial_s is not None and child is not None:
                trial_id, _ = await supervisor.start_trial(Trial(
                    params=ModelParams(gain=settings.start_trial_gain,
                                       offset=settings.start_trial_offset),
                    duration_s=settings.start_trial_s))
                supervisor.report_end(trial_id, _say_start_trial)
            yield
        finally:
            if foxglove is not None:
                await foxglove.close()
            await app.state.telemetry.close()
            await supervisor.close()
            if child is not None:
                await child.stop(client)
                supervisor.end_trial_at_shutdown()
            await client.close()
            registry.close()

    app = FastAPI(title="hilctl", version=__version__, lifespan=lifespan, docs_url=None,
                  redoc_url=None, openapi_url=OPENAPI_PATH,
                  generate_unique_id_function=operation_id,
                  description="Operator service of the hilctl real-time HIL controller. "
                              "Mutating calls need `Authorization: Bearer <token>`.")
    app.state.settings = settings
    app.state.token = token
    app.state.rate_limiter = RateLimiter(settings.rate_limit_per_s, settings.rate_limit_burst)
    app.state.protocols = ProtocolStore(settings.protocols_dir)
    errors.install(app)

    api = APIRouter(prefix=API_PREFIX)
    for module in (control, params, trials, protocol_runs, protocols, calibrations,
                   telemetry):
        api.include_router(module.router)
    app.include_router(api)

    @app.get(DOCS_PATH, include_in_schema=False)
    async def docs() -> HTMLResponse:
        """Swagger UI from the vendored bundle: the docs work without internet access."""
        return get_swagger_ui_html(openapi_url=OPENAPI_PATH, title="hilctl API",
                                   swagger_js_url="/vendor/swagger-ui-bundle.js",
                                   swagger_css_url="/vendor/swagger-ui.css",
                                   swagger_favicon_url="data:,")

    app.mount("/", StaticFiles(directory=WEB_DIR, html=True), name="web")

    if settings.cors_origins:
        app.add_middleware(CORSMiddleware, allow_origins=settings.cors_origins,
                           allow_methods=["GET", "POST", "PUT", "PATCH", "DELETE"],
                           allow_headers=["Authorization", "Content-Type"])
    app.add_middleware(Guard, max_body_bytes=settings.max_body_bytes, token=token,
                       api_prefix=API_PREFIX)
    return app
