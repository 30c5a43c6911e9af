"""The Zenoh router of one host of a deployment, as a supervised process (layer 6).

With a ``[hub]``, ``damn up`` runs one router per host (the hub host's is the hub,
which the other hosts' routers join) and makes every other process of the host,
the supervisor included, a client of it. Traffic between two processes of one host
then never shares a link with another host: a link to a host that became
unreachable blocks the receive threads of the process that holds it for up to 10 s
when Zenoh closes it (``docs/reliability.md``, ``tests/repro/zenoh_link_cut.py``),
and with this layout only this router holds such links.

The router is a process of its own, not part of the supervisor, so that when the
supervisor dies the bus of the host stays up while its other processes stop (a
bridge whose actuator is on the bus commands its stop through it): the router
lingers for :attr:`Router.linger_s` after the supervisor's death, then exits too.
Its Zenoh settings come in ``DAMN_ZENOH`` (mode ``router``), written by the
supervisor.
"""

from __future__ import annotations

from typing import ClassVar

from damn.deploy.spec import ROUTER_NAME
from damn.node import Node

NAME = ROUTER_NAME  # its process name in every deployment with a hub (reserved)
ENTRY = "damn.deploy.router:Router"


class Router(Node):
    """Routes the host's traffic; runs until stopped (or its supervisor is gone)."""

    role: ClassVar[str] = "router"
    linger_s: ClassVar[float] = 3.0  # after the supervisor's death: others stop first

    def supervisor_lost(self) -> None:
        self.log.error(
            "the supervisor died: routing %.1f s more while the other processes stop",
            self.linger_s,
        )
