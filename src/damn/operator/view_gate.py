"""The live view's front door: one port for either name of the Foxglove WebSocket protocol,
and no subscription lost to a channel advertised a moment earlier (layer 6).

foxglove-sdk's server (0.30.x) accepts only the subprotocol ``foxglove.sdk.v1``; viewers
built on the published spec offer ``foxglove.websocket.v1``, the same protocol under its
older name, and get HTTP 400. And it queues a new channel's ``advertise`` to a client
before it records the channel as advertised to that client, so a client that subscribes
on receipt can be told ``Unknown channel ID`` (and its panel stays blank, with no retry).

A :class:`Gate` listens on the view's public port and relays each connection to the SDK's
server on a loopback port, byte for byte, except for two things:

- **the handshake**: the client's ``Sec-WebSocket-Protocol`` offer is answered with the
  first of :data:`SUBPROTOCOLS` it names (the SDK is offered ``foxglove.sdk.v1``); an offer
  naming neither is refused with 400, as the SDK would. Extension offers
  (``permessage-deflate``) are not passed on: the frames stay readable (the SDK's server
  0.30.x negotiates none anyway);
- **a refused subscription**: when the server answers a subscription with
  ``Unknown channel ID: N`` for a channel it has advertised to this client, the gate
  sends that subscription (same id) again after ``retry_s``, up to ``retries`` times, and
  keeps the error from the client; an unknown channel the server never advertised is
  the client's mistake and the error goes through.

WebSocket frames (RFC 6455) are read only to find their boundaries and to look at the
JSON text frames of those few operations; the relayed bytes are the ones read.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import re
import struct
from dataclasses import dataclass, field

import msgspec

log = logging.getLogger("damn.view")

__all__ = ["SDK_SUBPROTOCOL", "SUBPROTOCOLS", "Gate", "GateStats", "choose_subprotocol"]

SDK_SUBPROTOCOL = "foxglove.sdk.v1"
"""The only name foxglove-sdk's server accepts."""
SUBPROTOCOLS = (SDK_SUBPROTOCOL, "foxglove.websocket.v1")
"""The names of the one protocol the gate accepts, in order of preference."""

_HEAD_LIMIT = 1 << 16  # bytes of an HTTP request or response head, at most
_TEXT, _CLOSE = 0x1, 0x8
_CLOSING_S = 2.0  # after a close frame, how long the other side may take to answer it
_UNKNOWN = re.compile(r"Unknown channel ID: (\d+)")


# -- the JSON operations the gate looks at (every other is relayed unread) -------------


class _Sub(msgspec.Struct):
    id: int
    channelId: int  # the protocol's field names (camelCase)


class _Subscribe(msgspec.Struct, tag_field="op", tag="subscribe"):
    subscriptions: list[_Sub]


class _Unsubscribe(msgspec.Struct, tag_field="op", tag="unsubscribe"):
    subscriptionIds: list[int]


class _Channel(msgspec.Struct):
    id: int


class _Advertise(msgspec.Struct, tag_field="op", tag="advertise"):
    channels: list[_Channel]


class _Unadvertise(msgspec.Struct, tag_field="op", tag="unadvertise"):
    channelIds: list[int]


class _Status(msgspec.Struct, tag_field="op", tag="status"):
    level: int
    message: str


_FROM_CLIENT = msgspec.json.Decoder(_Subscribe | _Unsubscribe)
_FROM_SERVER = msgspec.json.Decoder(_Advertise | _Unadvertise | _Status)
_ENCODE = msgspec.json.Encoder()


# -- the handshake ---------------------------------------------------------------------


def _offered(head: bytes) -> list[str]:
    """The subprotocols a request head offers, in its order (every such header line)."""
    names: list[str] = []
    for line in head.split(b"\r\n")[1:]:
        name, sep, value = line.partition(b":")
        if sep and name.strip().lower() == b"sec-websocket-protocol":
            names += [v.strip() for v in value.decode("latin-1").split(",") if v.strip()]
    return names


def choose_subprotocol(offered: list[str]) -> str | None:
    """The name the gate answers an offer with: the first of :data:`SUBPROTOCOLS` offered."""
    return next((p for p in SUBPROTOCOLS if p in offered), None)


def _with_protocol(head: bytes, protocol: str, *, drop: tuple[bytes, ...] = ()) -> bytes:
    """``head`` (an HTTP head ending in an empty line) with one ``Sec-WebSocket-Protocol``
    header, ``protocol``, in place of any it had, and without the headers named in
    ``drop`` (lower case)."""
    gone = (b"sec-websocket-protocol", *drop)
    lines = [ln for ln in head.split(b"\r\n") if ln.partition(b":")[0].strip().lower() not in gone]
    while lines and not lines[-1]:
        lines.pop()
    return b"\r\n".join([*lines, b"Sec-WebSocket-Protocol: " + protocol.encode()]) + b"\r\n\r\n"


def _bad_request(text: str) -> bytes:
    body = text.encode()
    return (
        b"HTTP/1.1 400 Bad Request\r\nContent-Type: text/plain\r\nConnection: close\r\n"
        + f"Content-Length: {len(body)}\r\n\r\n".encode()
        + body
    )


# -- frames ----------------------------------------------------------------------------


@dataclass
class _Frame:
    raw: bytes  # the frame as read, header included
    first: int  # FIN, RSV1-3, opcode
    mask: bytes  # 4 bytes, or b"" (server to client)
    payload: bytes  # as on the wire (masked when ``mask``)

    @property
    def opcode(self) -> int:
        return self.first & 0x0F

    def text(self) -> bytes | None:
        """The payload of a whole, uncompressed text frame (unmasked), else None."""
        if self.first & 0xF0 != 0x80 or self.opcode != _TEXT:  # FIN only, no RSV bits
            return None
        return _unmask(self.payload, self.mask) if self.mask else self.payload


def _unmask(data: bytes, mask: bytes) -> bytes:
    n = len(data)
    key = (mask * (n // 4 + 1))[:n]
    return (int.from_bytes(data, "big") ^ int.from_bytes(key, "big")).to_bytes(n, "big")


async def _read_frame(reader: asyncio.StreamReader) -> _Frame:
    head = await reader.readexactly(2)
    n = head[1] & 0x7F
    if n == 126:
        ext = await reader.readexactly(2)
        n = struct.unpack("!H", ext)[0]
    elif n == 127:
        ext = await reader.readexactly(8)
        n = struct.unpack("!Q", ext)[0]
    else:
        ext = b""
    mask = await reader.readexactly(4) if head[1] & 0x80 else b""
    payload = await reader.readexactly(n)
    return _Frame(head + ext + mask + payload, head[0], mask, payload)


def _client_text_frame(payload: bytes) -> bytes:
    """A whole text frame from a client (masked, as RFC 6455 requires of clients)."""
    n = len(payload)
    if n < 126:
        head = bytes([0x80 | _TEXT, 0x80 | n])
    elif n < 1 << 16:
        head = bytes([0x80 | _TEXT, 0x80 | 126]) + struct.pack("!H", n)
    else:
        head = bytes([0x80 | _TEXT, 0x80 | 127]) + struct.pack("!Q", n)
    mask = os.urandom(4)
    return head + mask + _unmask(payload, mask)


# -- the relay ---------------------------------------------------------------------------


@dataclass
class GateStats:
    """What a :class:`Gate` did: connections relayed (by subprotocol), refused, and
    subscriptions it sent again."""

    connections: dict[str, int] = field(default_factory=dict)
    refused: int = 0
    resubscribed: int = 0
    given_up: int = 0


@dataclass
class _Session:
    """One client's view of the server's channels, as the frames went by."""

    advertised: set[int] = field(default_factory=set)  # channel ids
    subscribed: dict[int, int] = field(default_factory=dict)  # channel id -> subscription id
    attempts: dict[int, int] = field(default_factory=dict)  # channel id -> subscriptions re-sent
    fragmented: bool = False  # inside a fragmented client message: nothing may be inserted


class Gate:
    """Relays ``host:port`` to the SDK's server at ``127.0.0.1:upstream_port`` (module doc).

    :meth:`start` binds (``port`` 0: any free one; :attr:`port` says which).
    """

    def __init__(
        self,
        upstream_port: int,
        *,
        host: str = "127.0.0.1",
        port: int = 8765,
        retry_s: float = 0.01,
        retries: int = 100,
    ) -> None:
        self.upstream_port = upstream_port
        self.host = host
        self.requested_port = port
        self.retry_s = retry_s
        self.retries = retries
        self.stats = GateStats()
        self._server: asyncio.Server | None = None
        self._writers: set[asyncio.StreamWriter] = set()

    @property
    def port(self) -> int:
        if self._server is None or not self._server.sockets:
            return self.requested_port
        return int(self._server.sockets[0].getsockname()[1])

    async def start(self) -> None:
        """Listen (raises ``OSError`` when the address cannot be bound)."""
        if self._server is None:
            self._server = await asyncio.start_server(
                self._serve, self.host, self.requested_port, limit=_HEAD_LIMIT
            )

    def close(self) -> None:
        """Stop listening and drop every relayed connection."""
        if self._server is not None:
            self._server.close()
            self._server = None
        for w in list(self._writers):
            w.close()

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self._writers.add(writer)
        up_w: asyncio.StreamWriter | None = None
        try:
            head = await reader.readuntil(b"\r\n\r\n")
            chosen = choose_subprotocol(_offered(head))
            if chosen is None:
                self.stats.refused += 1
                writer.write(
                    _bad_request(f"offer one of the subprotocols {', '.join(SUBPROTOCOLS)}")
                )
                await writer.drain()
                return
            up_r, up_w = await asyncio.open_connection(
                "127.0.0.1", self.upstream_port, limit=_HEAD_LIMIT
            )
            self._writers.add(up_w)
            # no extension offer: frames stay uncompressed, so the gate can read them
            up_w.write(_with_protocol(head, SDK_SUBPROTOCOL, drop=(b"sec-websocket-extensions",)))
            answer = await up_r.readuntil(b"\r\n\r\n")
            upgraded = answer.startswith(b"HTTP/1.1 101")
            writer.write(_with_protocol(answer, chosen) if upgraded else answer)
            if not upgraded:
                writer.write(await up_r.read(_HEAD_LIMIT))
                await writer.drain()
                return
            self.stats.connections[chosen] = self.stats.connections.get(chosen, 0) + 1
            session = _Session()
            pumps = [
                asyncio.ensure_future(self._from_client(reader, up_w, session)),
                asyncio.ensure_future(self._from_server(up_r, writer, up_w, session)),
            ]
            try:
                done, _ = await asyncio.wait(pumps, return_when=asyncio.FIRST_COMPLETED)
                if not any(t.exception() for t in done):  # a close frame went by: its answer
                    await asyncio.wait(pumps, timeout=_CLOSING_S)
            finally:
                for p in pumps:
                    p.cancel()
                await asyncio.gather(*pumps, return_exceptions=True)
        except (OSError, asyncio.IncompleteReadError, asyncio.LimitOverrunError) as e:
            log.debug("view gate: connection ended: %r", e)
        finally:
            for w in (writer, up_w):
                if w is not None:
                    self._writers.discard(w)
                    w.close()

    async def _from_client(
        self, reader: asyncio.StreamReader, up: asyncio.StreamWriter, s: _Session
    ) -> None:
        while True:
            frame = await _read_frame(reader)
            if frame.opcode < _CLOSE:  # a data frame (control frames may come between)
                s.fragmented = not frame.first & 0x80
            text = frame.text()
            if text is not None:
                with contextlib.suppress(msgspec.ValidationError, msgspec.DecodeError):
                    op = _FROM_CLIENT.decode(text)
                    if isinstance(op, _Subscribe):
                        s.subscribed.update({x.channelId: x.id for x in op.subscriptions})
                    else:
                        gone = set(op.subscriptionIds)
                        s.subscribed = {c: i for c, i in s.subscribed.items() if i not in gone}
            up.write(frame.raw)
            await up.drain()
            if frame.opcode == _CLOSE:
                return

    async def _from_server(
        self,
        reader: asyncio.StreamReader,
        client: asyncio.StreamWriter,
        up: asyncio.StreamWriter,
        s: _Session,
    ) -> None:
        while True:
            frame = await _read_frame(reader)
            text = frame.text()
            if text is not None and self._retried(text, up, s):
                continue  # a refusal the gate handles: the client never sees it
            client.write(frame.raw)
            await client.drain()
            if frame.opcode == _CLOSE:
                return

    def _retried(self, text: bytes, up: asyncio.StreamWriter, s: _Session) -> bool:
        """Note what ``text`` (a server's JSON message) advertises; True when it is the
        refusal of a subscription to an advertised channel, which is then sent again."""
        try:
            op = _FROM_SERVER.decode(text)
        except (msgspec.ValidationError, msgspec.DecodeError):
            return False
        if isinstance(op, _Advertise):
            s.advertised.update(c.id for c in op.channels)
            return False
        if isinstance(op, _Unadvertise):
            s.advertised.difference_update(op.channelIds)
            for c in op.channelIds:
                s.subscribed.pop(c, None)
            return False
        m = _UNKNOWN.fullmatch(op.message)
        if m is None:
            return False
        channel = int(m.group(1))
        sub = s.subscribed.get(channel)
        if sub is None or channel not in s.advertised:
            return False
        tries = s.attempts.get(channel, 0)
        if tries >= self.retries:
            self.stats.given_up += 1
            log.warning(
                "view gate: channel %d still unknown after %d subscriptions", channel, tries
            )
            return False
        s.attempts[channel] = tries + 1
        self.stats.resubscribed += 1
        asyncio.get_running_loop().call_later(self.retry_s, self._resubscribe, up, s, channel)
        return True

    def _resubscribe(self, up: asyncio.StreamWriter, s: _Session, channel: int) -> None:
        sub = s.subscribed.get(channel)
        if sub is None or channel not in s.advertised or up.is_closing():
            return  # unsubscribed or unadvertised meanwhile
        if s.fragmented:  # a frame cannot go inside a fragmented message: a bit later
            asyncio.get_running_loop().call_later(self.retry_s, self._resubscribe, up, s, channel)
            return
        msg = {"op": "subscribe", "subscriptions": [{"id": sub, "channelId": channel}]}
        up.write(_client_text_frame(_ENCODE.encode(msg)))
