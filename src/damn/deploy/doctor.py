"""`damn doctor FILE`: settings that contradict each other, and what the hosts say (layer 6).

Offline, from the deployment alone (every process built with its parameters, as
``damn check`` does): votes whose time-to-live is shorter than their sender's
period (they go stale between two votes), bridges whose deadline is shorter than
two cycles of the arbiter that feeds them (one late cycle stops the vehicle), and a
Zenoh lease longer than a bridge's deadline (a frozen host is noticed only after the
lease). Live, for every host of the deployment: whether its supervisor answers, and
the offset of its clock from this machine's, against the arbiters' future tolerance
(votes from a host ahead by more are refused as ``future``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from damn.node import Node, make_node
from damn.settings import ZenohSettings

from .spec import Deployment, project_root

Level = Literal["ok", "warn", "fail"]


@dataclass(frozen=True)
class Finding:
    """One line of the doctor's report."""

    level: Level
    text: str


def build(dep: Deployment, path: Path) -> dict[str, Node]:
    """Every enabled process of ``dep`` (file ``path``) built with its parameters."""
    base = project_root(path)
    return {
        spec.name: make_node(spec.entry, spec.name, {"ns": dep.namespace, **spec.params}, base)
        for spec in dep.process
        if spec.enabled
    }


def offline(dep: Deployment, nodes: dict[str, Node]) -> list[Finding]:
    """Contradictions a deployment holds by itself (``nodes``: :func:`build`)."""
    from damn.arbiters import ArbiterNode
    from damn.behavior import Behavior
    from damn.gate import GatedBridge

    out: list[Finding] = []
    for name, n in nodes.items():
        if isinstance(n, Behavior) and n.ttl_s <= 1.0 / n.rate_hz:
            out.append(
                Finding(
                    "warn",
                    f"{name}: ttl_s {n.ttl_s:g} s is not longer than its period "
                    f"{1.0 / n.rate_hz:g} s: its votes go stale before the next one",
                )
            )
    arbiters = {name: n for name, n in nodes.items() if isinstance(n, ArbiterNode)}
    for name, n in nodes.items():
        if not isinstance(n, GatedBridge):
            continue
        feeders = [
            (a, arb)
            for a, arb in arbiters.items()
            if any(p.key == n.command_key() for p in arb.wiring().publishes)
        ]
        for a, arb in feeders:
            if n.deadline_s < 2.0 / arb.rate_hz:
                out.append(
                    Finding(
                        "warn",
                        f"{name}: deadline_s {n.deadline_s:g} s is shorter than two cycles of "
                        f"{a} ({2.0 / arb.rate_hz:g} s at {arb.rate_hz:g} Hz): one late cycle "
                        "stops the vehicle",
                    )
                )
        lease = dep.zenoh.lease_s
        if lease is not None and lease > n.deadline_s:
            out.append(
                Finding(
                    "warn",
                    f"{name}: the Zenoh lease ({lease:g} s) is longer than its deadline "
                    f"({n.deadline_s:g} s): a frozen host is noticed only after the lease",
                )
            )
    if not out:
        out.append(Finding("ok", "no contradicting settings"))
    if dep.security is not None and dep.security.tls is not None:
        try:
            from damn.deploy.certs import check_certs
        except ModuleNotFoundError as e:
            out.append(
                Finding(
                    "warn",
                    f"certificates not checked ({e.name} missing): pip install 'damn[certs]'",
                )
            )
        else:
            out += [Finding(level, text) for level, text in check_certs(dep)]  # type: ignore[arg-type]
    return out


def future_tolerance(nodes: dict[str, Node]) -> float:
    """The smallest ``future_tolerance_s`` of the arbiters among ``nodes`` (s)."""
    from damn.arbiters import ArbiterNode

    tolerances = [
        s.rules.future_tolerance_s
        for n in nodes.values()
        if isinstance(n, ArbiterNode)
        for s in n.stores
    ]
    return min(tolerances, default=0.1)


async def live(
    dep: Deployment, settings: ZenohSettings, tolerance_s: float, timeout: float = 2.0
) -> list[Finding]:
    """Ask every host's supervisor for its clock (the fastest of a few round trips):
    the offset from this machine's clock."""
    import asyncio
    import json

    from damn.deploy.supervisor import ctl_key
    from damn.topics import Topics
    from damn.transport import open_zenoh

    out: list[Finding] = []
    transport = open_zenoh(settings)
    try:
        await asyncio.sleep(0.3)  # let routes come up
        for host in sorted(dep.hosts):
            key = ctl_key(Topics(dep.namespace), host)
            best: tuple[int, int, int] | None = None  # (round trip, t0, remote) in ns
            for _ in range(5):
                t0 = time.time_ns()
                replies = await transport.query(key, b'{"op": "time"}', timeout=timeout)
                t1 = time.time_ns()
                if not replies:
                    continue
                remote = int(json.loads(replies[0][1]).get("time_ns", 0))
                if best is None or t1 - t0 < best[0]:
                    best = (t1 - t0, t0, remote)
            if best is None or not best[2]:
                out.append(Finding("warn", f"host {host}: no supervisor answers on {key}"))
                continue
            rtt, t0, remote = best
            offset = (remote - (t0 + rtt // 2)) / 1e9
            level: Level = "fail" if abs(offset) > tolerance_s else "ok"
            why = ""
            if offset > tolerance_s:
                why = f": its votes are refused as future (tolerance {tolerance_s:g} s)"
            elif offset < -tolerance_s:
                why = f": its clock is behind by more than the tolerance ({tolerance_s:g} s)"
            out.append(
                Finding(
                    level,
                    f"host {host}: supervisor answers, clock offset {offset:+.3f} s "
                    f"(round trip {rtt / 1e6:.0f} ms){why}",
                )
            )
    finally:
        transport.close()
    return out
