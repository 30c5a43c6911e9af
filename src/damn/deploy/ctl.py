"""The supervisor's control queryable and its client (layer 6).

A host's supervisor answers queries on ``damn/<ns>/agent/<host>/ctl``: one JSON
request (:data:`damn.control.SupervisorRequest`, tagged by ``op``: ``ps``,
``time``, ``stop``, ``start``, ``swap``, ``logs``, ``down``), one JSON reply
(tagged by ``reply``, with ``ok``). ``damn ps``, ``damn stop``, ``damn swap`` and
friends are clients of it (:func:`control`), ``damn top`` and ``damn doctor`` too.
A request that cannot be carried out (malformed, an unknown process, a failing
handler) gets :class:`~damn.control.Refused` and changes nothing.
"""

from __future__ import annotations

import asyncio
import json
import time
from collections.abc import Awaitable, Mapping
from typing import Any, Protocol

from damn.control import (
    SUPERVISOR,
    Clock,
    ControlError,
    Dispatch,
    Down,
    Logs,
    LogTail,
    ProcessTable,
    Ps,
    PsRow,
    Refused,
    Reply,
    Request,
    Start,
    Started,
    Stop,
    Stopped,
    Stopping,
    SupervisorRequest,
    Swap,
    Time,
    encode,
)
from damn.deploy.processes import Child, tail
from damn.deploy.swap import Swapper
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
    def ps_rows(self) -> list[PsRow]: ...
    def add_child(self, name: str) -> Child: ...
    async def start_child(self, name: str) -> Child: ...
    async def stop_child(self, name: str) -> int | None: ...
    @property
    def swapper(self) -> Swapper: ...
    def request_stop(self) -> None: ...


class ControlServer:
    """Answers one host's control queries (:meth:`answer` is the queryable's handler):
    one handler per request type of :data:`damn.control.SupervisorRequest`."""

    def __init__(self, sup: Controlled) -> None:
        self.sup = sup
        self.dispatch: Dispatch[SupervisorRequest, Awaitable[Reply]] = Dispatch(
            SUPERVISOR,
            {
                Ps: self.ps,
                Time: self.time,
                Stop: self.stop,
                Start: self.start,
                Swap: self.swap,
                Logs: self.logs,
                Down: self.down,
            },
        )

    async def answer(self, _key: str, payload: bytes) -> bytes:
        """The reply to one request; a request that cannot be carried out gets
        :class:`~damn.control.Refused` and changes nothing."""
        try:
            reply = await self.dispatch(payload)
        except ControlError as e:
            reply = Refused(error=str(e))
        except KeyError as e:
            reply = Refused(error=f"unknown process {e}")
        except Exception as e:  # a bad request must never take the supervisor down
            reply = Refused(error=f"{type(e).__name__}: {e}")
        return encode(reply)

    async def ps(self, _req: Ps) -> Reply:
        return ProcessTable(rows=self.sup.ps_rows())

    async def time(self, _req: Time) -> Reply:  # `damn doctor`: this host's clock
        return Clock(host=self.sup.host, time_ns=time.time_ns())

    async def stop(self, req: Stop) -> Reply:
        return Stopped(exit_code=await self.sup.stop_child(req.name))

    async def start(self, req: Start) -> Reply:
        if req.name not in self.sup.children:
            self.sup.add_child(req.name)
        child = await self.sup.start_child(req.name)
        return Started(pid=child.pid)

    async def swap(self, req: Swap) -> Reply:
        return await self.sup.swapper.swap(req)

    async def logs(self, req: Logs) -> Reply:
        child = self.sup.children[req.name]
        return LogTail(path=str(child.log_path), text=tail(child.log_path, req.lines))

    async def down(self, _req: Down) -> Reply:
        asyncio.get_running_loop().call_soon(self.sup.request_stop)
        return Stopping()


async def control(
    settings: ZenohSettings,
    ns: str,
    host: str,
    request: Mapping[str, Any] | Request,
    timeout: float = 30.0,
) -> dict[str, Any]:
    """Send one control request (a :class:`~damn.control.Request`, or its JSON object)
    to the supervisor of ``host``; its reply as a JSON object. Raise if nobody answers."""
    payload = encode(request) if isinstance(request, Request) else json.dumps(request).encode()
    transport = open_zenoh(settings)
    try:
        key = ctl_key(Topics(ns), host)
        replies: list[tuple[str, bytes]] = []
        for _ in range(10):
            replies = await transport.query(key, payload, timeout=timeout)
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
