"""Recording and replay of damn traffic as MCAP files (``damn record`` / ``damn replay``).

A recording is evidence: every sample the recorder received is kept
bit-exactly, including payloads that do not decode. It is also a file that
common tools open: Foxglove shows the decoded fields and plots them.

File layout (``damn-mcap/1``)
-----------------------------

For every Zenoh key that carried at least one sample, the file has:

- **one raw channel**: topic ``<key>#msgpack`` (``#`` never occurs in a Zenoh
  key, so it cannot collide with a real key), message encoding ``msgpack``,
  no schema (schema id 0), channel metadata ``{"damn.key": <key>,
  "damn.role": "raw"}``. It holds *every* sample, byte for byte as received,
  decodable or not. Replay reads only these channels.
- **one JSON channel per message type seen on the key** (normally exactly
  one): topic ``<key>``, message encoding ``json``, schema
  ``damn.<Type>`` (schema encoding ``jsonschema``), channel metadata
  ``{"damn.key": <key>, "damn.role": "json", "damn.type": <Type>}``. It holds
  the samples that decoded, as :func:`damn.messages.to_builtins` renders them
  (float32 arrays become arrays of numbers, rounded to 6 decimals). The schema
  is :func:`msgspec.json.schema` of the type, made self-contained (``$ref``
  inlined, the top level an ``"object"``), with the float32 ``bytes`` fields
  declared as ``{"type": "array", "items": {"type": "number"}}`` and
  ``X | None`` fields as ``"type": [X, "null"]``.

A sample's raw message and its JSON twin (if it decoded) have the same
``log_time``, ``publish_time`` and ``sequence``:

- ``log_time``: when the recorder took the sample off its subscription (ns
  since the Unix epoch, wall clock);
- ``publish_time``: the message's own stamp (``stamp_ns``, or
  ``header.stamp_ns`` for votes) when it has one, else ``log_time``; on
  simulated time this is simulated time;
- ``sequence``: the sample's index in the recording (0, 1, 2, ... modulo 2**32).

Messages are written in receive order (the file order is the receive order;
replay follows it). Two metadata records: ``damn`` (written first: layout,
key expression, wire schema version, damn version, start time) and
``damn.stats`` (written on close: counts, undecodable samples per reason,
samples the subscription dropped on overflow). Chunks are zstd-compressed and
flushed at least every ``flush_interval_s`` so a killed recorder loses little;
``mcap recover`` repairs such a file, and :class:`Reading` (the one reader of
recordings: replay, summaries, CSV and the operator's tools all use it) reads
what precedes the damage.
"""

from __future__ import annotations

import asyncio
import contextlib
import copy
import csv
import importlib
import json
import logging
import math
import struct
import time
from collections.abc import Callable, Generator, Iterator
from dataclasses import dataclass, field
from importlib import metadata as importlib_metadata
from io import BytesIO
from pathlib import Path
from typing import IO, Any

import msgspec

from damn.clock import NS
from damn.extras import extra

with extra("record", "recordings"):  # a robot that only drives does not need mcap
    from mcap.data_stream import ReadDataStream
    from mcap.records import Channel, Chunk, Metadata
    from mcap.records import Message as McapMessage
    from mcap.stream_reader import StreamReader
    from mcap.writer import CompressionType, Writer

from damn.messages import ANY_CODEC, MESSAGE_TYPES, SCHEMA_VERSION, Message, WireError, to_builtins
from damn.topics import keyexpr_matches
from damn.transport.base import Kind, RawPublisher, Transport

log = logging.getLogger("damn.record")

LAYOUT = "damn-mcap/1"
"""The layout identifier written in the ``damn`` metadata record."""

RAW_SUFFIX = "#msgpack"
"""Appended to a key to name its raw channel's topic."""

RAW_ENCODING = "msgpack"
JSON_ENCODING = "json"
SCHEMA_ENCODING = "jsonschema"

_U64 = 1 << 64
_RECORD = struct.Struct("<BQ")  # an MCAP record's opcode and length
_MESSAGE = struct.Struct("<HIQQ")  # a message's channel id, sequence, log time, publish time
_OP_CHANNEL, _OP_MESSAGE = 0x04, 0x05
_JSON = msgspec.json.Encoder()

OnMessage = Callable[[str, "Message | None", "RecordStats"], None]
"""Called after each recorded sample: (key, decoded message or None if bad, stats so far)."""


# --------------------------------------------------------------------------- stats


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


@dataclass
class ReplayStats:
    """What :func:`replay` published: samples, per original key, and full passes."""

    path: Path
    messages: int = 0
    passes: int = 0
    keys: dict[str, int] = field(default_factory=dict)
    skipped: int = 0  # raw samples left out by the key filter
    truncated: bool = False

    def as_dict(self) -> dict[str, Any]:
        return {
            "path": str(self.path),
            "messages": self.messages,
            "passes": self.passes,
            "keys": dict(self.keys),
            "skipped": self.skipped,
            "truncated": self.truncated,
        }


# --------------------------------------------------------------------------- schemas


def json_schema(type_: type[Message]) -> dict[str, Any]:
    """The self-contained JSON Schema of ``type_`` as its JSON channel shows it.

    ``$ref`` are inlined (damn types are not recursive), float32 ``bytes``
    fields become arrays of numbers (what :func:`to_builtins` emits) and
    ``X | None`` becomes ``"type": [X, "null"]``, which tools read more easily.
    """
    raw = msgspec.json.schema(type_)
    defs: dict[str, Any] = raw.get("$defs", {})
    out: dict[str, Any] = _inline(raw, defs)
    out.pop("$defs", None)
    out["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    out["$comment"] = (
        f"damn wire schema v{SCHEMA_VERSION}: the MessagePack type {type_.__name__} as "
        "damn.messages.to_builtins renders it (float32 arrays as numbers)"
    )
    return out


def _inline(node: Any, defs: dict[str, Any]) -> Any:
    if isinstance(node, list):
        return [_inline(x, defs) for x in node]
    if not isinstance(node, dict):
        return node
    if "$ref" in node:
        name = node["$ref"].rsplit("/", 1)[-1]
        target = _inline(copy.deepcopy(defs[name]), defs)
        extra = {k: _inline(v, defs) for k, v in node.items() if k not in ("$ref", "$defs")}
        return {**target, **extra}
    if node.get("type") == "string" and node.get("contentEncoding") == "base64":
        out: dict[str, Any] = {
            k: v for k, v in node.items() if k not in ("type", "contentEncoding", "default")
        }
        out["type"] = "array"
        out["items"] = {"type": "number"}
        out.setdefault("description", "float32 array (little-endian bytes on the wire)")
        if "default" in node:
            out["default"] = []
        return out
    result = {k: _inline(v, defs) for k, v in node.items() if k != "$defs"}
    any_of = result.get("anyOf")
    if isinstance(any_of, list) and len(any_of) == 2 and {"type": "null"} in any_of:
        other = next(x for x in any_of if x != {"type": "null"})
        if isinstance(other.get("type"), str):
            merged = {**other, **{k: v for k, v in result.items() if k != "anyOf"}}
            merged["type"] = [other["type"], "null"]
            return merged
    enum = result.get("enum")
    if "type" not in result and isinstance(enum, list) and all(isinstance(x, str) for x in enum):
        result["type"] = "string"
    return result


# --------------------------------------------------------------------------- writing


def stamp_of(msg: Any) -> int | None:
    """A message's own time (``stamp_ns``, or ``header.stamp_ns`` for votes), or None."""
    stamp = getattr(msg, "stamp_ns", None)
    if stamp is None:
        stamp = getattr(getattr(msg, "header", None), "stamp_ns", None)
    return stamp if isinstance(stamp, int) and not isinstance(stamp, bool) else None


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
    """Record every sample on ``keyexpr`` into the MCAP file ``path`` (see the module doc).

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


# --------------------------------------------------------------------------- reading


@dataclass(frozen=True, slots=True)
class Sample:
    """One recorded message, as :class:`Reading` yields it.

    ``log_ns`` is the recorder's ``log_time`` and ``publish_ns`` the ``publish_time``
    (ns; see the layout above). ``data`` is the payload byte for byte: on a raw channel
    (``twin`` None) the MessagePack sample as received, on a JSON channel (``twin`` the
    message type it decoded as) its JSON text.
    """

    key: str
    log_ns: int
    data: bytes
    publish_ns: int
    twin: str | None = None


class Reading:
    """One linear read of a recording, in file order (which is the receive order).

    Iterating yields a :class:`Sample` for every raw sample whose key ``keep`` accepts
    (every one when ``keep`` is None) and, with ``twins``, for every JSON twin of such a
    key too. Meanwhile ``metadata`` collects the file's metadata records (name -> map).

    A file cut short (a recorder killed before it finished) yields what precedes the
    damage, logs a warning and sets ``truncated``. Raises FileNotFoundError when there is
    no file and ValueError for one that is not MCAP. Chunks are taken apart here with
    :mod:`struct`, and the messages of channels not read are skipped without being
    copied: several times faster than record by record through the mcap reader.
    """

    def __init__(
        self, path: Path, keep: Callable[[str], bool] | None = None, *, twins: bool = False
    ) -> None:
        self.path = Path(path)
        self.keep = keep
        self.twins = twins
        self.truncated = False
        self.metadata: dict[str, dict[str, str]] = {}
        # channel id -> (key, twin type or None for raw) of a channel read; None: skipped
        self._wanted: dict[int, tuple[str, str | None] | None] = {}

    def __iter__(self) -> Generator[Sample, None, None]:
        path = self.path
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no such file")
        started = False
        with path.open("rb") as f:
            records = StreamReader(f, emit_chunks=True).records
            while True:
                try:
                    rec = next(records)
                except StopIteration:
                    return
                except Exception as e:  # a torn tail: struct.error, EndOfFile, zstd errors, ...
                    if not started:
                        raise ValueError(f"{path} is not an MCAP file ({e})") from e
                    self._damaged("damaged data", e)
                    return
                started = True
                if isinstance(rec, Chunk):
                    try:
                        found = list(self._chunk(rec))  # a chunk is read whole or not at all
                    except Exception as e:
                        self._damaged("a damaged chunk", e)
                        return
                    yield from found
                elif isinstance(rec, Channel):
                    self._channel(rec)
                elif isinstance(rec, McapMessage):
                    wanted = self._wanted.get(rec.channel_id)
                    if wanted is not None:
                        key, twin = wanted
                        yield Sample(key, rec.log_time, bytes(rec.data), rec.publish_time, twin)
                elif isinstance(rec, Metadata):
                    self.metadata[rec.name] = dict(rec.metadata)

    def _damaged(self, what: str, e: Exception) -> None:
        log.warning("%s: stopped reading at %s (%s)", self.path, what, e)
        self.truncated = True

    def _channel(self, ch: Channel) -> None:
        key = ch.metadata.get("damn.key")
        if not key:
            key = ch.topic[: -len(RAW_SUFFIX)] if ch.topic.endswith(RAW_SUFFIX) else ch.topic
        role = ch.metadata.get("damn.role")
        raw = role == "raw" if role else ch.message_encoding == RAW_ENCODING
        if (raw or self.twins) and (self.keep is None or self.keep(key)):
            self._wanted[ch.id] = (key, None if raw else ch.metadata.get("damn.type") or ch.topic)
        else:
            self._wanted[ch.id] = None

    def _chunk(self, chunk: Chunk) -> Iterator[Sample]:
        if chunk.compression == "zstd":
            import zstandard

            data = zstandard.decompress(chunk.data, chunk.uncompressed_size)
        elif chunk.compression == "lz4":
            lz4 = importlib.import_module("lz4.frame")  # mcap's optional codec (untyped)
            data = lz4.decompress(chunk.data)
        elif chunk.compression == "":
            data = bytes(chunk.data)
        else:
            raise ValueError(f"unsupported chunk compression {chunk.compression!r}")
        off, end = 0, len(data)
        while off < end:
            op, length = _RECORD.unpack_from(data, off)
            body = off + _RECORD.size
            if op == _OP_MESSAGE:
                cid, _seq, log_ns, publish_ns = _MESSAGE.unpack_from(data, body)
                wanted = self._wanted.get(cid)
                if wanted is not None:
                    key, twin = wanted
                    payload = data[body + _MESSAGE.size : body + length]
                    yield Sample(key, log_ns, payload, publish_ns, twin)
            elif op == _OP_CHANNEL:
                self._channel(Channel.read(ReadDataStream(BytesIO(data[body : body + length]))))
            off = body + length


def samples(path: Path, keep: Callable[[str], bool] | None = None) -> Iterator[Sample]:
    """The raw samples of ``path`` whose key ``keep`` accepts, in receive order.

    :class:`Reading` without the twins, for a reader that needs neither the metadata nor
    whether the file was cut short (it logs that).
    """
    return iter(Reading(path, keep))


def _speed_ok(speed: float) -> None:
    if not (math.isfinite(speed) and speed >= 0):
        raise ValueError(f"speed must be a finite number >= 0, got {speed}")


def _kind_for(key: str) -> Kind:
    """Command keys (``damn/<ns>/cmd/*``, ``damn/<ns>/clock``) get the express, real-time QoS."""
    parts = key.split("/")
    if len(parts) >= 3 and parts[0] == "damn" and parts[2] in ("cmd", "clock"):
        return "command"
    return "data"


def ns_remap(ns: str) -> Callable[[str], str]:
    """A ``remap`` for :func:`replay` that moves ``damn/<any>/...`` keys into namespace ``ns``.

    Replaying into another namespace lets a recording run beside a live system
    without either seeing the other. Keys outside ``damn/`` are left as they are.
    """

    def remap(key: str) -> str:
        parts = key.split("/", 2)
        if len(parts) >= 2 and parts[0] == "damn":
            parts[1] = ns
            return "/".join(parts)
        return key

    return remap


async def replay(
    transport: Transport,
    path: Path,
    *,
    speed: float = 1.0,
    keyexpr_filter: str | None = None,
    loop: bool = False,
    remap: Callable[[str], str] | None = None,
    on_publish: Callable[[str, bytes], None] | None = None,
) -> ReplayStats:
    """Republish the raw samples of a recording on their original keys, in order.

    The gaps between samples are the recorded ones (``log_time``) divided by
    ``speed``; ``speed=0`` publishes as fast as possible. ``keyexpr_filter``
    (a Zenoh key expression, matched against the *recorded* key) keeps only
    matching samples; ``remap`` changes the key each is published on (e.g.
    :func:`ns_remap`). With ``loop`` the file is replayed again and again until
    cancelled. Payloads are published unchanged, bit for bit.

    Note that Zenoh publishers drop under congestion: at ``speed=0`` over a
    real network a slow subscriber may miss samples.
    """
    _speed_ok(speed)
    ev_loop = asyncio.get_running_loop()
    stats = ReplayStats(path=Path(path))
    publishers: dict[str, RawPublisher] = {}
    try:
        while True:
            reading = Reading(Path(path))
            first_log: int | None = None
            start = ev_loop.time()
            since_yield = 0
            with contextlib.closing(iter(reading)) as messages:
                for message in messages:
                    key = message.key
                    if keyexpr_filter is not None and not keyexpr_matches(keyexpr_filter, key):
                        stats.skipped += 1
                        continue
                    if first_log is None:
                        first_log = message.log_ns
                    if speed > 0:
                        due = start + max(0, message.log_ns - first_log) / NS / speed
                        delay = due - ev_loop.time()
                        if delay > 0:
                            await asyncio.sleep(delay)
                            since_yield = 0
                    target = remap(key) if remap is not None else key
                    pub = publishers.get(target)
                    if pub is None:
                        pub = transport.publisher(target, kind=_kind_for(target))
                        publishers[target] = pub
                    data = message.data
                    pub.put(data)
                    if on_publish is not None:
                        on_publish(target, data)
                    stats.messages += 1
                    stats.keys[key] = stats.keys.get(key, 0) + 1
                    since_yield += 1
                    if since_yield >= 64:
                        since_yield = 0
                        await asyncio.sleep(0)
            stats.truncated = stats.truncated or reading.truncated
            stats.passes += 1
            if not loop or first_log is None:  # nothing to loop over: stop
                break
            await asyncio.sleep(0)
    finally:
        for pub in publishers.values():
            pub.close()
    return stats


def summarize(path: Path) -> dict[str, Any]:
    """What a recording holds, for ``damn record --info FILE``.

    Returns ``{"path", "layout", "keyexpr", "messages", "bad", "start_ns",
    "end_ns", "duration_s", "truncated", "metadata", "keys"}`` where ``keys``
    maps each recorded key to ``{"messages", "bad", "types": {Type: n},
    "start_ns", "end_ns", "duration_s", "rate_hz"}``. Counts come from the
    raw channels; ``bad`` are samples that did not decode.
    """
    reading = Reading(Path(path), twins=True)
    keys: dict[str, dict[str, Any]] = {}
    total = 0
    for message in reading:
        entry = keys.setdefault(
            message.key,
            {"messages": 0, "decoded": 0, "types": {}, "start_ns": None, "end_ns": None},
        )
        if message.twin is None:
            total += 1
            entry["messages"] += 1
            t = message.log_ns
            entry["start_ns"] = t if entry["start_ns"] is None else min(entry["start_ns"], t)
            entry["end_ns"] = t if entry["end_ns"] is None else max(entry["end_ns"], t)
        else:
            name = message.twin
            entry["types"][name] = entry["types"].get(name, 0) + 1
            entry["decoded"] += 1
    out_keys: dict[str, dict[str, Any]] = {}
    for key in sorted(keys):
        e = keys[key]
        if not e["messages"]:  # a JSON channel without raw twin: not our layout
            e["messages"] = e["decoded"]
        span = ((e["end_ns"] or 0) - (e["start_ns"] or 0)) / NS
        out_keys[key] = {
            "messages": e["messages"],
            "bad": max(0, e["messages"] - e["decoded"]),
            "types": dict(sorted(e["types"].items())),
            "start_ns": e["start_ns"],
            "end_ns": e["end_ns"],
            "duration_s": span,
            "rate_hz": (e["messages"] - 1) / span if span > 0 else None,
        }
    starts = [e["start_ns"] for e in out_keys.values() if e["start_ns"] is not None]
    ends = [e["end_ns"] for e in out_keys.values() if e["end_ns"] is not None]
    meta = reading.metadata
    info = meta.get("damn", {})
    start_ns = min(starts) if starts else None
    end_ns = max(ends) if ends else None
    return {
        "path": str(path),
        "layout": info.get("layout"),
        "keyexpr": info.get("keyexpr"),
        "messages": total,
        "bad": sum(e["bad"] for e in out_keys.values()),
        "start_ns": start_ns,
        "end_ns": end_ns,
        "duration_s": (
            (end_ns - start_ns) / NS if start_ns is not None and end_ns is not None else 0.0
        ),
        "truncated": reading.truncated,
        "metadata": meta,
        "keys": out_keys,
    }


# --------------------------------------------------------------------------- CSV


def export_csv(path: Path, key: str, out_csv: Path | IO[str]) -> int:
    """Write the numeric fields of every decodable sample on ``key`` as CSV rows.

    Columns: ``log_time_ns``, ``publish_time_ns``, ``t_s`` (seconds since the
    key's first sample), ``type``, then every number or boolean of the message
    flattened (``header.pose.x``, ``votes[0]`` ... ``votes[50]``,
    ``weights.avoid``), in first-seen order; a field a row lacks is empty.
    Decodes the raw channel (not the rounded JSON). Returns the row count.
    """
    rows: list[dict[str, Any]] = []
    columns: dict[str, None] = dict.fromkeys(["log_time_ns", "publish_time_ns", "t_s", "type"])
    first: int | None = None
    for message in Reading(Path(path), lambda k: k == key):
        try:
            msg = ANY_CODEC.decode(message.data)
        except WireError:
            continue
        if first is None:
            first = message.log_ns
        row: dict[str, Any] = {
            "log_time_ns": message.log_ns,
            "publish_time_ns": message.publish_ns,
            "t_s": (message.log_ns - first) / NS,
            "type": type(msg).__name__,
        }
        _flatten(to_builtins(msg), "", row)
        for name in row:
            columns.setdefault(name, None)
        rows.append(row)
    if isinstance(out_csv, (str, Path)):
        with Path(out_csv).open("w", newline="") as f:
            _write_rows(f, list(columns), rows)
    else:
        _write_rows(out_csv, list(columns), rows)
    return len(rows)


def _write_rows(f: IO[str], columns: list[str], rows: list[dict[str, Any]]) -> None:
    w = csv.DictWriter(f, fieldnames=columns, restval="", extrasaction="ignore")
    w.writeheader()
    w.writerows(rows)


def _flatten(obj: Any, prefix: str, row: dict[str, Any]) -> None:
    if isinstance(obj, bool):
        row[prefix] = int(obj)
    elif isinstance(obj, (int, float)):
        row[prefix] = obj
    elif isinstance(obj, dict):
        for k, v in obj.items():
            if prefix == "" and k in ("type", "v"):
                continue  # the type has its own column; v is the schema version
            _flatten(v, f"{prefix}.{k}" if prefix else str(k), row)
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            _flatten(v, f"{prefix}[{i}]", row)
    # strings and None are not numeric: left out


__all__ = [
    "LAYOUT",
    "RAW_SUFFIX",
    "OnMessage",
    "Reading",
    "RecordStats",
    "ReplayStats",
    "Sample",
    "export_csv",
    "json_schema",
    "ns_remap",
    "record",
    "replay",
    "samples",
    "stamp_of",
    "summarize",
]
