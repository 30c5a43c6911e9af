"""How one host's processes reach the bus: Zenoh settings from a deployment (layer 6).

:class:`HostLinks` turns a deployment's ``[zenoh]``, ``[hub]``, ``[security]`` and
``[security.tls]`` into the settings of this host's router and of its other
processes (and of the supervisor and local commands, clients like them). With a
hub, the hub host's router listens on the hub's endpoint and every other host's
router joins it; each child is a client of its own host's router only. Without
one, a child gets the deployment's ``[zenoh]`` as written.

Nothing here starts a process; :meth:`HostLinks.router_settings` writes the
router's users file (with ``[security]``) and picks free ports where the
deployment leaves them open.
"""

from __future__ import annotations

import os
import socket
from pathlib import Path
from typing import Any

from damn.deploy import security
from damn.deploy.spec import DEFAULT_CONNECT_RETRY_S, Deployment
from damn.settings import AuthSettings, ZenohSettings

ROUTER_WAIT_S = 30.0
"""How long a host's processes (and ``damn up``) wait for the host's router to come up."""


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port on ``host`` that nothing listens on right now."""
    with socket.socket() as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


class HostLinks:
    """The Zenoh settings of host ``host``'s router and processes.

    The shared secret and this host's TLS files are read at construction, so a bad
    file stops ``damn up`` before anything starts. The endpoints (``hub_endpoint``,
    ``router_endpoint``) are None until :meth:`router_settings` chose them.
    """

    def __init__(
        self,
        dep: Deployment,
        host: str,
        *,
        hub_port: int | None = None,
        root: Path | None = None,
    ) -> None:
        self.dep = dep
        self.host = host
        self.root = root  # where the deployment's entries resolve (the access rules need them)
        self.hub_port = hub_port  # the hub's port when the deployment leaves it 0 or unset
        self.hub_endpoint: str | None = None
        self.router_endpoint: str | None = None  # this host's router (with a hub)
        sec = dep.security
        self.secret = (
            security.read_secret(sec.secret_file)
            if sec is not None and sec.secret_file is not None
            else None
        )
        self.tls = security.tls_settings(dep, host)
        self.scheme = "tls" if self.tls is not None else "tcp"

    def _hub(self) -> tuple[str, int] | None:
        if self.dep.hub is None:
            return None
        address = self.dep.hosts[self.dep.hub.host].address
        port = self.dep.hub.port or self.hub_port or 0
        return address, port

    def _link_settings(self, **update: Any) -> ZenohSettings:
        """The deployment's ``[zenoh]`` with the lease and reconnect period filled in."""
        base = self.dep.zenoh.model_dump()
        base["lease_s"] = self.dep.lease_s
        if base["connect_retry_s"] is None:
            base["connect_retry_s"] = DEFAULT_CONNECT_RETRY_S
        if self.tls is not None:
            base["tls"] = self.tls
        base.update(update)
        return ZenohSettings.model_validate(base)

    def auth_for(self, user: str) -> AuthSettings | None:
        """With ``[security]``: ``user``'s credentials (its password from the secret)."""
        if self.secret is None:
            return None
        return AuthSettings(user=user, password=security.password(self.secret, user))

    def child_settings(self, user: str | None = None) -> ZenohSettings:
        """The Zenoh settings every child of this host gets (in ``DAMN_ZENOH``); with
        ``[security]``, authenticated as ``user`` (default: this host's supervisor).

        With a hub, a child is a client of its own host's router only, so its traffic
        to the host's other processes never shares a link with another host (a link
        to an unreachable host stalls the receive threads of the process holding it,
        docs/reliability.md). Without one, the deployment's ``[zenoh]`` as written.
        """
        if self.router_endpoint is not None:
            return self._link_settings(
                mode="client",
                connect=[self.router_endpoint],
                listen=[],
                multicast_scouting=False,
                auth=self.auth_for(user or security.supervisor_user(self.host)),
                # started while the router comes up (or restarts): wait for it
                connect_timeout_s=ROUTER_WAIT_S,
            )
        base = self.dep.zenoh.model_dump()
        if not base["listen"]:
            base["listen"] = [f"tcp/{self.dep.hosts[self.host].address}:0"]
        return ZenohSettings.model_validate(base)

    def router_settings(self, run_dir: Path) -> ZenohSettings | None:
        """The settings of this host's router (None without a hub); sets the endpoints.

        With ``[security]`` the router's users dictionary is written (0600) to
        ``run_dir``.
        """
        hub = self._hub()
        if hub is None:
            return None
        hub_address, hub_port = hub
        host = self.dep.hosts[self.host]
        extra_connect = list(self.dep.zenoh.connect)
        if self.dep.hub is not None and self.dep.hub.host == self.host:
            if hub_port == 0:
                hub_port = free_port(hub_address)
            self.hub_endpoint = f"{self.scheme}/{hub_address}:{hub_port}"
            self.router_endpoint = self.hub_endpoint
            connect = extra_connect
        else:
            if hub_port == 0:
                raise ValueError("hub.port must be set when the hub runs on another host")
            self.hub_endpoint = f"{self.scheme}/{hub_address}:{hub_port}"
            port = host.router_port or free_port(host.address)
            self.router_endpoint = f"{self.scheme}/{host.address}:{port}"
            connect = [self.hub_endpoint, *extra_connect]  # this host's router joins the hub
        update: dict[str, Any] = {}
        if self.secret is not None:
            # Its users' dictionary (0600, in the run folder), its own credentials for the
            # other routers, and the access-control rules generated from the deployment.
            me = security.router_user(self.host)
            run_dir.mkdir(parents=True, exist_ok=True)
            path = run_dir / f"{self.dep.namespace}.router@{self.host}.users"
            path.unlink(missing_ok=True)
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
            with os.fdopen(fd, "w") as f:
                f.write(security.dictionary(self.dep, self.host, self.secret))
            update["auth"] = AuthSettings(
                user=me, password=security.password(self.secret, me), dictionary_file=path
            )
            pubs = security.publishers(self.dep, self.root)
            update["extra"] = {
                **self.dep.zenoh.extra,
                "access_control": security.access_control(self.dep, self.host, pubs),
            }
        return self._link_settings(
            mode="router",
            listen=[self.router_endpoint],
            connect=connect,
            multicast_scouting=False,
            **update,
        )

    def router_address(self) -> tuple[str, int]:
        """The address and port this host's router listens on (after :meth:`router_settings`)."""
        assert self.router_endpoint is not None
        address, _, port = self.router_endpoint.split("/", 1)[1].rpartition(":")
        return address.strip("[]"), int(port)
