"""Byte links for device drivers: serial ports, TCP and UDP, all as asyncio objects.

A driver names its link with one string:

- ``"/dev/ttyUSB0"`` (any path): a serial port at ``baudrate``, 8N1, through
  pyserial-asyncio-fast (the ``serial`` extra);
- ``"tcp:HOST:PORT"``: a TCP connection (a FLIR PTU E-series on port 4000,
  a serial-to-Ethernet converter);
- ``"udp:HOST:PORT"``: UDP datagrams to one peer (VISCA over IP on 52381,
  MAVLink), see :func:`open_datagram`.

Stream links (serial, TCP) give an ``(asyncio.StreamReader, asyncio.StreamWriter)``
pair; :func:`open_stream` fails with a one-line ``ConnectionError`` naming the
link, never a traceback from deep inside the transport.
"""

from __future__ import annotations

import asyncio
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


async def open_stream(
    link: str | Link, *, baudrate: int = 9600, timeout: float = 3.0
) -> tuple[asyncio.StreamReader, asyncio.StreamWriter]:
    """Open a serial or TCP link as asyncio streams."""
    lk = parse_link(link) if isinstance(link, str) else link
    try:
        if lk.kind == "tcp":
            return await asyncio.wait_for(asyncio.open_connection(lk.target, lk.port), timeout)
        if lk.kind == "serial":
            try:
                import serial_asyncio_fast
            except ImportError as e:  # pragma: no cover - depends on the install
                raise _MissingExtra(
                    "serial links need pyserial-asyncio-fast: pip install 'damn[serial]'"
                ) from e
            return await asyncio.wait_for(
                serial_asyncio_fast.open_serial_connection(url=lk.target, baudrate=baudrate),
                timeout,
            )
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


class Datagram:
    """A UDP link to one peer: :meth:`send` never blocks, :meth:`recv` waits with a timeout."""

    def __init__(self, transport: asyncio.DatagramTransport, inbox: _Inbox) -> None:
        self.transport = transport
        self.inbox = inbox

    def send(self, data: bytes) -> None:
        self.transport.sendto(data)

    async def recv(self, timeout: float) -> bytes | None:
        """The next datagram, or None after ``timeout`` seconds."""
        try:  # asyncio.timeout, not wait_for: that can swallow a cancellation (damn.record)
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

    def close(self) -> None:
        self.transport.close()


async def open_datagram(link: str | Link, *, local_port: int = 0) -> Datagram:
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
    return Datagram(transport, inbox)
