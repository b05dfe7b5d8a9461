"""Dashboard settings (pydantic-settings): defaults that run, overridable by environment
variables ``SWARM_DASHBOARD_<FIELD>`` (e.g. ``SWARM_DASHBOARD_TOKEN``) and by the command
line (:mod:`dashboard.__main__`)."""

from __future__ import annotations

import secrets
from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from protocol.errors import ProtocolError
from protocol.keys import validate_id
from protocol.session import ZenohConfig

__all__ = ["DashboardSettings", "resolve_token"]


class DashboardSettings(BaseSettings):
    """Everything `swarm dashboard` needs.

    :ivar host: interface to serve on (loopback by default: the control API steers drones).
    :ivar port: HTTP port.
    :ivar token: bearer token of the control endpoints; ``None``: one is generated at start
        and printed.
    :ivar zenoh_mode: ``client`` (of the swarm's router) or ``peer``.
    :ivar zenoh_connect: router endpoint(s), comma-separated.
    :ivar zenoh_listen: endpoints to listen on (peer mode), comma-separated.
    :ivar swarm_id: the swarm to watch (keys ``swarm/<swarm_id>/...``).
    :ivar scenario_dir: folder whose ``*.toml`` scenario files `/api/scenarios` lists.
    :ivar report_dir: folder whose ``*.json`` run reports `/api/reports` lists.
    :ivar snapshot_hz: WebSocket snapshot rate [Hz].
    :ivar stale_after_s: a plan not renewed for this long is stale [s].
    :ivar forget_after_s: an agent neither alive nor heard from this long is dropped [s].
    """

    model_config = SettingsConfigDict(env_prefix="SWARM_DASHBOARD_", extra="ignore")

    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535)
    token: SecretStr | None = None
    zenoh_mode: Literal["client", "peer"] = "client"
    zenoh_connect: str = "tcp/127.0.0.1:7447"
    zenoh_listen: str | None = None
    swarm_id: str = "default"
    scenario_dir: Path | None = None
    report_dir: Path | None = None
    snapshot_hz: float = Field(10.0, gt=0.0, le=60.0)
    stale_after_s: float = Field(0.5, gt=0.0)
    forget_after_s: float = Field(30.0, gt=0.0)

    @field_validator("swarm_id")
    @classmethod
    def _valid_swarm_id(cls, v: str) -> str:
        try:
            return validate_id(v, "swarm id")
        except ProtocolError as exc:
            raise ValueError(str(exc)) from None

    @field_validator("token")
    @classmethod
    def _token_not_blank(cls, v: SecretStr | None) -> SecretStr | None:
        if v is not None and not v.get_secret_value().strip():
            return None
        return v

    def zenoh(self) -> ZenohConfig:
        """The Zenoh session configuration (raises ConfigError on a bad endpoint)."""
        return ZenohConfig.from_cli(self.zenoh_mode, self.zenoh_listen, self.zenoh_connect)


def resolve_token(settings: DashboardSettings) -> tuple[str, bool]:
    """The configured token, or a fresh random one; second item True if generated."""
    if settings.token is not None:
        return settings.token.get_secret_value(), False
    return secrets.token_urlsafe(18), True
