"""Zenoh connection settings, from one place (pydantic; layer 3 configuration).

Peer mode by default: on one laptop, processes find each other with no router.
For tests and field deployments give explicit endpoints and turn multicast
scouting off. The same model is embedded in deployment files (``[zenoh]``),
read from the ``DAMN_ZENOH`` environment variable (JSON) by child processes,
and built from CLI flags.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

ENV_VAR = "DAMN_ZENOH"
REAL_TIME_QUEUE = 16  # batches in each link's REAL_TIME queue (Zenoh's default: 2)
_ENDPOINT = re.compile(r"^(tcp|udp|tls|ws|quic|unixsock-stream)/(.+)$")


class TlsSettings(BaseModel):
    """TLS files (PEM). ``enable_mtls`` also requires the peer's certificate."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    root_ca_certificate: Path
    listen_certificate: Path | None = None
    listen_private_key: Path | None = None
    connect_certificate: Path | None = None
    connect_private_key: Path | None = None
    enable_mtls: bool = False
    verify_name_on_connect: bool = True


class AuthSettings(BaseModel):
    """User/password authentication (``dictionary_file`` lists ``user:password`` lines)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    user: str | None = None
    password: str | None = None
    dictionary_file: Path | None = None


class ZenohSettings(BaseModel):
    """How a process joins the Zenoh network."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    mode: Literal["peer", "client", "router"] = "peer"
    connect: list[str] = Field(default_factory=list)
    listen: list[str] = Field(default_factory=list)
    multicast_scouting: bool = True
    gossip_scouting: bool = True
    lease_s: float | None = Field(default=None, gt=0)
    connect_retry_s: float | None = Field(default=None, gt=0)  # a fixed reconnect period
    # How long opening a session waits for its connect endpoints (None: Zenoh's default,
    # a client fails at once): a host's processes start while its router comes up.
    connect_timeout_s: float | None = Field(default=None, gt=0)
    timestamping: bool = False
    tls: TlsSettings | None = None
    auth: AuthSettings | None = None
    # Raw Zenoh configuration items ({json5 path: value}) set after the others; damn up
    # puts a router's generated ``access_control`` block here (damn.deploy.security).
    extra: dict[str, Any] = Field(default_factory=dict)

    @field_validator("connect", "listen")
    @classmethod
    def _endpoints(cls, value: list[str]) -> list[str]:
        for ep in value:
            if not _ENDPOINT.match(ep):
                raise ValueError(
                    f"endpoint {ep!r} must look like tcp/127.0.0.1:7447 "
                    "(protocols: tcp, udp, tls, ws, quic, unixsock-stream)"
                )
        return value

    @model_validator(mode="after")
    def _client_needs_connect(self) -> ZenohSettings:
        if self.mode == "client" and not self.connect:
            raise ValueError("mode 'client' needs at least one 'connect' endpoint")
        return self

    def json5_items(self) -> dict[str, Any]:
        """The Zenoh configuration keys this model sets, as ``{path: value}``."""
        items: dict[str, Any] = {
            "mode": self.mode,
            "scouting/multicast/enabled": self.multicast_scouting,
            "scouting/gossip/enabled": self.gossip_scouting,
            "connect/endpoints": self.connect,
            "listen/endpoints": self.listen,
            # Commands are express (one message a batch) with REAL_TIME priority: a
            # router forwarding a cycle's three commands to a subscriber of all of them
            # dropped one in four (under load) with Zenoh's queue of 2 batches.
            "transport/link/tx/queue/size/real_time": REAL_TIME_QUEUE,
            # Zenoh 1.10 copies each message over 3 KB (an ArbiterReport) into a 16 MiB
            # shared-memory pool of the sender, which every local receiver maps too: 32 MB
            # resident in each damn process (docs/performance.md, Start-up). Off; `extra`
            # turns it back on.
            "transport/shared_memory/transport_optimization/enabled": False,
        }
        if self.lease_s is not None:
            items["transport/link/tx/lease"] = int(self.lease_s * 1000)
            items["transport/link/tx/keep_alive"] = 4
            # An attempt to open a link gives up after the lease too (Zenoh: 10 s): after a
            # cut that dropped frames silently, the pending attempt otherwise held the
            # reconnection for up to 10 s past the heal (tests/test_field.py).
            items["transport/unicast/open_timeout"] = max(1000, int(self.lease_s * 1000))
        if self.connect_retry_s is not None:
            ms = max(1, int(self.connect_retry_s * 1000))
            items["connect/retry"] = {
                "period_init_ms": ms,
                "period_max_ms": ms,
                "period_increase_factor": 1.0,
            }
        if self.connect_timeout_s is not None:
            items["connect/timeout_ms"] = int(self.connect_timeout_s * 1000)
        if self.timestamping:
            items["timestamping/enabled"] = True
        if self.tls is not None:
            tls: dict[str, Any] = {"root_ca_certificate": str(self.tls.root_ca_certificate)}
            for name in (
                "listen_certificate",
                "listen_private_key",
                "connect_certificate",
                "connect_private_key",
            ):
                v = getattr(self.tls, name)
                if v is not None:
                    tls[name] = str(v)
            tls["enable_mtls"] = self.tls.enable_mtls
            tls["verify_name_on_connect"] = self.tls.verify_name_on_connect
            items["transport/link/tls"] = tls
        if self.auth is not None:
            up: dict[str, Any] = {}
            if self.auth.user is not None:
                up["user"] = self.auth.user
            if self.auth.password is not None:
                up["password"] = self.auth.password
            if self.auth.dictionary_file is not None:
                up["dictionary_file"] = str(self.auth.dictionary_file)
            items["transport/auth/usrpwd"] = up
        items.update(self.extra)
        return items

    def to_env(self) -> str:
        """JSON for the ``DAMN_ZENOH`` environment variable of a child process."""
        return self.model_dump_json(exclude_defaults=True)

    @classmethod
    def from_env(cls, environ: dict[str, str] | None = None) -> ZenohSettings:
        """Read ``DAMN_ZENOH`` (JSON), or the defaults when unset."""
        raw = (environ if environ is not None else os.environ).get(ENV_VAR)
        if not raw:
            return cls()
        return cls.model_validate(json.loads(raw))

    @classmethod
    def loopback(cls, port: int, *, hub: bool = False) -> ZenohSettings:
        """Loopback-only settings for tests and the demo: no multicast scouting.

        The hub (``hub=True``) is a router listening on ``127.0.0.1:port``; every
        other process is a peer that connects to it and listens on a free
        loopback port, so peers can also reach each other directly.
        """
        ep = f"tcp/127.0.0.1:{port}"
        if hub:
            return cls(mode="router", multicast_scouting=False, listen=[ep])
        return cls(multicast_scouting=False, connect=[ep], listen=["tcp/127.0.0.1:0"])
