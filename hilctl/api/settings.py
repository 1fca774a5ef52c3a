"""Service configuration from the environment (``HILCTL_*``), validated once at start."""

from __future__ import annotations

from pathlib import Path
from typing import Self

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

#: Where ``hilctl serve --foxglove`` serves Foxglove's WebSocket protocol when given no address.
FOXGLOVE_DEFAULT = "127.0.0.1:8765"


def host_port(text: str) -> tuple[str, int]:
    """``HOST:PORT`` (IPv6 hosts in brackets) as its parts; ValueError naming the text and
    what is allowed."""
    host, sep, port_text = text.rpartition(":")
    port = int(port_text) if port_text.isdigit() else -1
    if not sep or not host or not 0 <= port <= 65535:
        raise ValueError(f"{text!r}: must be HOST:PORT with a port in [0, 65535] "
                         f"(such as {FOXGLOVE_DEFAULT})")
    return host.removeprefix("[").removesuffix("]"), port


class Settings(BaseSettings):
    """Everything the api process needs; closed by default (loopback, no CORS, small bodies)."""

    model_config = SettingsConfigDict(env_prefix="HILCTL_", extra="ignore", allow_inf_nan=False)

    api_token: SecretStr | None = Field(
        None, description="bearer token for mutating calls; generated into the data dir if unset")
    data_dir: Path = Field(Path("data"), description="registry, trials, protocols and token")
    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535)
    cors_origins: list[str] = Field(default_factory=list, description="empty: CORS closed")
    max_body_bytes: int = Field(1 << 20, ge=1024, le=64 << 20)
    loop_socket: Path | None = Field(None, description="default: <data_dir>/loop.sock")
    loop_command: list[str] | None = Field(
        None, description="start this loop process under the service (else attach or none)")
    loop_lock_fd: int | None = Field(
        None, ge=0, description="set by hilctl serve: the data directory's lock it holds, "
                                "handed to the loop it starts")
    start_trial_s: float | None = Field(None, gt=0.0, le=3600.0,
                                        description="run one default trial of this length once "
                                                    "the loop is up (the demo / smoke run)")
    start_trial_gain: float = Field(4.0, ge=0.0, le=100.0, description="that trial's G_n: "
                                    "where the default simulated preparation hops (≈ 440 mm)")
    start_trial_offset: float = Field(0.1, ge=0.0, le=1.0, description="that trial's offset")
    foxglove: str | None = Field(
        None, description="HOST:PORT of a Foxglove WebSocket server fed from the telemetry "
                          "(hilctl serve --foxglove); unset: none")
    loop_timeout_s: float = Field(2.0, gt=0.0, le=60.0)
    status_period_s: float = Field(0.1, gt=0.0, le=10.0,
                                   description="how often the service polls the loop's status")
    api_nice: int = Field(
        5, ge=0, le=19, description="niceness the api process takes once the loop is started: "
                                    "under load it yields the CPU to the rig's processes")
    rate_limit_per_s: float = Field(
        20.0, gt=0.0, description="mutating calls per second per client (e-stop exempt)")
    rate_limit_burst: int = Field(40, ge=1)
    loop_restart_max: int = Field(
        5, ge=0, le=100, description="restarts of a loop that exited within any "
                                     "loop_restart_window_s; past it the loop stays down "
                                     "(0: never restart)")
    loop_restart_window_s: float = Field(600.0, gt=0.0, le=86400.0)
    loop_restart_backoff_s: float = Field(
        0.5, gt=0.0, le=600.0, description="wait before the first restart; doubled for each "
                                           "further restart within the window")
    loop_restart_backoff_max_s: float = Field(30.0, gt=0.0, le=600.0,
                                              description="the longest wait before a restart")

    @field_validator("foxglove")
    @classmethod
    def _foxglove_address(cls, value: str | None) -> str | None:
        if value is not None:
            host_port(value)
        return value

    @model_validator(mode="after")
    def _backoff_bounded(self) -> Self:
        if self.loop_restart_backoff_max_s < self.loop_restart_backoff_s:
            raise ValueError(
                f"loop_restart_backoff_max_s = {self.loop_restart_backoff_max_s:g}: must be at "
                f"least loop_restart_backoff_s = {self.loop_restart_backoff_s:g}")
        return self

    @property
    def socket_path(self) -> Path:
        return self.loop_socket or self.data_dir / "loop.sock"

    @property
    def trials_dir(self) -> Path:
        return self.data_dir / "trials"

    @property
    def protocols_dir(self) -> Path:
        return self.data_dir / "protocols"

    @property
    def registry_path(self) -> Path:
        return self.data_dir / "registry.sqlite"

    @property
    def token_path(self) -> Path:
        return self.data_dir / "api_token"
