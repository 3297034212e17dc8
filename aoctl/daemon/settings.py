"""config.toml [daemon]: endpoints, state directory, limits, control, CURVE security, the web view and bridges."""

from __future__ import annotations

import os

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from aoctl.core.config_file import config_document
from aoctl.core.errors import InputError, describe_validation_error


class CurveSettings(BaseModel):
    """CURVE encryption with an allow-list of client public keys (zmq.auth); keys from `aoctl keys generate`."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    enabled: bool = Field(False, description="CURVE encryption and client authentication")
    server_secret_key: str | None = Field(None, description="the daemon's NAME.key_secret file")
    authorized_clients: str | None = Field(None, description="folder of client NAME.key public-key files")


class WebSettings(BaseModel):
    """The live web view (`aoctl serve` with the `web` extra): an HTTP page fed by the daemon's own protocol."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    enabled: bool = Field(False, description="serve the web view beside the daemon (pip install 'aoctl[web]')")
    host: str = Field("127.0.0.1", description="address the page is served on")
    port: int = Field(8080, ge=0, le=65535, description="its port (0: any free one, logged)")
    refresh_hz: float = Field(
        1.0, gt=0, le=20, description="how often the page's data is read from the daemon (each read costs the loop)"
    )
    behind_proxy: bool = Field(
        False,
        description="allow a host beyond loopback: only behind a reverse proxy that authenticates (the page "
        "can move the mirror and has no login of its own)",
    )


class EpicsSettings(BaseModel):
    """`aoctl bridge epics`: a Channel Access IOC in front of the daemon (pip install 'aoctl[epics]')."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    prefix: str = Field("AO:", min_length=1, max_length=32, description="PV name prefix")
    interfaces: list[str] = Field(
        ["127.0.0.1"],
        min_length=1,
        description="addresses the IOC serves on; beyond loopback, every client on that network can move the "
        "mirror through the command PVs (Channel Access has no login): name the interface deliberately",
    )


class TangoSettings(BaseModel):
    """`aoctl bridge tango`: a Tango device server in front of the daemon (pip install 'aoctl[tango]')."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    device: str = Field(
        "aoctl/ao/1", pattern=r"^[^/\s]+/[^/\s]+/[^/\s]+$", description="the device name, domain/family/member"
    )
    allow_writes: bool = Field(
        False,
        description="accept the commands and writes that move the mirror (Tango has no authentication of its own: "
        "leave off unless the facility's Tango access control guards the device); MirrorSafe is always allowed",
    )


class DaemonSettings(BaseModel):
    """`aoctl serve` and the clients that talk to it."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    command_endpoint: str = Field("tcp://127.0.0.1:5555", description="ROUTER socket for JSON commands")
    telemetry_endpoint: str = Field("tcp://127.0.0.1:5556", description="PUB socket for telemetry")
    frame_endpoint: str = Field(
        "tcp://127.0.0.1:5557", description="PUB socket for camera frames (their own: they cannot crowd out telemetry)"
    )
    state_dir: str = Field("~/.local/state/aoctl", description="reference, matrices and history (atomic writes)")
    telemetry_rate_hz: float = Field(10.0, gt=0, le=1000, description="loop statistics published at this rate")
    max_message_bytes: int = Field(65536, ge=1024, le=16 * 2**20, description="larger requests are refused")
    control_lease_s: float = Field(
        600.0, gt=0, description="control held by a client lapses after this long without a request from it"
    )
    history_limit: int = Field(1000, ge=1, description="reference changes and calibration runs kept in the state")
    insecure_remote: bool = Field(
        False, description="allow binding beyond loopback without CURVE (only on an isolated network)"
    )
    curve: CurveSettings = CurveSettings()
    web: WebSettings = WebSettings()
    epics: EpicsSettings = EpicsSettings()
    tango: TangoSettings = TangoSettings()
    client_secret_key: str | None = Field(None, description="clients: this client's NAME.key_secret (CURVE)")
    server_public_key: str | None = Field(None, description="clients: the daemon's NAME.key (CURVE)")


class ClientSettings(BaseModel):
    """What a thin client verb needs of config.toml: its [daemon] section (the rest is not read)."""

    model_config = ConfigDict(frozen=True)

    daemon: DaemonSettings = DaemonSettings()


def load_client_config(path: str | os.PathLike | None = None) -> ClientSettings:
    """The [daemon] section of `path` (or $AOCTL_CONFIG, or the defaults), without importing the devices."""
    p, raw = config_document(path)
    try:
        return ClientSettings(daemon=DaemonSettings.model_validate(raw.get("daemon", {})))
    except ValidationError as e:
        raise InputError(f"{p}: daemon.{describe_validation_error(e)}") from None
