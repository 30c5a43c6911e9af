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

import math
import time
from collections import deque
from dataclasses import dataclass
from typing import ClassVar, Literal

from bridges.drivers.head_base import PollingHeadDriver, positive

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


class PelcoDDriver(PollingHeadDriver):
    """A Pelco-D head with absolute positioning and position queries, as a :class:`HeadDriver`.

    See the module docstring for the protocol and the parameters.
    """

    protocol: ClassVar[str] = "Pelco-D"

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
        super().__init__(
            link=link,
            kinds=("serial", "udp"),
            baudrate=baudrate,
            poll_hz=poll_hz,
            timeout_s=timeout_s,
        )
        if not isinstance(address, int) or not 1 <= address <= 255:
            raise ValueError(f"address must be an int in 1..255, got {address!r}")
        if tilt_encoding not in TILT_ENCODINGS:
            raise ValueError(
                f"tilt_encoding must be one of {', '.join(TILT_ENCODINGS)}, got {tilt_encoding!r}"
            )
        self.resend_s = None if resend_s is None else positive("resend_s", resend_s)
        self.address = address
        self.device = f"Pelco-D address {address} on {self.link}"
        self.pan_clockwise = bool(pan_clockwise)
        self.tilt_encoding: TiltEncoding = tilt_encoding
        self.stop_on_close = stop_on_close
        self._decoder = FrameDecoder()
        self._items: deque[Frame | Ack] = deque()
        self._written: list[int | None] = [None, None]  # wire values per axis
        self._written_at = [0.0, 0.0]  # time.monotonic() of each axis's last write
        self.acks = 0
        self.foreign = 0
        self.out_of_range = 0

    # ------------------------------------------------------------------ the hooks

    async def write_target(self, pan: float, tilt: float) -> None:
        """Set-pan / set-tilt for an axis whose wire value changed, or every ``resend_s``."""
        now = time.monotonic()
        values = (
            pan_to_wire(pan, self.pan_clockwise),
            tilt_to_wire(tilt, self.tilt_encoding),
        )
        for axis, (encode, value) in enumerate(
            zip((encode_set_pan, encode_set_tilt), values, strict=True)
        ):
            due = self.resend_s is not None and now - self._written_at[axis] >= self.resend_s
            if self._written[axis] == value and not due:
                continue
            await self.port.write(encode(self.address, value))
            self.sent += 1
            self._written[axis] = value
            self._written_at[axis] = now

    async def query_state(self) -> tuple[float, float]:
        """Query pan, then tilt, each answered within ``timeout_s``."""
        await self.port.write(encode_query_pan(self.address))
        pan_value = await self._await_reply(PAN_REPLY)
        await self.port.write(encode_query_tilt(self.address))
        tilt_value = await self._await_reply(TILT_REPLY)
        return (
            wire_to_pan(pan_value, self.pan_clockwise),
            wire_to_tilt(tilt_value, self.tilt_encoding),
        )

    async def on_close(self) -> None:
        """The all-zero command: the head stops and holds."""
        if self.stop_on_close:
            await self.port.write(encode_stop(self.address))

    def extra_info(self) -> dict[str, int | str]:
        """The address and the frame accounting."""
        return {
            "address": self.address,
            "acks": self.acks,
            "foreign": self.foreign,
            "malformed": self._decoder.malformed + self.out_of_range,
            "garbage_bytes": self._decoder.garbage_bytes,
        }

    # ------------------------------------------------------------------ replies

    async def _await_reply(self, cmd2: int) -> int:
        """The value of the next answer with this cmd2; :class:`NoReply` after ``timeout_s``."""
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
                    self.heard()
                    if item.cmd2 == cmd2:
                        return item.value
                    # an answer to another query (late, or zoom/focus): not this one
                else:
                    self.foreign += 1  # a command frame from another controller
            data = await self.port.read(deadline - time.monotonic())
            if data is None:
                self.no_reply()
            self._items.extend(self._decoder.feed(data))
