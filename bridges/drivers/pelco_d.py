"""The Pelco-D driver: absolute pan and tilt with position queries, over RS-485 or UDP.

Protocol (``/work/shared/design/wave2.md`` C.2). Every message is a 7-byte frame::

    0xFF  address  cmd1  cmd2  data1  data2  checksum

with ``address`` 1..255 and ``checksum = (address + cmd1 + cmd2 + data1 + data2)
mod 256`` (every byte but the sync byte). The extended commands used here (cmd1 = 0):

- ``0x4B`` set pan, ``0x4D`` set tilt: ``data1 * 256 + data2`` = the absolute
  angle in hundredths of a degree, 0..35999;
- ``0x51`` query pan, ``0x53`` query tilt; the head answers with a 7-byte frame
  with cmd2 ``0x59`` (pan) or ``0x5B`` (tilt) and the angle in the data bytes;
- the all-zero command (cmd1 = cmd2 = data = 0) stops pan and tilt (sent by
  :meth:`PelcoDDriver.close`: the head holds where it is).

Some heads also answer commands with the 4-byte general reply ``0xFF address
alarm checksum`` (checksum = address + alarm mod 256): accepted and skipped
(counted in ``acks``). Pelco-D has no error reply, so ``errors`` stays 0.

Angles. damn's pan is positive LEFT (counter-clockwise seen from above), tilt
positive DOWN. Most heads count pan clockwise seen from above
(``pan_clockwise = True``): wire = ``(-pan_deg * 100) mod 36000``; with
``pan_clockwise = False``, wire = ``(pan_deg * 100) mod 36000``. The tilt sign
is vendor specific (``tilt_encoding``):

- ``"down_positive"``: looking down by d degrees is ``100 d``, looking up by u
  degrees is ``36000 - 100 u`` (pyptzcontroller's convention);
- ``"up_positive"``: the reverse, up by u is ``100 u`` and down by d is ``36000 - 100 d``.

A reply above 18000 is read as the negative side (``value - 36000``).

Operation. At ``poll_hz`` the driver writes the set-pan / set-tilt frame of an
axis whose newest target, in wire units, differs from the last one written (and
again every ``resend_s``, as heads do not acknowledge them and an RS-485 byte can
be lost), then queries pan and then tilt, each waiting up to ``timeout_s`` for
its answer. Every received byte string is checked (sync, address, checksum,
value range); garbage is skipped by scanning for the next 0xFF and counted once
per run of bad bytes in ``malformed``; frames for other addresses on a shared
bus are counted in ``foreign`` and skipped. A query without an answer counts in
``timeouts`` and shows as ``no reply for N s`` in ``HeadState.fault``. Only the
targets given to :meth:`PelcoDDriver.send` are ever written. ``open()`` raises
``ConnectionError`` when the head does not answer the first two queries (heads
without position queries are not supported).

Parameters: ``link`` (serial device path, or ``udp:HOST:PORT`` for a
serial-to-UDP converter), ``baudrate`` (9600; many Pelco heads ship at 2400,
set the head's DIP switches and this to the same value), ``address`` (1),
``pan_clockwise`` (True), ``tilt_encoding`` (``"down_positive"``), ``poll_hz``
(10), ``timeout_s`` (1.0, per reply), ``resend_s`` (1.0; None: only on change),
``stop_on_close`` (True).
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections import deque
from dataclasses import dataclass
from typing import Any, Literal, NoReturn

from bridges.drivers.head_base import HeadDriverBase
from bridges.drivers.links import ByteLink, LinkLost, open_link, parse_link

SYNC = 0xFF
SET_PAN = 0x4B
SET_TILT = 0x4D
QUERY_PAN = 0x51
QUERY_TILT = 0x53
PAN_REPLY = 0x59
TILT_REPLY = 0x5B
REPLY_CMDS = frozenset({PAN_REPLY, TILT_REPLY, 0x5D, 0x63})
"""cmd2 of the extended query answers (pan, tilt, zoom, focus)."""
FULL_TURN = 36000  # hundredths of a degree

TiltEncoding = Literal["down_positive", "up_positive"]
TILT_ENCODINGS: tuple[TiltEncoding, ...] = ("down_positive", "up_positive")


# ---------------------------------------------------------------------- codec (pure)


def checksum(body: bytes | bytearray) -> int:
    """The Pelco-D checksum of the bytes after the sync byte (address..data2)."""
    return sum(body) & 0xFF


def encode_frame(address: int, cmd1: int, cmd2: int, data1: int, data2: int) -> bytes:
    """One 7-byte frame."""
    if not 1 <= address <= 255:
        raise ValueError(f"address must be in 1..255, got {address!r}")
    body = bytes((address, cmd1, cmd2, data1, data2))
    return bytes((SYNC,)) + body + bytes((checksum(body),))


def _encode_value(address: int, cmd2: int, value: int) -> bytes:
    if not 0 <= value < FULL_TURN:
        raise ValueError(f"value must be in 0..35999 hundredths of a degree, got {value!r}")
    return encode_frame(address, 0, cmd2, value >> 8, value & 0xFF)


def encode_set_pan(address: int, value: int) -> bytes:
    """Absolute pan to ``value`` hundredths of a degree (the head's own convention)."""
    return _encode_value(address, SET_PAN, value)


def encode_set_tilt(address: int, value: int) -> bytes:
    """Absolute tilt to ``value`` hundredths of a degree (the head's own convention)."""
    return _encode_value(address, SET_TILT, value)


def encode_query_pan(address: int) -> bytes:
    return encode_frame(address, 0, QUERY_PAN, 0, 0)


def encode_query_tilt(address: int) -> bytes:
    return encode_frame(address, 0, QUERY_TILT, 0, 0)


def encode_stop(address: int) -> bytes:
    """The all-zero command: stop pan and tilt."""
    return encode_frame(address, 0, 0, 0, 0)


@dataclass(frozen=True, slots=True)
class Frame:
    """A checked 7-byte frame."""

    address: int
    cmd1: int
    cmd2: int
    data1: int
    data2: int

    @property
    def value(self) -> int:
        return self.data1 * 256 + self.data2


@dataclass(frozen=True, slots=True)
class Ack:
    """A checked 4-byte general reply."""

    address: int
    alarm: int


def decode_frame(data: bytes) -> Frame:
    """A 7-byte frame; ``ValueError`` when the length, sync or checksum is wrong."""
    if len(data) != 7:
        raise ValueError(f"a Pelco-D frame has 7 bytes, got {len(data)}")
    if data[0] != SYNC:
        raise ValueError(f"bad sync byte 0x{data[0]:02X}")
    if checksum(data[1:6]) != data[6]:
        raise ValueError(f"bad checksum 0x{data[6]:02X}, expected 0x{checksum(data[1:6]):02X}")
    return Frame(data[1], data[2], data[3], data[4], data[5])


class FrameDecoder:
    """Splits a byte stream into :class:`Frame` and :class:`Ack` items, skipping garbage.

    :meth:`feed` never raises. ``malformed`` counts runs of discarded bytes (a
    run ends at the next good frame), ``garbage_bytes`` the bytes discarded.
    """

    def __init__(self) -> None:
        self.buf = bytearray()
        self.malformed = 0
        self.garbage_bytes = 0
        self._clean = True

    def _discard(self, n: int) -> None:
        if n <= 0:
            return
        del self.buf[:n]
        self.garbage_bytes += n
        if self._clean:
            self.malformed += 1
            self._clean = False

    def feed(self, data: bytes) -> list[Frame | Ack]:
        """Add bytes; return the complete items found, in order."""
        self.buf += data
        out: list[Frame | Ack] = []
        buf = self.buf
        while buf:
            start = buf.find(SYNC)
            if start < 0:
                self._discard(len(buf))
                break
            self._discard(start)
            if len(buf) < 4:
                break
            frame_ok = len(buf) >= 7 and checksum(buf[1:6]) == buf[6]
            ack_ok = buf[3] == (buf[1] + buf[2]) & 0xFF
            if not frame_ok and len(buf) < 7 and (not ack_ok or _reply_start(buf)):
                break  # wait: possibly a 7-byte frame still arriving
            if frame_ok:
                out.append(Frame(buf[1], buf[2], buf[3], buf[4], buf[5]))
                del buf[:7]
            elif ack_ok:
                out.append(Ack(buf[1], buf[2]))
                del buf[:4]
            else:
                self._discard(1)  # a bad frame: resynchronise on the next 0xFF
                continue
            self._clean = True
        return out


def _reply_start(buf: bytearray) -> bool:
    """The first 4 bytes look like the start of a query answer (cmd1 0, reply cmd2)."""
    return buf[2] == 0 and buf[3] in REPLY_CMDS


def _signed(value: int) -> int:
    """Hundredths in 0..35999 -> -17999..18000 (above 18000: the negative side)."""
    return value - FULL_TURN if value > FULL_TURN // 2 else value


def pan_to_wire(pan: float, clockwise: bool = True) -> int:
    """The set-pan value for a damn pan (rad, positive left)."""
    cdeg = round(math.degrees(pan) * 100.0)
    return (-cdeg if clockwise else cdeg) % FULL_TURN


def wire_to_pan(value: int, clockwise: bool = True) -> float:
    """The damn pan (rad, positive left, in [-pi, pi]) of a pan reply value."""
    cdeg = _signed(value)
    return math.radians((-cdeg if clockwise else cdeg) / 100.0)


def tilt_to_wire(tilt: float, encoding: TiltEncoding = "down_positive") -> int:
    """The set-tilt value for a damn tilt (rad, positive down)."""
    cdeg = round(math.degrees(tilt) * 100.0)
    return (cdeg if encoding == "down_positive" else -cdeg) % FULL_TURN


def wire_to_tilt(value: int, encoding: TiltEncoding = "down_positive") -> float:
    """The damn tilt (rad, positive down) of a tilt reply value."""
    cdeg = _signed(value)
    return math.radians((cdeg if encoding == "down_positive" else -cdeg) / 100.0)


# ---------------------------------------------------------------------- driver


class _Timeout(Exception):
    pass


class PelcoDDriver(HeadDriverBase):
    """A Pelco-D head with absolute positioning and position queries, as a :class:`HeadDriver`.

    See the module docstring for the protocol and the parameters.
    """

    def __init__(
        self,
        *,
        link: str,
        baudrate: int = 9600,
        address: int = 1,
        pan_clockwise: bool = True,
        tilt_encoding: TiltEncoding = "down_positive",
        poll_hz: float = 10.0,
        timeout_s: float = 1.0,
        resend_s: float | None = 1.0,
        stop_on_close: bool = True,
    ) -> None:
        self.link = parse_link(link)
        if self.link.kind not in ("serial", "udp"):
            raise ValueError(f"link must be a serial device or 'udp:HOST:PORT', got {link!r}")
        if not isinstance(baudrate, int) or baudrate <= 0:
            raise ValueError(f"baudrate must be a positive int, got {baudrate!r}")
        if not isinstance(address, int) or not 1 <= address <= 255:
            raise ValueError(f"address must be an int in 1..255, got {address!r}")
        if tilt_encoding not in TILT_ENCODINGS:
            raise ValueError(
                f"tilt_encoding must be one of {', '.join(TILT_ENCODINGS)}, got {tilt_encoding!r}"
            )
        if not (math.isfinite(poll_hz) and poll_hz > 0):
            raise ValueError(f"poll_hz must be > 0, got {poll_hz!r}")
        if not (math.isfinite(timeout_s) and timeout_s > 0):
            raise ValueError(f"timeout_s must be > 0, got {timeout_s!r}")
        if resend_s is not None and not (math.isfinite(resend_s) and resend_s > 0):
            raise ValueError(f"resend_s must be > 0 (or None), got {resend_s!r}")
        self.baudrate = baudrate
        self.address = address
        self.pan_clockwise = bool(pan_clockwise)
        self.tilt_encoding: TiltEncoding = tilt_encoding
        self.period_s = 1.0 / poll_hz
        self.timeout_s = float(timeout_s)
        self.resend_s = resend_s
        self.stop_on_close = stop_on_close

        super().__init__()
        self._port: ByteLink | None = None
        self._decoder = FrameDecoder()
        self._items: deque[Frame | Ack] = deque()
        self._target: tuple[float, float] | None = None
        self._written: list[int | None] = [None, None]
        self._written_at = [0.0, 0.0]
        self._silent = False
        self._last_reply = 0.0
        self._link_fault = ""
        self._last_meas: tuple[float, float, float] | None = None  # monotonic s, pan, tilt
        self.replies = 0
        self.acks = 0
        self.foreign = 0
        self.timeouts = 0
        self.errors = 0
        self.sent = 0
        self.out_of_range = 0

    # ------------------------------------------------------------------ HeadDriver

    async def open(self, bridge: Any) -> None:
        """Open the link, query pan and tilt once, start the poll task.

        ``ConnectionError`` when the link cannot be opened or the head does not
        answer within ``timeout_s``.
        """
        self._bridge = bridge
        try:
            self._port = await open_link(
                self.link, baudrate=self.baudrate, timeout=max(self.timeout_s, 1.0)
            )
        except OSError as e:
            if type(e) is ConnectionError:  # already one line naming the link
                raise
            raise ConnectionError(f"cannot open {self.link}: {e}") from e
        try:
            await self._query()
        except (_Timeout, TimeoutError, LinkLost) as e:
            await self._close_port()
            what = str(e) if isinstance(e, LinkLost) else "no position reply"
            raise ConnectionError(
                f"Pelco-D address {self.address} on {self.link}: {what} within {self.timeout_s:g} s"
            ) from None
        except BaseException:
            await self._close_port()
            raise
        bridge.log.info("Pelco-D address %d on %s answers", self.address, self.link)
        self._start(self._run(), "pelco-d")

    def send(self, pan: float, tilt: float, now_ns: int) -> None:
        """Queue the newest target (rad, damn frame); the poll task writes it."""
        if math.isfinite(pan) and math.isfinite(tilt):
            self._target = (pan, tilt)

    async def close(self) -> None:
        """Stop the poll task, send the stop command (the head holds), close the link."""
        await self._stop()
        handed_over = self._handed_over
        if self._port is not None and self.stop_on_close and not handed_over:
            with contextlib.suppress(LinkLost, TimeoutError):
                await self._port.write(encode_stop(self.address))
        await self._close_port()

    def info(self) -> dict[str, int | str]:
        """Counters."""
        return {
            "link": str(self.link),
            "address": self.address,
            "replies": self.replies,
            "acks": self.acks,
            "foreign": self.foreign,
            "malformed": self._decoder.malformed + self.out_of_range,
            "garbage_bytes": self._decoder.garbage_bytes,
            "timeouts": self.timeouts,
            "errors": self.errors,
            "sent": self.sent,
            "fault": self._fault(),
        }

    # ------------------------------------------------------------------ the poll task

    async def _run(self) -> None:
        next_t = time.monotonic()
        while True:
            period = self.period_s
            try:
                await self._write_target()
                await self._query()
            except (_Timeout, TimeoutError):
                self._publish_fault()
            except LinkLost as e:
                self._link_fault = f"link lost: {e}"
                self._publish_fault()
                period = max(period, 1.0)
            next_t += period
            delay = next_t - time.monotonic()
            if delay < 0:
                next_t, delay = time.monotonic(), 0.0
            await asyncio.sleep(delay)

    async def _write_target(self) -> None:
        if self._target is None or self._port is None or self._link_fault:
            return  # never a position the bridge did not ask for
        now = time.monotonic()
        values = (
            pan_to_wire(self._target[0], self.pan_clockwise),
            tilt_to_wire(self._target[1], self.tilt_encoding),
        )
        for axis, (encode, value) in enumerate(
            zip((encode_set_pan, encode_set_tilt), values, strict=True)
        ):
            due = self.resend_s is not None and now - self._written_at[axis] >= self.resend_s
            if self._written[axis] == value and not due:
                continue
            await self._port.write(encode(self.address, value))
            self.sent += 1
            self._written[axis] = value
            self._written_at[axis] = now

    async def _query(self) -> None:
        assert self._port is not None
        await self._port.write(encode_query_pan(self.address))
        pan_value = await self._await_reply(PAN_REPLY)
        await self._port.write(encode_query_tilt(self.address))
        tilt_value = await self._await_reply(TILT_REPLY)
        pan = wire_to_pan(pan_value, self.pan_clockwise)
        tilt = wire_to_tilt(tilt_value, self.tilt_encoding)
        now = time.monotonic()
        pan_rate = tilt_rate = 0.0
        if self._last_meas is not None and now > self._last_meas[0]:
            dt = now - self._last_meas[0]
            dpan = math.remainder(pan - self._last_meas[1], math.tau)
            pan_rate, tilt_rate = dpan / dt, (tilt - self._last_meas[2]) / dt
        self._last_meas = (now, pan, tilt)
        self._publish(pan, tilt, pan_rate, tilt_rate)

    async def _await_reply(self, cmd2: int) -> int:
        """The value of the next answer with this cmd2; ``_Timeout`` after ``timeout_s``."""
        assert self._port is not None
        deadline = time.monotonic() + self.timeout_s
        while True:
            while self._items:
                item = self._items.popleft()
                if item.address != self.address:
                    self.foreign += 1
                elif isinstance(item, Ack):
                    self.acks += 1
                elif item.cmd1 == 0 and item.cmd2 in REPLY_CMDS:
                    if not 0 <= item.value < FULL_TURN:
                        self.out_of_range += 1
                        continue
                    self.replies += 1
                    self._silent = False
                    self._last_reply = time.monotonic()
                    if item.cmd2 == cmd2:
                        return item.value
                    # an answer to another query (late, or zoom/focus): not this one
                else:
                    self.foreign += 1  # a command frame from another controller
            data = await self._port.read(deadline - time.monotonic())
            if data is None:
                self._timed_out()
            self._items.extend(self._decoder.feed(data))

    def _timed_out(self) -> NoReturn:
        self.timeouts += 1
        if not self._silent:
            self._silent = True
            if self.replies == 0:
                self._last_reply = time.monotonic() - self.timeout_s
        raise _Timeout

    # ------------------------------------------------------------------ state

    def _fault(self) -> str:
        if self._link_fault:
            return self._link_fault
        if self._silent:
            return f"no reply for {time.monotonic() - self._last_reply:.1f} s"
        return ""

    def _publish(self, pan: float, tilt: float, pan_rate: float, tilt_rate: float) -> None:
        self._report(pan, tilt, pan_rate, tilt_rate, self._fault())

    def _publish_fault(self) -> None:
        if self._last_meas is not None:
            self._publish(self._last_meas[1], self._last_meas[2], 0.0, 0.0)

    async def _close_port(self) -> None:
        port, self._port = self._port, None
        if port is not None:
            await port.close()
