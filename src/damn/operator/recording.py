"""Reading a recording sample by sample, in receive order (layer 6).

A recording (:mod:`damn.record`, layout ``damn-mcap/1``) keeps every sample the
recorder received on a raw channel, byte for byte, in the order it received
them. The operator's tools read those raw channels only: :func:`samples` yields
them (key, the recorder's ``log_time``, the payload), :func:`decoded` also
decodes them (samples that do not decode are skipped), and :func:`split_key`
takes a key apart into its namespace and the rest (``damn/demo/cmd/turn`` ->
``("demo", "cmd/turn")``).
"""

from __future__ import annotations

import importlib
import logging
import struct
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from io import BytesIO
from pathlib import Path
from typing import Any

from damn.extras import extra
from damn.messages import ANY_CODEC, Message, WireError
from damn.record import _is_raw, _key_of
from damn.topics import ROOT

with extra("record", "reading recordings"):
    from mcap.data_stream import ReadDataStream
    from mcap.records import Channel, Chunk
    from mcap.records import Message as McapMessage
    from mcap.stream_reader import StreamReader

log = logging.getLogger("damn.operator")

_RECORD = struct.Struct("<BQ")  # opcode, length
_MESSAGE = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_OP_CHANNEL, _OP_MESSAGE = 0x04, 0x05

__all__ = ["Sample", "decoded", "samples", "split_key", "stamp_of"]


@dataclass(frozen=True, slots=True)
class Sample:
    """One recorded sample: its key, when the recorder took it (ns) and its payload."""

    key: str
    log_ns: int
    data: bytes


def samples(path: Path, keep: Callable[[str], bool] | None = None) -> Iterator[Sample]:
    """The raw samples of ``path`` in receive order (those whose key ``keep`` accepts).

    Raises ValueError for a file that is not MCAP, FileNotFoundError for none;
    a file cut short yields what precedes the damage. Chunks are taken apart
    here with :mod:`struct` (the JSON twins are skipped without being read),
    several times faster than record by record through the mcap reader.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    wanted: dict[int, str | None] = {}  # channel id -> key of a raw channel kept, else None

    def channel(ch: Channel) -> None:
        key = _key_of(ch)
        wanted[ch.id] = key if _is_raw(ch) and (keep is None or keep(key)) else None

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
                log.warning("%s: stopped reading at damaged data (%s)", path, e)
                return
            started = True
            if isinstance(rec, Chunk):
                try:
                    found = list(_chunk(rec, wanted, channel))
                except Exception as e:
                    log.warning("%s: stopped reading at a damaged chunk (%s)", path, e)
                    return
                yield from found
            elif isinstance(rec, Channel):
                channel(rec)
            elif isinstance(rec, McapMessage):
                key = wanted.get(rec.channel_id)
                if key is not None:
                    yield Sample(key, rec.log_time, bytes(rec.data))


def _chunk(
    chunk: Chunk, wanted: dict[int, str | None], channel: Callable[[Channel], None]
) -> Iterator[Sample]:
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
            cid, _seq, log_ns, _pub = _MESSAGE.unpack_from(data, body)
            key = wanted.get(cid)
            if key is not None:
                yield Sample(key, log_ns, data[body + _MESSAGE.size : body + length])
        elif op == _OP_CHANNEL:
            channel(Channel.read(ReadDataStream(BytesIO(data[body : body + length]))))
        off = body + length


def decoded(path: Path, keep: Callable[[str], bool] | None = None) -> Iterator[tuple[Sample, Any]]:
    """:func:`samples` with each payload decoded; samples that do not decode are skipped."""
    for s in samples(path, keep):
        try:
            msg: Message = ANY_CODEC.decode(s.data)
        except WireError:
            continue
        yield s, msg


def split_key(key: str) -> tuple[str, str] | None:
    """``damn/<ns>/<rest>`` -> ``(ns, rest)``; None for a key outside ``damn/``."""
    parts = key.split("/", 2)
    if len(parts) < 3 or parts[0] != ROOT:
        return None
    return parts[1], parts[2]


def stamp_of(msg: Any) -> int | None:
    """A message's own time (``stamp_ns``, or ``header.stamp_ns`` for votes), or None."""
    stamp = getattr(msg, "stamp_ns", None)
    if stamp is None:
        stamp = getattr(getattr(msg, "header", None), "stamp_ns", None)
    return stamp if isinstance(stamp, int) and not isinstance(stamp, bool) else None
