"""The one reader of recordings: :class:`Reading` (and :func:`samples`), in file order.

Replay, the summary, the CSV export and the operator's tools all read recordings
through it; it reads the layout :mod:`damn.record` describes, and what precedes the
damage of a file cut short.
"""

from __future__ import annotations

import importlib
import logging
import struct
from collections.abc import Callable, Generator, Iterator
from dataclasses import dataclass
from io import BytesIO
from pathlib import Path

from mcap.data_stream import ReadDataStream
from mcap.records import Channel, Chunk, Metadata
from mcap.records import Message as McapMessage
from mcap.stream_reader import StreamReader

from damn.record.layout import RAW_ENCODING, RAW_SUFFIX

log = logging.getLogger("damn.record")

_RECORD = struct.Struct("<BQ")  # an MCAP record's opcode and length
_MESSAGE = struct.Struct("<HIQQ")  # a message's channel id, sequence, log time, publish time
_OP_CHANNEL, _OP_MESSAGE = 0x04, 0x05


@dataclass(frozen=True, slots=True)
class Sample:
    """One recorded message, as :class:`Reading` yields it.

    ``log_ns`` is the recorder's ``log_time`` and ``publish_ns`` the ``publish_time``
    (ns; see the layout in :mod:`damn.record`). ``data`` is the payload byte for byte:
    on a raw channel (``twin`` None) the MessagePack sample as received, on a JSON
    channel (``twin`` the message type it decoded as) its JSON text.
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
