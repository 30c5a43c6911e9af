"""Byte links for device drivers: serial ports, TCP and UDP, all as asyncio objects.

A driver names its link with one string:

- ``"/dev/ttyUSB0"`` (any path): a serial port at ``baudrate``, 8N1, through
  pyserial-asyncio-fast (the ``serial`` extra);
- ``"tcp:HOST:PORT"``: a TCP connection (a FLIR PTU E-series on port 4000,
  a serial-to-Ethernet converter);
- ``"udp:HOST:PORT"``: UDP datagrams to one peer (VISCA over IP on 52381,
  MAVLink), see :func:`open_datagram`.

:func:`open_link` opens any of them as a :class:`ByteLink`: ``write`` (bytes out,
bounded by the link's timeout), ``read`` (the bytes that came, or None after a
timeout: a serial or TCP read returns what the stream has, a UDP read one
datagram), ``discard`` (drop input until the device is quiet) and ``close``. A
link that fails or reaches end of file raises :class:`LinkLost`; opening fails
with a one-line ``ConnectionError`` naming the link, never a traceback from deep
inside the transport. Every timed wait is ``async with asyncio.timeout(...)``,
not ``asyncio.wait_for``: on Python 3.11 that can swallow a cancellation that
arrives together with a result (see :mod:`damn.record`).
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from dataclasses import dataclass, field


class _MissingExtra(ConnectionError):
    """The transport's library is not installed (raised as is, not wrapped)."""


@dataclass(frozen=True, slots=True)
class Link:
    """A parsed link string: ``kind`` is ``serial``, ``tcp`` or ``udp``."""

    kind: str
    target: str  # the device path, or the host
    port: int = 0

    def __str__(self) -> str:
        return self.target if self.kind == "serial" else f"{self.kind}:{self.target}:{self.port}"


def parse_link(link: str) -> Link:
    """Parse a link string (``ValueError`` with the accepted forms when it is not one)."""
    if not isinstance(link, str) or not link:
        raise ValueError(
            f"link must be a device path, 'tcp:HOST:PORT' or 'udp:HOST:PORT', got {link!r}"
        )
    kind, _, rest = link.partition(":")
    if kind in ("tcp", "udp"):
        host, _, port = rest.rpartition(":")
        if not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise ValueError(f"link {link!r}: expected '{kind}:HOST:PORT' with a port in 1..65535")
        return Link(kind, host, int(port))
    if link.startswith("/") or link.startswith("COM"):
        return Link("serial", link)
    raise ValueError(
        f"link must be a device path, 'tcp:HOST:PORT' or 'udp:HOST:PORT', got {link!r}"
    )


class LinkLost(ConnectionError):
    """The link failed or reached end of file (the message says which)."""


def _lost(e: BaseException) -> LinkLost:
    return LinkLost(str(e) or type(e).__name__)


class ByteLink:
    """Bytes to and from one device: the same four calls for serial, TCP and UDP."""

    link: Link

    async def write(self, data: bytes) -> None:
        """Send ``data``; ``TimeoutError`` when the device does not take it within the
        link's timeout (flow control), :class:`LinkLost` when the link failed."""
        raise NotImplementedError

    async def read(self, timeout: float) -> bytes | None:
        """The next bytes (a UDP link: the next datagram), or None after ``timeout``
        seconds (at once when ``timeout <= 0``); :class:`LinkLost` when the link failed."""
        raise NotImplementedError

    async def discard(self, quiet: float, limit: float) -> None:
        """Drop input until none arrives for ``quiet`` seconds, for at most ``limit``
        seconds (late replies must not answer the next request)."""
        end = time.monotonic() + limit
        while time.monotonic() < end:
            if await self.read(quiet) is None:
                return

    async def close(self) -> None:
        """Close the link (bounded by its timeout; safe to call twice)."""
        raise NotImplementedError


class StreamLink(ByteLink):
    """A serial or TCP link: an asyncio stream pair."""

    def __init__(
        self,
        link: Link,
        reader: asyncio.StreamReader,
        writer: asyncio.StreamWriter,
        timeout: float,
    ) -> None:
        self.link = link
        self.reader = reader
        self.writer = writer
        self.timeout = timeout  # s, for a write's drain and for close
        self._closed = False

    async def write(self, data: bytes) -> None:
        try:
            self.writer.write(data)
            async with asyncio.timeout(self.timeout):
                await self.writer.drain()
        except TimeoutError:
            raise
        except (OSError, RuntimeError) as e:  # RuntimeError: written after close
            raise _lost(e) from None

    async def read(self, timeout: float) -> bytes | None:
        if timeout <= 0:
            return None
        try:
            async with asyncio.timeout(timeout):
                data = await self.reader.read(512)
        except TimeoutError:
            return None
        except (OSError, RuntimeError) as e:
            raise _lost(e) from None
        if not data:
            raise LinkLost("end of file")
        return data

    async def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        with contextlib.suppress(Exception):
            async with asyncio.timeout(self.timeout):
                await self.writer.drain()
        self.writer.close()
        with contextlib.suppress(Exception):
            async with asyncio.timeout(self.timeout):
                await self.writer.wait_closed()


async def open_stream(
    link: str | Link, *, baudrate: int = 9600, timeout: float = 3.0
) -> StreamLink:
    """Open a serial or TCP link (``timeout`` s to connect, then per write and on close)."""
    lk = parse_link(link) if isinstance(link, str) else link
    try:
        async with asyncio.timeout(timeout):
            if lk.kind == "tcp":
                reader, writer = await asyncio.open_connection(lk.target, lk.port)
                return StreamLink(lk, reader, writer, timeout)
            if lk.kind == "serial":
                try:
                    import serial_asyncio_fast
                except ImportError as e:  # pragma: no cover - depends on the install
                    raise _MissingExtra(
                        "serial links need pyserial-asyncio-fast: pip install 'damn[serial]'"
                    ) from e
                reader, writer = await serial_asyncio_fast.open_serial_connection(
                    url=lk.target, baudrate=baudrate
                )
                return StreamLink(lk, reader, writer, timeout)
    except _MissingExtra:
        raise
    except (OSError, TimeoutError, ValueError) as e:  # ConnectionRefusedError is an OSError
        raise ConnectionError(f"cannot open {lk}: {e or type(e).__name__}") from e
    raise ValueError(f"link {lk} is not a stream link (serial or tcp)")


@dataclass
class _Inbox(asyncio.DatagramProtocol):
    queue: asyncio.Queue[bytes] = field(default_factory=lambda: asyncio.Queue(maxsize=256))
    errors: int = 0

    def datagram_received(self, data: bytes, addr: object) -> None:
        if self.queue.full():
            self.queue.get_nowait()  # keep the newest
        self.queue.put_nowait(data)

    def error_received(self, exc: Exception) -> None:
        self.errors += 1


class DatagramLink(ByteLink):
    """A UDP link to one peer: :meth:`send` never blocks, :meth:`read` gives one datagram."""

    def __init__(self, link: Link, transport: asyncio.DatagramTransport, inbox: _Inbox) -> None:
        self.link = link
        self.transport = transport
        self.inbox = inbox

    def send(self, data: bytes) -> None:
        """Send one datagram now (:class:`LinkLost` when the socket is gone)."""
        try:
            self.transport.sendto(data)
        except (OSError, RuntimeError) as e:
            raise _lost(e) from None

    async def write(self, data: bytes) -> None:
        self.send(data)

    async def read(self, timeout: float) -> bytes | None:
        if timeout <= 0:
            return None
        try:
            async with asyncio.timeout(timeout):
                return await self.inbox.queue.get()
        except TimeoutError:
            return None

    def drain(self) -> list[bytes]:
        """Every datagram received and not read yet."""
        out = []
        while not self.inbox.queue.empty():
            out.append(self.inbox.queue.get_nowait())
        return out

    async def close(self) -> None:
        self.transport.close()


async def open_datagram(link: str | Link, *, local_port: int = 0) -> DatagramLink:
    """Open a UDP link (``udp:HOST:PORT``) from ``local_port`` (0: any free port)."""
    lk = parse_link(link) if isinstance(link, str) else link
    if lk.kind != "udp":
        raise ValueError(f"link {lk} is not a udp link")
    loop = asyncio.get_running_loop()
    try:
        transport, inbox = await loop.create_datagram_endpoint(
            _Inbox,
            local_addr=("0.0.0.0", local_port) if local_port else None,
            remote_addr=(lk.target, lk.port),
        )
    except OSError as e:
        raise ConnectionError(f"cannot open {lk}: {e}") from e
    return DatagramLink(lk, transport, inbox)


async def open_link(
    link: str | Link, *, baudrate: int = 9600, timeout: float = 3.0, local_port: int = 0
) -> ByteLink:
    """Open any link as a :class:`ByteLink`: ``baudrate`` for serial, ``timeout`` (s)
    for serial and TCP, ``local_port`` for UDP."""
    lk = parse_link(link) if isinstance(link, str) else link
    if lk.kind == "udp":
        return await open_datagram(lk, local_port=local_port)
    return await open_stream(lk, baudrate=baudrate, timeout=timeout)
