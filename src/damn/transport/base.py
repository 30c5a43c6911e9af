"""The bytes-on-keys transport contract (layer 3) and the inbox both sides share.

A transport moves opaque ``bytes`` between keys. It knows nothing of message
types. Everything async happens on the event loop that opened the transport;
network threads (Zenoh's) only ever touch an :class:`Inbox` through
:meth:`Inbox.push`, which is thread-safe and never blocks.

Delivery modes of a subscription:

- ``"fifo"``: every sample in arrival order, at most ``capacity`` kept; when
  full, the *oldest* is dropped and counted (newer votes are worth more).
- ``"latest"``: only the newest sample per key is kept (a dict keyed by key),
  for state-like topics where old values are useless.
"""

from __future__ import annotations

import asyncio
import threading
from collections import OrderedDict, deque
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Literal, Protocol

Delivery = Literal["fifo", "latest"]
Kind = Literal["data", "command"]
Sample = tuple[str, bytes]
"""A received sample: (concrete key, payload)."""

QueryHandler = Callable[[str, bytes], bytes | Awaitable[bytes | None] | None]
"""Answers a query: (queried key expression, payload) -> reply payload or None."""


def concrete(key: str) -> bool:
    """Whether ``key`` names one key (no ``*``, no ``$``). damn puts, answers and declares
    tokens on concrete keys only, and both transports drop a sample, a query reply or a
    liveliness token on a wildcard expression: Zenoh's access control matches by
    inclusion, so a deny rule on ``node/*/cruise`` does not stop a reply on ``node/*/*``
    (damn.deploy.security)."""
    return "*" not in key and "$" not in key


class TransportClosed(RuntimeError):
    """Raised by operations on a closed transport or subscription."""


class Inbox:
    """A bounded, thread-safe queue that wakes one asyncio consumer.

    Producers (any thread) call :meth:`push`; the loop is woken only when the
    inbox goes from empty to non-empty (waking per message costs ~8x throughput).
    """

    def __init__(
        self, loop: asyncio.AbstractEventLoop, delivery: Delivery, capacity: int = 1024
    ) -> None:
        if capacity < 1:
            raise ValueError("capacity must be >= 1")
        self._loop = loop
        self._delivery = delivery
        self._capacity = capacity
        self._lock = threading.Lock()
        self._fifo: deque[Sample] = deque()
        self._latest: OrderedDict[str, bytes] = OrderedDict()
        self._waiters: list[asyncio.Future[None]] = []  # consumers parked in _park
        self._closed = False
        self.received = 0
        self.dropped = 0

    def _size(self) -> int:
        return len(self._fifo) if self._delivery == "fifo" else len(self._latest)

    def push(self, key: str, payload: bytes) -> None:
        """Add a sample (thread-safe, never blocks, never raises after close).

        FIFO pushes take no lock: ``deque.append``/``popleft`` are atomic, there is
        one producer per inbox (the subscriber's thread) and the consumer only pops,
        so the bound may be exceeded by one sample for an instant, never more.
        """
        if self._closed:
            return
        self.received += 1
        if self._delivery == "fifo":
            fifo = self._fifo
            if len(fifo) >= self._capacity:
                try:
                    fifo.popleft()
                    self.dropped += 1
                except IndexError:  # the consumer emptied it meanwhile
                    pass
            fifo.append((key, payload))
            wake = len(fifo) == 1
        else:
            with self._lock:
                was_empty = not self._latest
                if key in self._latest:
                    self.dropped += 1
                    del self._latest[key]
                elif len(self._latest) >= self._capacity:
                    self._latest.popitem(last=False)
                    self.dropped += 1
                self._latest[key] = payload
            wake = was_empty
        if wake:
            try:  # noqa: SIM105  hot path (every waking push, on Zenoh's thread): a try is free, contextlib.suppress is an object and two calls
                self._loop.call_soon_threadsafe(self._wake)
            except RuntimeError:  # loop already closed during shutdown
                pass

    def _wake(self) -> None:
        """Release every parked consumer (on the loop; they re-check the inbox)."""
        waiters = self._waiters
        if waiters:
            self._waiters = []
            for w in waiters:
                if not w.done():
                    w.set_result(None)

    def _park(self) -> asyncio.Future[None]:
        """A future that the next :meth:`_wake` completes (callers re-check first).

        Waiters are futures rather than an ``asyncio.Event``: one Python frame and
        one coroutine less per wake-up. A cancelled waiter stays in the list until
        the next wake or park, which drops it.
        """
        w: asyncio.Future[None] = self._loop.create_future()
        if self._waiters:  # another consumer, or left over by a cancelled one
            self._waiters = [x for x in self._waiters if not x.done()]
        self._waiters.append(w)
        return w

    @property
    def pending(self) -> int:
        """How many samples wait (the bound may be exceeded by one for an instant)."""
        return self._size()

    def notify(self, waiter: asyncio.Future[None]) -> None:
        """Complete ``waiter`` at this inbox's next wake-up (on the loop).

        For a consumer that waits on several inboxes (and other events) at once with
        one future, instead of one task per inbox: check :attr:`pending` first, then
        register the same future with each. Done futures (completed by another
        source, or cancelled) are dropped at the next wake or registration, so an
        idle inbox does not collect them.
        """
        if self._waiters:
            self._waiters = [x for x in self._waiters if not x.done()]
        self._waiters.append(waiter)

    def _pop(self) -> Sample | None:
        if self._delivery == "fifo":
            if not self._fifo:  # the common empty case, without raising
                return None
            try:
                return self._fifo.popleft()
            except IndexError:  # a full-inbox drop took the last one meanwhile
                return None
        with self._lock:
            if self._latest:
                return self._latest.popitem(last=False)
            return None

    def recv_nowait(self) -> Sample | None:
        """The next sample, or None when empty."""
        if self._closed:
            raise TransportClosed("subscription closed")
        return self._pop()

    def drain(self) -> list[Sample]:
        """Every pending sample, oldest first, emptying the inbox."""
        if self._delivery == "fifo":
            out: list[Sample] = []
            pop = self._fifo.popleft
            try:
                for _ in range(len(self._fifo)):  # what is there now; later pushes wait
                    out.append(pop())
            except IndexError:
                pass
            return out
        with self._lock:
            out = list(self._latest.items())
            self._latest.clear()
        return out

    async def recv(self) -> Sample:
        """Wait for the next sample."""
        while True:
            if self._closed:
                raise TransportClosed("subscription closed")
            item = self._pop()
            if item is not None:
                return item
            await self._park()

    async def wait_nonempty(self) -> None:
        """Wait until at least one sample is pending (does not consume it)."""
        while self._size() == 0:
            if self._closed:
                raise TransportClosed("subscription closed")
            await self._park()

    def close(self) -> None:
        with self._lock:
            self._closed = True
        self._loop.call_soon_threadsafe(self._wake)

    @property
    def closed(self) -> bool:
        return self._closed


class RawPublisher(Protocol):
    """Publishes bytes on one concrete key."""

    key: str

    def put(self, payload: bytes) -> None:
        """Send (never blocks; under congestion the sample may be dropped)."""
        ...

    def close(self) -> None: ...


class RawSubscription(Protocol):
    """Receives bytes from every key matching a key expression."""

    keyexpr: str
    inbox: Inbox

    def close(self) -> None: ...


class Closeable(Protocol):
    def close(self) -> None: ...


@dataclass(frozen=True, slots=True)
class LivelinessEvent:
    """A liveliness token appeared (``alive=True``) or went away."""

    key: str
    alive: bool


class Transport(Protocol):
    """What every transport implements. Create it inside a running event loop."""

    def publisher(self, key: str, *, kind: Kind = "data") -> RawPublisher:
        """A publisher for a concrete key; ``command`` has real-time priority."""
        ...

    def subscribe(
        self, keyexpr: str, *, delivery: Delivery = "fifo", capacity: int = 1024
    ) -> RawSubscription:
        """Subscribe to a key expression (``*`` one chunk, ``**`` any chunks)."""
        ...

    def declare_token(self, key: str) -> Closeable:
        """Declare a liveliness token; it vanishes on close or process death."""
        ...

    def declare_keyexpr(self, key: str) -> Closeable:
        """Declare a concrete key this session receives on a lot (a hint: Zenoh then
        resolves its routes once, not for every sample); undeclared on close."""
        ...

    def watch_liveliness(self, keyexpr: str) -> LivelinessWatch:
        """Events for tokens matching ``keyexpr``, starting with those alive now."""
        ...

    async def alive(self, keyexpr: str, timeout: float = 1.0) -> list[str]:
        """Keys of tokens alive now that match ``keyexpr``."""
        ...

    def queryable(self, keyexpr: str, handler: QueryHandler) -> Closeable:
        """Answer queries on ``keyexpr``; ``handler`` runs on the event loop."""
        ...

    async def query(
        self, selector: str, payload: bytes = b"", timeout: float = 1.0
    ) -> list[Sample]:
        """Ask every matching queryable; returns (key, reply) pairs."""
        ...

    def close(self) -> None:
        """Undeclare everything and leave the network."""
        ...


class LivelinessWatch:
    """Liveliness events as an async stream (FIFO, unbounded in practice)."""

    def __init__(self, inbox: Inbox, closer: Callable[[], None]) -> None:
        self._inbox = inbox
        self._closer = closer

    async def recv(self) -> LivelinessEvent:
        key, flag = await self._inbox.recv()
        return LivelinessEvent(key, flag == b"1")

    def recv_nowait(self) -> LivelinessEvent | None:
        item = self._inbox.recv_nowait()
        return None if item is None else LivelinessEvent(item[0], item[1] == b"1")

    def close(self) -> None:
        self._inbox.close()
        self._closer()
