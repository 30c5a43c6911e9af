"""The supervisor's control queryable and its client (layer 6).

A host's supervisor answers queries on ``damn/<ns>/agent/<host>/ctl`` with JSON
(``{"op": "ps" | "time" | "stop" | "start" | "swap" | "logs" | "down", ...}``);
``damn ps``, ``damn stop``, ``damn swap`` and friends are clients of it
(:func:`control`), ``damn top`` and ``damn doctor`` too. A request that cannot be
carried out gets ``{"ok": false, "error": ...}`` and changes nothing.
"""

from __future__ import annotations

import asyncio
import json
import time
from typing import Any, Protocol

from damn.deploy.processes import Child, tail
from damn.settings import ZenohSettings
from damn.topics import Topics
from damn.transport import open_zenoh


def ctl_key(topics: Topics, host: str) -> str:
    """The key of host ``host``'s supervisor's control queryable."""
    return f"{topics.prefix}/agent/{host}/ctl"


class Controlled(Protocol):
    """What the control server drives: a host's supervisor."""

    @property
    def host(self) -> str: ...
    @property
    def children(self) -> dict[str, Child]: ...
    def ps(self) -> list[dict[str, Any]]: ...
    def add_child(self, name: str) -> Child: ...
    async def start_child(self, name: str) -> Child: ...
    async def stop_child(self, name: str) -> int | None: ...
    async def swap(
        self,
        name: str,
        entry: str | None,
        params: dict[str, Any] | None,
        timeout: float = 20.0,
        *,
        replace_params: bool = False,
    ) -> dict[str, Any]: ...
    def request_stop(self) -> None: ...


class ControlServer:
    """Answers one host's control queries (:meth:`answer` is the queryable's handler)."""

    def __init__(self, sup: Controlled) -> None:
        self.sup = sup

    async def answer(self, _key: str, payload: bytes) -> bytes:
        sup = self.sup
        try:
            req = json.loads(payload or b"{}")
            op = req.get("op", "ps")
            if op == "ps":
                out: Any = {"ok": True, "rows": sup.ps()}
            elif op == "time":  # `damn doctor`: this host's clock
                out = {"ok": True, "host": sup.host, "time_ns": time.time_ns()}
            elif op == "stop":
                code = await sup.stop_child(req["name"])
                out = {"ok": True, "exit_code": code}
            elif op == "start":
                name = req["name"]
                if name not in sup.children:
                    sup.add_child(name)
                child = await sup.start_child(name)
                out = {"ok": True, "pid": child.pid}
            elif op == "swap":
                out = await sup.swap(
                    req["name"],
                    req.get("entry"),
                    req.get("params"),
                    float(req.get("timeout", 20.0)),
                    replace_params=bool(req.get("replace_params", False)),
                )
            elif op == "logs":
                child = sup.children[req["name"]]
                out = {
                    "ok": True,
                    "path": str(child.log_path),
                    "text": tail(child.log_path, int(req.get("lines", 100))),
                }
            elif op == "down":
                asyncio.get_running_loop().call_soon(sup.request_stop)
                out = {"ok": True}
            else:
                out = {"ok": False, "error": f"unknown op {op!r}"}
        except KeyError as e:
            out = {"ok": False, "error": f"unknown process {e}"}
        except Exception as e:  # a bad request must never take the supervisor down
            out = {"ok": False, "error": f"{type(e).__name__}: {e}"}
        return json.dumps(out).encode()


async def control(
    settings: ZenohSettings, ns: str, host: str, request: dict[str, Any], timeout: float = 30.0
) -> dict[str, Any]:
    """Send one control request to the supervisor of ``host``; raise if nobody answers."""
    transport = open_zenoh(settings)
    try:
        key = ctl_key(Topics(ns), host)
        replies: list[tuple[str, bytes]] = []
        for _ in range(10):
            replies = await transport.query(key, json.dumps(request).encode(), timeout=timeout)
            if replies:
                break
            await asyncio.sleep(0.2)
    finally:
        transport.close()
    if not replies:
        raise LookupError(f"no supervisor answers on {key} (is `damn up` running?)")
    result: dict[str, Any] = json.loads(replies[0][1])
    return result


def format_ps(rows: list[dict[str, Any]]) -> str:
    """The status table of ``damn ps`` and ``damn up``, one process a line."""
    w = max([4, *(len(str(r["name"])) for r in rows)])
    g = max([5, *(len(str(r.get("group") or "-")) for r in rows)])
    lines = [
        f"{'NAME':<{w}} {'ROLE':<9} {'HOST':<10} {'PID':>7} {'GROUP':<{g}} {'STATE':<10} "
        f"{'UPTIME':>7} {'RESTARTS':>8} {'VOTE AGE':>8} HEALTH"
    ]
    for r in rows:
        up_s = f"{r['uptime_s']:.0f}s" if r["uptime_s"] is not None else "-"
        age = f"{r['last_vote_age_s']:.2f}s" if r["last_vote_age_s"] is not None else "-"
        lines.append(
            f"{r['name']:<{w}} {r['role']:<9} {r['host']:<10} {r['pid'] or '-':>7} "
            f"{r.get('group') or '-':<{g}} {r['state']:<10} {up_s:>7} {r['restarts']:>8} "
            f"{age:>8} {r.get('health', '-')}"
        )
    return "\n".join(lines)
