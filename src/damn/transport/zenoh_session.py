"""The Zenoh transport: the only module of damn that imports ``zenoh`` (layer 3).

Threading (see ``docs/architecture.md``): zenoh-python runs each subscriber
callback on a dedicated thread. Callbacks here do one thing, push into an
:class:`~damn.transport.base.Inbox`, which wakes the event loop only when it
goes from empty to non-empty. Nothing here calls Zenoh from inside a Zenoh
callback. Votes and sensor data use congestion control DROP (a stalled
subscriber must never block a publisher); commands have REAL_TIME priority. Zenoh undeclares entities whose Python objects are collected, so this
module keeps a reference to everything it declares until :meth:`close`.
"""

from __future__ import annotations

import asyncio
import contextlib
import inspect
import json
from collections.abc import Callable
from typing import Any

import zenoh

from damn.settings import ZenohSettings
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


def make_config(settings: ZenohSettings) -> zenoh.Config:
    """Translate :class:`ZenohSettings` into a ``zenoh.Config``."""
    cfg = zenoh.Config()
    for path, value in settings.json5_items().items():
        cfg.insert_json5(path, json.dumps(value))
    return cfg


class _Pub:
    def __init__(self, pub: Any, key: str) -> None:
        self._pub = pub
        self.key = key
        self.put: Callable[[bytes], None] = pub.put  # Zenoh's own method: no wrapper frame

    def close(self) -> None:
        with contextlib.suppress(zenoh.ZError):
            self._pub.undeclare()


class _Sub:
    def __init__(self, keyexpr: str, inbox: Inbox) -> None:
        self.keyexpr = keyexpr
        self.inbox = inbox
        self._sub: Any = None

    def close(self) -> None:
        self.inbox.close()
        if self._sub is not None:
            with contextlib.suppress(zenoh.ZError):
                self._sub.undeclare()
            self._sub = None


class _Undeclare:
    def __init__(self, entity: Any) -> None:
        self._entity = entity

    def close(self) -> None:
        if self._entity is not None:
            with contextlib.suppress(zenoh.ZError):
                self._entity.undeclare()
            self._entity = None


class ZenohTransport:
    """A Zenoh session behind the :class:`~damn.transport.base.Transport` contract.

    Open it inside a running event loop (``ZenohTransport(settings)``); close it
    before the loop ends. Opening may block briefly while Zenoh starts.
    """

    def __init__(self, settings: ZenohSettings | None = None) -> None:
        self.settings = settings if settings is not None else ZenohSettings()
        self._loop = asyncio.get_running_loop()
        try:
            self._session = zenoh.open(make_config(self.settings))
        except zenoh.ZError as e:  # e.g. client mode and nobody at the endpoint
            raise ConnectionError(
                f"cannot open a Zenoh session: {str(e).split(' at ')[0]}"
            ) from None
        self._owned: list[Closeable] = []
        self._tasks: set[asyncio.Task[None]] = set()
        self._closed = False

    @property
    def zid(self) -> str:
        return str(self._session.zid())

    def _check(self) -> None:
        if self._closed:
            raise TransportClosed("transport closed")

    def publisher(self, key: str, *, kind: Kind = "data") -> _Pub:
        self._check()
        if kind == "command":
            pub = self._session.declare_publisher(
                key,
                congestion_control=zenoh.CongestionControl.DROP,
                priority=zenoh.Priority.REAL_TIME,
                # Not express: through a router, express commands were lost (about 1 in
                # 40 under load, 0 of 500 batched; docs/reliability.md).
            )
        else:
            pub = self._session.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.DROP
            )
        p = _Pub(pub, key)
        self._owned.append(p)
        return p

    def subscribe(self, keyexpr: str, *, delivery: Delivery = "fifo", capacity: int = 1024) -> _Sub:
        self._check()
        inbox = Inbox(self._loop, delivery, capacity)
        push = inbox.push
        put_kind = zenoh.SampleKind.PUT

        # A DELETE never carries a payload, so the kind (a new Python object per
        # sample) is only read for an empty one: a PUT with a payload pays nothing.
        # A sample put on a wildcard expression (``cmd/*``) is dropped: damn publishes on
        # concrete keys only, and Zenoh's access control matches a put's key by inclusion,
        # so a deny rule on ``cmd/drive`` would not stop a put on ``cmd/*``
        # (damn.deploy.security).
        if "*" in keyexpr or "$" in keyexpr:

            def on_sample(sample: Any) -> None:  # runs on a Zenoh thread: push only
                key = str(sample.key_expr)
                if "*" in key:
                    return
                data = sample.payload.to_bytes()
                if data or sample.kind == put_kind:
                    push(key, data)

        else:  # a concrete key: only a wildcard put carries another one

            def on_sample(sample: Any) -> None:  # runs on a Zenoh thread: push only
                if str(sample.key_expr) != keyexpr:
                    return
                data = sample.payload.to_bytes()
                if data or sample.kind == put_kind:
                    push(keyexpr, data)

        sub = _Sub(keyexpr, inbox)
        sub._sub = self._session.declare_subscriber(keyexpr, on_sample)
        self._owned.append(sub)
        return sub

    def declare_token(self, key: str) -> _Undeclare:
        self._check()
        tok = _Undeclare(self._session.liveliness().declare_token(key))
        self._owned.append(tok)
        return tok

    def declare_keyexpr(self, key: str) -> Closeable:
        self._check()
        session = self._session
        expr = session.declare_keyexpr(key)

        class _Declared:
            def close(self) -> None:
                with contextlib.suppress(zenoh.ZError):
                    session.undeclare(expr)

        handle = _Declared()
        self._owned.append(handle)
        return handle

    def watch_liveliness(self, keyexpr: str) -> LivelinessWatch:
        self._check()
        inbox = Inbox(self._loop, "fifo", 1 << 16)
        put_kind = zenoh.SampleKind.PUT

        def on_sample(sample: Any) -> None:  # Zenoh thread
            key = str(sample.key_expr)
            if concrete(key):
                inbox.push(key, b"1" if sample.kind == put_kind else b"0")

        entity = _Undeclare(
            self._session.liveliness().declare_subscriber(keyexpr, on_sample, history=True)
        )
        watch = LivelinessWatch(inbox, entity.close)
        self._owned.append(watch)
        return watch

    async def alive(self, keyexpr: str, timeout: float = 1.0) -> list[str]:
        self._check()

        def get() -> list[str]:
            replies = self._session.liveliness().get(keyexpr, timeout=timeout)
            keys = {str(r.ok.key_expr) for r in replies if r.ok is not None}
            return sorted(k for k in keys if concrete(k))

        return await asyncio.to_thread(get)

    def queryable(self, keyexpr: str, handler: QueryHandler) -> _Undeclare:
        self._check()
        loop = self._loop

        async def answer(query: Any, key: str, payload: bytes) -> None:
            try:
                reply = handler(key, payload)
                if inspect.isawaitable(reply):
                    reply = await reply
                if reply is not None:
                    query.reply(keyexpr, reply)
            finally:
                query.drop()

        def on_query(query: Any) -> None:  # Zenoh thread: hand over to the loop
            payload = query.payload.to_bytes() if query.payload is not None else b""
            key = str(query.selector.key_expr)
            try:
                loop.call_soon_threadsafe(self._spawn, answer(query, key, payload))
            except RuntimeError:  # loop closed: shutting down
                query.drop()

        q = _Undeclare(self._session.declare_queryable(keyexpr, on_query))
        self._owned.append(q)
        return q

    def _spawn(self, coro: Any) -> None:
        task = self._loop.create_task(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def query(
        self, selector: str, payload: bytes = b"", timeout: float = 1.0
    ) -> list[Sample]:
        self._check()

        def get() -> list[Sample]:
            replies = self._session.get(
                selector, payload=payload if payload else None, timeout=timeout
            )
            out: list[Sample] = []
            for r in replies:
                if r.ok is not None and concrete(key := str(r.ok.key_expr)):
                    out.append((key, r.ok.payload.to_bytes()))
            return out

        return await asyncio.to_thread(get)

    def close(self) -> None:
        """Undeclare everything, then close the session (idempotent)."""
        if self._closed:
            return
        self._closed = True
        for item in reversed(self._owned):
            item.close()
        self._owned.clear()
        self._session.close()  # type: ignore[no-untyped-call]
