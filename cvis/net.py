"""Zenoh session configuration: one function from settings to a ``zenoh.Config``.

Multicast scouting is off unless asked for: sessions find each other only through explicit endpoints
(``tcp/127.0.0.1:7447`` by default), so nothing leaves the configured network.
"""

from __future__ import annotations

import json
import logging
import re
import threading
import time
from pathlib import Path
from typing import Literal

import zenoh
from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator

log = logging.getLogger(__name__)

DEFAULT_ROUTER_ENDPOINT = "tcp/127.0.0.1:7447"

_ENDPOINT = re.compile(r"^(tcp|udp|tls|quic|ws|unixsock-stream)/\S+$")
_HOST_PORT_PROTOS = frozenset({"tcp", "udp", "tls", "quic", "ws"})
_PORT = re.compile(r"^.+:(\d{1,5})$")


class ZenohSettings(BaseModel):
    """How a process joins the Zenoh network."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    mode: Literal["peer", "client", "router"] = "client"
    connect: list[str] = Field(default_factory=lambda: [DEFAULT_ROUTER_ENDPOINT])
    listen: list[str] = Field(default_factory=list)
    config_file: Path | None = Field(default=None, description="optional JSON5 zenoh config, applied first")
    multicast_scouting: bool = False
    reconnect_period_max_s: float = Field(
        default=1.0, gt=0.0, le=60.0,
        description="cap of zenoh's connect retry backoff: a client is back within this long after its router",
    )

    @field_validator("connect", "listen")
    @classmethod
    def _endpoints(cls, endpoints: list[str], info: ValidationInfo) -> list[str]:
        lowest = 0 if info.field_name == "listen" else 1  # listening on port 0: any free port
        for e in endpoints:
            if not _ENDPOINT.match(e):
                raise ValueError(f"endpoint {e!r} is not of the form <proto>/<address>, e.g. tcp/127.0.0.1:7447")
            proto, _, address = e.partition("/")
            if proto in _HOST_PORT_PROTOS:  # host:port, the port a number: a typo is bad input, not a lost router
                port = _PORT.match(address.split("#", 1)[0].split("?", 1)[0])  # before metadata, config
                if port is None or not lowest <= int(port.group(1)) <= 65535:
                    raise ValueError(f"endpoint {e!r}: the address must end in :<port>, a port from {lowest} to "
                                     "65535")
        return endpoints


def zenoh_config(settings: ZenohSettings) -> zenoh.Config:
    """Build the ``zenoh.Config`` for ``settings`` (file first, then the explicit fields on top).

    Raises ``ValueError`` naming the file or field when the config cannot be built.
    """
    if settings.config_file is not None:
        try:
            conf = zenoh.Config.from_file(str(settings.config_file))
        except Exception as exc:  # zenoh raises its own ZError with a terse message
            raise ValueError(f"cannot load zenoh config {settings.config_file}: {exc}") from exc
    else:
        conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(settings.mode))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(settings.multicast_scouting))
    if settings.connect:
        conf.insert_json5("connect/endpoints", json.dumps(settings.connect))
    if settings.listen:
        conf.insert_json5("listen/endpoints", json.dumps(settings.listen))
    elif settings.mode == "peer" and settings.config_file is None:
        # zenoh's default for a peer is to listen on every interface (tcp/[::]:0) and tell the others by gossip,
        # who may then connect to it at a non-loopback address: a peer given no endpoint to listen on listens on none
        conf.insert_json5("listen/endpoints", json.dumps([]))
    # zenoh's default backoff grows to several seconds: after a router restart a client would stay away for up to
    # ~3 s (measured with zenoh 1.10); capped, it is back within the cap.
    period_ms = max(1, round(settings.reconnect_period_max_s * 1000))
    conf.insert_json5(
        "connect/retry",
        json.dumps({"period_init_ms": min(100, period_ms), "period_max_ms": period_ms, "period_increase_factor": 2}),
    )
    return conf


def client_settings(connect: list[str] | None = None, mode: Literal["peer", "client"] = "client") -> ZenohSettings:
    """Settings of a client (or peer) connecting to the given endpoints (the default router if none)."""
    return ZenohSettings(mode=mode, connect=connect or [DEFAULT_ROUTER_ENDPOINT])


def zenoh_error_reason(exc: BaseException) -> str:
    """The useful part of a ``zenoh.ZError``'s text: without the Rust source location zenoh appends (`` at ...``)."""
    return str(exc).split(" at /")[0].split(" at ")[0].replace("[", "").replace("]", "").strip()


def open_session_retrying(
    settings: ZenohSettings, stop: threading.Event, timeout_s: float, retry_s: float = 0.25
) -> zenoh.Session | None:
    """Open a session, retrying every ``retry_s`` while the router is unreachable (a daemon may start first).

    Returns None when ``stop`` is set meanwhile; raises ``ConnectionError`` naming the endpoints after ``timeout_s``.
    """
    conf = zenoh_config(settings)
    deadline = time.monotonic() + timeout_s
    attempts = 0
    while True:
        try:
            return zenoh.open(conf)
        except zenoh.ZError as exc:
            reason = zenoh_error_reason(exc)
            if time.monotonic() >= deadline:
                raise ConnectionError(
                    f"cannot join the zenoh network ({', '.join(settings.connect)}) within {timeout_s:g} s: {reason}"
                ) from None
            attempts += 1
            log.log(logging.WARNING if attempts == 1 else logging.DEBUG,
                    "zenoh: %s; retrying every %g s for up to %g s", reason, retry_s, timeout_s)
            if stop.wait(retry_s):
                return None
