"""Typed publish/subscribe over a transport, with statistics (layer 4).

A :class:`Bus` wraps one :class:`~damn.transport.Transport`. Publishers encode
with a :class:`~damn.messages.Codec` made once; subscriptions decode and check
every payload. A payload that fails is counted by reason, logged at a limited
rate, and dropped: it never reaches the caller.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections import Counter
from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

from damn.messages import MESSAGE_TYPES, Codec, Message, WireError, peek_type
from damn.transport.base import Delivery, Kind, RawSubscription, Transport

M = TypeVar("M", bound=Message)

log = logging.getLogger("damn.bus")


@dataclass
class Statistics:
    """Per-process counters (all monotonic)."""

    msgs_in: int = 0
    msgs_out: int = 0
    bytes_in: int = 0
    bytes_out: int = 0
    decode_errors: Counter[str] = field(default_factory=Counter)
    wrong_type: int = 0
    """Samples of another damn message type than the one their key carries (or, for
    votes, another behavior's vote than the one its key names)."""
    degraded: str = ""
    """Why this process is degraded (the latest wrong-type sample), or empty."""
    _last_log: float = 0.0
    _suppressed: int = 0

    def wrong(self, key: str, got: str, expected: str) -> None:
        """A sample of message type ``got`` arrived on ``key``, which carries ``expected``:
        the process is degraded (it is shown in its status and in ``damn ps``)."""
        self.wrong_type += 1
        first = not self.degraded
        self.degraded = f"{got} on {key} (expects {expected})"
        if first:
            log.error("a sample that does not belong on %s: %s, expected %s", key, got, expected)

    def bad(self, key: str, err: WireError, log_interval_s: float = 2.0) -> None:
        """Count a dropped payload; log at most once per ``log_interval_s``."""
        self.decode_errors[err.reason] += 1
        now = time.monotonic()
        if now - self._last_log >= log_interval_s:
            extra = f" ({self._suppressed} more since last report)" if self._suppressed else ""
            log.warning("dropped bad message on %s: %s%s", key, err, extra)
            self._last_log = now
            self._suppressed = 0
        else:
            self._suppressed += 1

    def as_dict(self) -> dict[str, int]:
        """Flat counters, e.g. for a NodeStatus."""
        d = {
            "msgs_in": self.msgs_in,
            "msgs_out": self.msgs_out,
            "bytes_in": self.bytes_in,
            "bytes_out": self.bytes_out,
            "decode_errors": sum(self.decode_errors.values()),
        }
        d.update({f"decode_errors.{k}": v for k, v in sorted(self.decode_errors.items())})
        if self.wrong_type:
            d["wrong_type"] = self.wrong_type
        return d


class Publisher(Generic[M]):
    """Publishes messages of one type on one key."""

    def __init__(self, bus: Bus, key: str, type_: type[M], kind: Kind) -> None:
        self.key = key
        self.type = type_
        self._codec: Codec[M] = Codec(type_)
        self._raw = bus.transport.publisher(key, kind=kind)
        self._stats = bus.stats

    def publish(self, msg: M) -> None:
        """Encode and send (never waits)."""
        data = self._codec.encode(msg)
        self._raw.put(data)
        self._stats.msgs_out += 1
        self._stats.bytes_out += len(data)

    def close(self) -> None:
        self._raw.close()


class Subscription(Generic[M]):
    """Decoded messages from every key matching a key expression."""

    def __init__(
        self,
        bus: Bus,
        keyexpr: str,
        type_: Any,
        delivery: Delivery,
        capacity: int,
    ) -> None:
        self.keyexpr = keyexpr
        self._codec: Codec[M] = Codec(type_)
        # The message types this key may carry (for telling a wrong-type sample apart).
        args = getattr(type_, "__args__", None)
        members = args if args else (type_,)
        self._expected = {t.__name__ for t in members if isinstance(t, type)}
        self._raw: RawSubscription = bus.transport.subscribe(
            keyexpr, delivery=delivery, capacity=capacity
        )
        self._stats = bus.stats

    def _decode(self, key: str, data: bytes) -> M | None:
        self._stats.msgs_in += 1
        self._stats.bytes_in += len(data)
        try:
            return self._codec.decode(data)
        except WireError as e:
            self._refused(key, data, e)
            return None

    def _refused(self, key: str, data: bytes, e: WireError) -> None:
        self._stats.bad(key, e)
        if e.reason == "schema" and self._expected:
            got = peek_type(data)
            if got in MESSAGE_TYPES and got not in self._expected:
                self._stats.wrong(key, got, "/".join(sorted(self._expected)))

    async def recv(self) -> tuple[str, M]:
        """Wait for the next good message; bad ones are counted and skipped."""
        inbox = self._raw.inbox
        while True:
            key, data = await inbox.recv()
            msg = self._decode(key, data)
            if msg is not None:
                return key, msg

    def drain(self) -> list[tuple[str, M]]:
        """Every pending good message, oldest first (never waits)."""
        raw = self._raw.inbox.drain()
        if not raw:
            return []
        # The per-sample work of _decode, inlined: this is the high-rate path.
        stats = self._stats
        decode = self._codec.decode
        out: list[tuple[str, M]] = []
        nbytes = 0
        for key, data in raw:
            nbytes += len(data)
            try:
                out.append((key, decode(data)))
            except WireError as e:
                self._refused(key, data, e)
        stats.msgs_in += len(raw)
        stats.bytes_in += nbytes
        return out

    def drain_raw(self) -> list[tuple[str, bytes]]:
        """Every pending sample, oldest first, *undecoded* (never waits).

        For receivers with rules of their own (the arbiter's vote store decodes
        newest first and counts each refusal); they report bad payloads with
        ``bus.stats.bad``. The samples count in ``msgs_in`` / ``bytes_in``.
        """
        raw = self._raw.inbox.drain()
        self._stats.msgs_in += len(raw)
        self._stats.bytes_in += sum(len(d) for _, d in raw)
        return raw

    async def wait(self) -> None:
        """Wait until something (good or bad) is pending."""
        await self._raw.inbox.wait_nonempty()

    @property
    def pending(self) -> int:
        """Samples waiting (good or bad, not decoded yet)."""
        return self._raw.inbox.pending

    def notify(self, waiter: asyncio.Future[None]) -> None:
        """Complete ``waiter`` when a sample arrives (check :attr:`pending` first);
        see :meth:`damn.transport.base.Inbox.notify`."""
        self._raw.inbox.notify(waiter)

    @property
    def received(self) -> int:
        """Samples that arrived (before decoding), superseded or dropped ones included."""
        return self._raw.inbox.received

    @property
    def dropped(self) -> int:
        """Samples dropped because the inbox was full (or superseded, for latest)."""
        return self._raw.inbox.dropped

    def __aiter__(self) -> AsyncIterator[tuple[str, M]]:
        return self

    async def __anext__(self) -> tuple[str, M]:
        # ``async for`` calls this directly: no async generator between the
        # consumer and :meth:`recv`, one coroutine frame less per message.
        return await self.recv()

    def close(self) -> None:
        self._raw.close()


class Bus:
    """Typed access to one transport."""

    def __init__(self, transport: Transport, stats: Statistics | None = None) -> None:
        self.transport = transport
        self.stats = stats if stats is not None else Statistics()

    def publisher(self, key: str, type_: type[M], *, kind: Kind = "data") -> Publisher[M]:
        """A publisher of ``type_`` on concrete ``key``."""
        return Publisher(self, key, type_, kind)

    async def query(self, selector: str, type_: type[M], *, timeout: float = 1.0) -> list[M]:
        """Ask every queryable matching ``selector``; the good replies, decoded.

        Bad replies are counted and dropped like bad samples. A failed query
        (nobody answers, the network is down) gives an empty list: callers use
        it for optional state such as weight tables or a latched e-stop.
        """
        codec: Codec[M] = Codec(type_)
        try:
            replies = await self.transport.query(selector, timeout=timeout)
        except Exception as e:  # nobody there yet is a normal answer
            log.debug("query %s failed: %s", selector, e)
            return []
        out: list[M] = []
        for key, data in replies:
            try:
                out.append(codec.decode(data))
            except WireError as e:
                self.stats.bad(key, e)
        return out

    def subscribe(
        self,
        keyexpr: str,
        type_: Any,
        *,
        delivery: Delivery = "fifo",
        capacity: int = 1024,
    ) -> Subscription[Any]:
        """Subscribe to ``type_`` (a Message class or a Union of them) on ``keyexpr``."""
        return Subscription(self, keyexpr, type_, delivery, capacity)
