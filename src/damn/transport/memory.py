"""An in-memory transport with Zenoh-like semantics, for unit tests (layer 3).

Several :class:`MemoryTransport` sessions share one :class:`MemoryNetwork`.
Like Zenoh: key expressions with ``*``/``**``, delivery never happens inside
``put`` (it is scheduled on the loop), payloads are copied ``bytes``, tokens
vanish when their session closes. It is *not* a substitute for Zenoh in
integration tests: the contract suite runs against both.
"""

from __future__ import annotations

import asyncio
import inspect
from dataclasses import dataclass, field

from damn.topics import keyexpr_matches
from damn.transport.base import (
    Closeable,
    Delivery,
    Inbox,
    Kind,
    LivelinessWatch,
    QueryHandler,
    Sample,
    TransportClosed,
    concrete,
)


@dataclass
class MemoryNetwork:
    """The shared medium: subscriptions, tokens and queryables of every session."""

    subs: list[_MemSub] = field(default_factory=list)
    tokens: dict[int, tuple[str, MemoryTransport]] = field(default_factory=dict)
    watchers: list[tuple[str, Inbox]] = field(default_factory=list)
    queryables: list[tuple[str, QueryHandler, MemoryTransport]] = field(default_factory=list)
    _next_token: int = 0
    _routes: dict[str, list[_MemSub]] = field(default_factory=dict)  # key -> matching subs

    def route(self, key: str) -> list[_MemSub]:
        """The subscriptions matching concrete ``key`` (cached until subscriptions change)."""
        subs = self._routes.get(key)
        if subs is None:
            subs = self._routes[key] = [s for s in self.subs if keyexpr_matches(s.keyexpr, key)]
        return subs

    def subs_changed(self) -> None:
        self._routes.clear()

    def _token_event(self, key: str, alive: bool) -> None:
        if not concrete(key):
            return
        for pattern, inbox in list(self.watchers):
            if keyexpr_matches(pattern, key):
                inbox._loop.call_soon(inbox.push, key, b"1" if alive else b"0")


@dataclass
class _MemSub:
    keyexpr: str
    inbox: Inbox
    owner: MemoryTransport

    def close(self) -> None:
        self.inbox.close()
        if self in self.owner.network.subs:
            self.owner.network.subs.remove(self)
            self.owner.network.subs_changed()


@dataclass
class _MemPub:
    key: str
    owner: MemoryTransport

    def put(self, payload: bytes) -> None:
        self.owner._check()
        data = bytes(payload)
        for sub in self.owner.network.route(self.key):
            sub.inbox._loop.call_soon(sub.inbox.push, self.key, data)

    def close(self) -> None:
        pass


class _Nothing:
    def close(self) -> None:
        pass


class _Token:
    def __init__(self, network: MemoryNetwork, ident: int) -> None:
        self._network = network
        self._ident = ident

    def close(self) -> None:
        entry = self._network.tokens.pop(self._ident, None)
        if entry is not None:
            self._network._token_event(entry[0], False)


class _Queryable:
    def __init__(self, network: MemoryNetwork, entry: tuple[str, QueryHandler, MemoryTransport]):
        self._network = network
        self._entry = entry

    def close(self) -> None:
        if self._entry in self._network.queryables:
            self._network.queryables.remove(self._entry)


class MemoryTransport:
    """One in-memory session. Create it while the event loop runs."""

    def __init__(self, network: MemoryNetwork | None = None) -> None:
        self.network = network if network is not None else MemoryNetwork()
        self._loop = asyncio.get_running_loop()
        self._closed = False
        self._owned: list[Closeable] = []

    def _check(self) -> None:
        if self._closed:
            raise TransportClosed("transport closed")

    def publisher(self, key: str, *, kind: Kind = "data") -> _MemPub:
        self._check()
        if "*" in key:
            raise ValueError(f"publisher key must be concrete, got {key!r}")
        return _MemPub(key, self)

    def subscribe(
        self, keyexpr: str, *, delivery: Delivery = "fifo", capacity: int = 1024
    ) -> _MemSub:
        self._check()
        sub = _MemSub(keyexpr, Inbox(self._loop, delivery, capacity), self)
        self.network.subs.append(sub)
        self.network.subs_changed()
        self._owned.append(sub)
        return sub

    def declare_keyexpr(self, key: str) -> Closeable:
        self._check()
        return _Nothing()  # a routing hint for Zenoh: nothing to do in memory

    def declare_token(self, key: str) -> _Token:
        self._check()
        ident = self.network._next_token
        self.network._next_token += 1
        self.network.tokens[ident] = (key, self)
        self.network._token_event(key, True)
        tok = _Token(self.network, ident)
        self._owned.append(tok)
        return tok

    def watch_liveliness(self, keyexpr: str) -> LivelinessWatch:
        self._check()
        inbox = Inbox(self._loop, "fifo", 1 << 16)
        entry = (keyexpr, inbox)
        for key, _owner in list(self.network.tokens.values()):
            if concrete(key) and keyexpr_matches(keyexpr, key):
                self._loop.call_soon(inbox.push, key, b"1")
        self.network.watchers.append(entry)

        def closer() -> None:
            if entry in self.network.watchers:
                self.network.watchers.remove(entry)

        watch = LivelinessWatch(inbox, closer)
        self._owned.append(watch)
        return watch

    async def alive(self, keyexpr: str, timeout: float = 1.0) -> list[str]:
        self._check()
        await asyncio.sleep(0)
        tokens = self.network.tokens.values()
        return sorted(k for k, _ in tokens if concrete(k) and keyexpr_matches(keyexpr, k))

    def queryable(self, keyexpr: str, handler: QueryHandler) -> _Queryable:
        self._check()
        entry = (keyexpr, handler, self)
        self.network.queryables.append(entry)
        q = _Queryable(self.network, entry)
        self._owned.append(q)
        return q

    async def query(
        self, selector: str, payload: bytes = b"", timeout: float = 1.0
    ) -> list[Sample]:
        self._check()
        out: list[Sample] = []
        for keyexpr, handler, _owner in list(self.network.queryables):
            if not concrete(keyexpr):  # its replies would carry a wildcard key
                continue
            if not (keyexpr_matches(selector, keyexpr) or keyexpr_matches(keyexpr, selector)):
                continue
            await asyncio.sleep(0)
            reply = handler(selector, bytes(payload))
            if inspect.isawaitable(reply):
                reply = await asyncio.wait_for(reply, timeout)
            if reply is not None:
                out.append((keyexpr, bytes(reply)))
        return out

    def close(self) -> None:
        if self._closed:
            return
        for item in reversed(self._owned):
            item.close()
        self._owned.clear()
        self._closed = True
