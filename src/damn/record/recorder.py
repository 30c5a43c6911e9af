"""The recorder: every sample on a key expression into an MCAP file (``damn record``).

:func:`record` subscribes, decodes each sample once and writes it through the MCAP
writer of one recording (its raw channel always, its JSON twin when it decoded), in
the layout :mod:`damn.record` describes; :class:`RecordStats` counts what was written.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import IO, Any

import msgspec
from mcap.writer import CompressionType, Writer

from damn.clock import NS
from damn.messages import ANY_CODEC, MESSAGE_TYPES, SCHEMA_VERSION, Message, WireError, to_builtins
from damn.record.layout import (
    JSON_ENCODING,
    LAYOUT,
    RAW_ENCODING,
    RAW_SUFFIX,
    SCHEMA_ENCODING,
    json_schema,
    stamp_of,
)
from damn.transport.base import Transport

_U64 = 1 << 64
_JSON = msgspec.json.Encoder()

OnMessage = Callable[[str, "Message | None", "RecordStats"], None]
"""Called after each recorded sample: (key, decoded message or None if bad, stats so far)."""


@dataclass
class RecordStats:
    """What :func:`record` wrote. Filled in while recording; final when it returns.

    ``messages`` counts every sample written (good and bad); ``bad`` those that
    did not decode (kept on the raw channel only), by ``bad_reasons``;
    ``dropped`` samples the subscription discarded because the recorder fell
    behind (they are *not* in the file).
    """

    path: Path
    keyexpr: str
    messages: int = 0
    bad: int = 0
    bad_reasons: dict[str, int] = field(default_factory=dict)
    dropped: int = 0
    bytes: int = 0
    keys: dict[str, int] = field(default_factory=dict)
    types: dict[str, int] = field(default_factory=dict)
    first_ns: int | None = None
    last_ns: int | None = None

    @property
    def duration_s(self) -> float:
        """Time from the first to the last recorded sample (s)."""
        if self.first_ns is None or self.last_ns is None:
            return 0.0
        return (self.last_ns - self.first_ns) / NS

    def as_dict(self) -> dict[str, Any]:
        """A JSON-friendly view (for ``damn record`` to print)."""
        return {
            "path": str(self.path),
            "keyexpr": self.keyexpr,
            "messages": self.messages,
            "bad": self.bad,
            "bad_reasons": dict(self.bad_reasons),
            "dropped": self.dropped,
            "bytes": self.bytes,
            "duration_s": self.duration_s,
            "keys": dict(self.keys),
            "types": dict(self.types),
        }


def _damn_version() -> str:
    try:
        return importlib_metadata.version("damn")
    except importlib_metadata.PackageNotFoundError:
        return "unknown"


class _McapOut:
    """The MCAP writer of one recording: channels and schemas made on first use."""

    def __init__(self, stream: IO[bytes], keyexpr: str) -> None:
        self._writer = Writer(stream, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library=f"damn {_damn_version()}")
        self._writer.add_metadata(
            "damn",
            {
                "layout": LAYOUT,
                "keyexpr": keyexpr,
                "schema_version": str(SCHEMA_VERSION),
                "damn_version": _damn_version(),
                "started_ns": str(time.time_ns()),
            },
        )
        self._schemas: dict[str, int] = {}
        self._raw: dict[str, int] = {}
        self._json: dict[tuple[str, str], int] = {}
        self._finished = False

    def _raw_channel(self, key: str) -> int:
        cid = self._raw.get(key)
        if cid is None:
            cid = self._writer.register_channel(
                topic=key + RAW_SUFFIX,
                message_encoding=RAW_ENCODING,
                schema_id=0,
                metadata={"damn.key": key, "damn.role": "raw"},
            )
            self._raw[key] = cid
        return cid

    def _json_channel(self, key: str, type_name: str) -> int:
        cid = self._json.get((key, type_name))
        if cid is None:
            sid = self._schemas.get(type_name)
            if sid is None:
                schema = json_schema(MESSAGE_TYPES[type_name])
                sid = self._writer.register_schema(
                    name=f"damn.{type_name}",
                    encoding=SCHEMA_ENCODING,
                    data=json.dumps(schema, indent=None).encode(),
                )
                self._schemas[type_name] = sid
            cid = self._writer.register_channel(
                topic=key,
                message_encoding=JSON_ENCODING,
                schema_id=sid,
                metadata={"damn.key": key, "damn.role": "json", "damn.type": type_name},
            )
            self._json[(key, type_name)] = cid
        return cid

    def write(self, key: str, payload: bytes, msg: Message | None, log_ns: int, seq: int) -> None:
        stamp = stamp_of(msg)
        publish_ns = stamp if stamp is not None and 0 <= stamp < _U64 else log_ns
        sequence = seq & 0xFFFFFFFF
        self._writer.add_message(
            channel_id=self._raw_channel(key),
            log_time=log_ns,
            data=payload,
            publish_time=publish_ns,
            sequence=sequence,
        )
        if msg is not None:
            self._writer.add_message(
                channel_id=self._json_channel(key, type(msg).__name__),
                log_time=log_ns,
                data=_JSON.encode(to_builtins(msg)),
                publish_time=publish_ns,
                sequence=sequence,
            )

    def flush(self) -> None:
        self._writer.flush()  # type: ignore[no-untyped-call]  # mcap leaves it unannotated

    def finish(self, stats: RecordStats) -> None:
        if self._finished:
            return
        self._finished = True
        self._writer.add_metadata(
            "damn.stats",
            {
                "messages": str(stats.messages),
                "bad": str(stats.bad),
                "bad_reasons": json.dumps(stats.bad_reasons),
                "dropped": str(stats.dropped),
                "ended_ns": str(time.time_ns()),
            },
        )
        self._writer.finish()  # type: ignore[no-untyped-call]  # mcap leaves it unannotated


async def record(
    transport: Transport,
    keyexpr: str,
    path: Path,
    *,
    duration_s: float | None,
    max_messages: int | None,
    on_message: OnMessage | None = None,
    capacity: int = 1 << 20,
    flush_interval_s: float = 1.0,
    stats: RecordStats | None = None,
    ready: asyncio.Event | None = None,
) -> RecordStats:
    """Record every sample on ``keyexpr`` into the MCAP file ``path`` (see :mod:`damn.record`).

    Stops after ``duration_s`` seconds or ``max_messages`` samples, whichever
    comes first (``None``: no limit), or when cancelled (Ctrl-C): in every case
    the file is finished, so it is a valid, indexed MCAP, and on cancellation
    the :class:`asyncio.CancelledError` propagates. Pass your own ``stats`` to
    read the counts after a cancellation. ``ready`` is set once subscribed and
    the file is open: samples published after that are recorded.

    The subscription is FIFO with ``capacity`` samples; if the recorder falls
    behind, the oldest are dropped and counted in ``stats.dropped``. Written
    samples reach the file within ``flush_interval_s`` (each flush closes an
    MCAP chunk: shorter intervals lose less on a kill, compress worse).
    """
    if duration_s is not None and duration_s < 0:
        raise ValueError(f"duration_s must be >= 0, got {duration_s}")
    if max_messages is not None and max_messages < 0:
        raise ValueError(f"max_messages must be >= 0, got {max_messages}")
    if flush_interval_s < 0:
        raise ValueError(f"flush_interval_s must be >= 0, got {flush_interval_s}")
    loop = asyncio.get_running_loop()
    stats = stats if stats is not None else RecordStats(path=Path(path), keyexpr=keyexpr)
    deadline = None if duration_s is None else loop.time() + duration_s
    sub = transport.subscribe(keyexpr, delivery="fifo", capacity=capacity)
    try:
        with Path(path).open("wb") as stream:  # noqa: ASYNC230  the recorder writes this local file synchronously (MCAP writer); opening it is the same
            out = _McapOut(stream, keyexpr)
            try:
                if ready is not None:
                    ready.set()
                last_flush = loop.time()
                dirty = False  # samples written since the last flush
                since_yield = 0
                while max_messages is None or stats.messages < max_messages:
                    now = loop.time()
                    if deadline is not None and now >= deadline:
                        break
                    if dirty and now - last_flush >= flush_interval_s:
                        out.flush()
                        last_flush, dirty = now, False
                    item = sub.inbox.recv_nowait()
                    if item is None:
                        waits = [] if deadline is None else [deadline - now]
                        if dirty:
                            waits.append(last_flush + flush_interval_s - now)
                        timeout = max(0.0, min(waits)) if waits else None
                        # asyncio.timeout, not wait_for: on Python 3.11 wait_for swallows a
                        # cancellation that comes as a sample does, and the recorder (and
                        # whoever awaits its end) would go on forever.
                        with contextlib.suppress(TimeoutError):
                            async with asyncio.timeout(timeout):
                                await sub.inbox.wait_nonempty()
                        since_yield = 0
                        continue
                    key, payload = item
                    msg = _record_one(out, stats, key, payload)
                    dirty = True
                    if on_message is not None:
                        on_message(key, msg, stats)
                    since_yield += 1
                    if since_yield >= 256:  # a busy inbox must not starve the loop
                        since_yield = 0
                        await asyncio.sleep(0)
            finally:
                stats.dropped = sub.inbox.dropped
                out.finish(stats)
    finally:
        sub.close()
    return stats


def _record_one(out: _McapOut, stats: RecordStats, key: str, payload: bytes) -> Message | None:
    log_ns = time.time_ns()
    msg: Message | None
    try:
        msg = ANY_CODEC.decode(payload)
    except WireError as e:
        msg = None
        stats.bad += 1
        stats.bad_reasons[e.reason] = stats.bad_reasons.get(e.reason, 0) + 1
    out.write(key, payload, msg, log_ns, stats.messages)
    stats.messages += 1
    stats.bytes += len(payload)
    stats.keys[key] = stats.keys.get(key, 0) + 1
    if msg is not None:
        name = type(msg).__name__
        stats.types[name] = stats.types.get(name, 0) + 1
    if stats.first_ns is None:
        stats.first_ns = log_ns
    stats.last_ns = log_ns
    return msg
