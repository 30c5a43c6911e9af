"""The VISCA driver: a Sony VISCA pan-tilt head, over a serial line or over IP (UDP 52381).

The frames, replies and VISCA-over-IP header are in :mod:`bridges.drivers.visca_codec`.

Links (:func:`bridges.drivers.links.parse_link`):

- a serial path (``/dev/ttyUSB0``): raw frames, each ending with ``0xFF``, at
  ``baudrate`` (9600, 8N1). ``tcp:HOST:PORT`` is treated the same way (raw
  VISCA on TCP, e.g. a serial-to-Ethernet converter);
- ``udp:HOST:52381``: Sony VISCA over IP. Each datagram starts with an
  8-byte big-endian header: payload type (``0x0100`` command, ``0x0110``
  inquiry, ``0x0111`` reply, ``0x0200`` control, ``0x0201`` control reply),
  payload length (2 bytes) and a sequence number (4 bytes). The driver resets
  the sequence at start (control payload ``0x01``, the datagram
  ``02 00 00 01 00 00 00 01 01`` as the visca-over-ip library sends it),
  numbers every request from 1, matches replies by sequence number, and resends
  a request that gets no answer within ``reply_timeout_s`` (100 ms) up to
  ``retries`` times with the same number.

Units and signs. Device positions are counts; how many per degree is model
specific, hence ``pan_counts_per_deg`` and ``tilt_counts_per_deg``. The
defaults are from the Sony EVI-D70 position table (pan -170..+170 deg =
0xF725..0x08DB, so 2267/170 = 13.34 counts/deg; tilt -30..+90 deg =
0xFE70..0x04B0, so 1200/90 = 13.33 counts/deg); other models differ, read
the pan-tilt position table of your camera's technical manual. On Sony heads
pan counts grow to the RIGHT and tilt counts UP, while damn's pan is positive
LEFT and tilt positive DOWN, hence ``pan_sign = tilt_sign = -1``::

    counts = round(sign * degrees(angle) * counts_per_deg)
    angle  = sign * radians(counts / counts_per_deg)

Behavior. :meth:`ViscaDriver.open` checks that the head answers (the IP
sequence reset, then one pan-tilt inquiry answered with a position) within
``timeout_s``, else ``ConnectionError``. One task then, at ``rate_hz``,
writes the newest target when it differs from the last one the head
acknowledged (and only then: no position is ever sent that :meth:`send` did
not ask for) and asks for the position. Garbage, unparseable and wrong-length
replies are counted (``malformed``) and skipped, resynchronising on the
``0xFF`` terminator and the reply header byte; error replies are counted
(``errors``) and reported in ``HeadState.fault`` ("device error: syntax");
after ``fault_after_s`` without any valid reply the fault reads "no valid
reply for 1.2 s" (and the last measured angles are republished with it).
Close leaves the head holding where it is (``on_close="hold"``) or sends it
home (``"home"``), unless the bridge handed over to a replacement.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from typing import TYPE_CHECKING, Any, Literal, Protocol

from bridges.drivers.head_base import HeadDriverBase
from bridges.drivers.links import (
    ByteLink,
    DatagramLink,
    Link,
    open_datagram,
    open_stream,
    parse_link,
)
from bridges.drivers.visca_codec import (
    CONTROL_ERR_MESSAGE,
    CONTROL_ERR_SEQUENCE,
    CONTROL_RESET,
    EVI_D70_PAN_COUNTS_PER_DEG,
    EVI_D70_TILT_COUNTS_PER_DEG,
    PAN_SPEED_MAX,
    PT_COMMAND,
    PT_CONTROL_REPLY,
    PT_INQUIRY,
    PT_REPLY,
    SEQUENCE_RESET,
    TILT_SPEED_MAX,
    Framer,
    Reply,
    angle_to_counts,
    check_address,
    counts_to_angle,
    decode_ip,
    decode_reply,
    encode_absolute,
    encode_home,
    encode_inquiry,
    encode_ip,
)
from damn.messages import PanTiltCommand

if TYPE_CHECKING:
    from collections.abc import Iterable

log = logging.getLogger("damn.bridge.visca")

RETRY_NEXT_CYCLE = frozenset({0x03, 0x05})
"""Errors after which the same target is written again on the next cycle."""
ERROR_RETRY_S = 1.0
"""After any other error reply, the same target is written again no sooner than this."""

# --------------------------------------------------------------------------- transports


class Replies(Protocol):
    """What a channel needs of its driver: the reply timing, and where replies go
    (decoded and accounted for, matched to the request in flight)."""

    address: int
    reply_timeout_s: float
    retries: int

    def decoded(self, raw: bytes) -> Reply | None:
        """Decode and account for one reply frame; None when malformed or not for us."""
        ...

    def answers(self, r: Reply, inquiry: bool) -> bool:
        """Whether ``r`` answers the request in flight."""
        ...

    def control_reply(self, counted: bool) -> None:
        """A valid VISCA-over-IP control reply came (``counted``: in ``replies``)."""
        ...

    def count(self, malformed: int = 0, stale: int = 0) -> None:
        """Count malformed input and stale replies (for another sequence number)."""
        ...


class _Channel:
    """One request at a time: write a frame, return the matching reply or None."""

    def __init__(self, replies: Replies) -> None:
        self.d = replies

    async def request(self, frame: bytes, *, inquiry: bool) -> Reply | None:
        raise NotImplementedError

    async def start(self, deadline: float) -> str:
        """Start-up handshake before the first inquiry ("" when done, else why not)."""
        return ""

    async def close(self) -> None:
        raise NotImplementedError


class _StreamChannel(_Channel):
    def __init__(self, replies: Replies, link: ByteLink) -> None:
        super().__init__(replies)
        self.link = link
        self.framer = Framer()
        self.pending: list[bytes] = []

    async def _frames(self, timeout: float) -> Iterable[bytes] | None:
        if self.pending:
            frames, self.pending = self.pending, []
            return frames
        data = await self.link.read(timeout)  # LinkLost (a ConnectionError) at end of file
        if data is None:
            return None
        before = self.framer.garbage
        frames = self.framer.feed(data)
        self.d.count(malformed=self.framer.garbage - before)
        return frames

    async def request(self, frame: bytes, *, inquiry: bool) -> Reply | None:
        await self.link.write(frame)
        deadline = time.monotonic() + self.d.reply_timeout_s
        while (remaining := deadline - time.monotonic()) > 0:
            frames = await self._frames(remaining)
            if frames is None:
                break
            it = iter(frames)
            for raw in it:
                r = self.d.decoded(raw)
                if r is not None and self.d.answers(r, inquiry):
                    self.pending.extend(it)  # keep what came after for the next read
                    return r
        return None

    async def close(self) -> None:
        await self.link.close()


class _IpChannel(_Channel):
    def __init__(self, replies: Replies, dg: DatagramLink) -> None:
        super().__init__(replies)
        self.dg = dg
        self.seq = 1
        self.need_reset = False

    def _datagram(self, data: bytes) -> tuple[int, int, Reply | None] | None:
        """(type, seq, reply) of a valid datagram (reply None: a sequence reset
        acknowledged); None, counted, when malformed."""
        parsed = decode_ip(data)
        if parsed is None or parsed[0] not in (PT_REPLY, PT_CONTROL_REPLY):
            self.d.count(malformed=1)
            return None
        ptype, seq, payload = parsed
        if ptype == PT_REPLY:
            r = self.d.decoded(payload)
            return None if r is None else (ptype, seq, r)
        if payload == CONTROL_RESET:
            self.d.control_reply(counted=False)
            return ptype, seq, None
        if payload in (CONTROL_ERR_SEQUENCE, CONTROL_ERR_MESSAGE):
            self.d.control_reply(counted=True)
            if payload == CONTROL_ERR_SEQUENCE:
                self.need_reset = True
            code = int.from_bytes(payload, "big")
            return ptype, seq, Reply("error", self.d.address, code=code)
        self.d.count(malformed=1)
        return None

    async def _exchange(
        self, msg: bytes, seq: int, *, control: bool = False, inquiry: bool = False
    ) -> Reply | bool | None:
        for _ in range(1 + self.d.retries):
            self.dg.send(msg)
            deadline = time.monotonic() + self.d.reply_timeout_s
            while (remaining := deadline - time.monotonic()) > 0:
                data = await self.dg.read(remaining)
                if data is None:
                    break
                got = self._datagram(data)
                if got is None:
                    continue
                ptype, rseq, r = got
                if control:
                    if ptype == PT_CONTROL_REPLY and r is None:
                        return True
                    continue
                if r is None:
                    continue
                if rseq != seq:
                    if r.kind != "done":
                        self.d.count(stale=1)
                    continue
                if self.d.answers(r, inquiry):
                    return r
        return None

    async def start(self, deadline: float) -> str:
        while time.monotonic() < deadline:
            if await self._exchange(SEQUENCE_RESET, 1, control=True):
                self.seq = 1
                self.need_reset = False
                return ""
        return "no reply to the VISCA-over-IP sequence reset"

    async def request(self, frame: bytes, *, inquiry: bool) -> Reply | None:
        if self.need_reset and await self._exchange(SEQUENCE_RESET, 1, control=True):
            self.seq = 1
            self.need_reset = False
        seq = self.seq
        self.seq = (self.seq + 1) & 0xFFFFFFFF or 1
        ptype = PT_INQUIRY if inquiry else PT_COMMAND
        r = await self._exchange(encode_ip(ptype, seq, frame), seq, inquiry=inquiry)
        return r if isinstance(r, Reply) else None

    async def close(self) -> None:
        await self.dg.close()


# --------------------------------------------------------------------------- driver


class ViscaDriver(HeadDriverBase):
    """A VISCA pan-tilt head (absolute positioning), over serial or VISCA over IP.

    Parameters (all keyword): ``link`` (a serial path, ``tcp:HOST:PORT`` for
    raw VISCA on TCP, or ``udp:HOST:52381`` for VISCA over IP), ``address``
    (camera 1..7, 1), ``baudrate`` (serial, 9600), ``pan_speed`` (1..0x18,
    0x18), ``tilt_speed`` (1..0x17, 0x14), ``pan_counts_per_deg`` /
    ``tilt_counts_per_deg`` (EVI-D70 defaults, 13.34 / 13.33),
    ``pan_sign`` / ``tilt_sign`` (-1 / -1: Sony pan right and tilt up are
    positive), ``rate_hz`` (inquiry rate, 10), ``timeout_s`` (start-up, 1.0),
    ``reply_timeout_s`` (per request, 0.1), ``retries`` (IP resends, 2),
    ``fault_after_s`` (silence before "no valid reply", 1.0), ``on_close``
    (``"hold"`` or ``"home"``), ``local_port`` (UDP source port, 0: any).
    """

    def __init__(
        self,
        *,
        link: str,
        address: int = 1,
        baudrate: int = 9600,
        pan_speed: int = PAN_SPEED_MAX,
        tilt_speed: int = 0x14,
        pan_counts_per_deg: float = EVI_D70_PAN_COUNTS_PER_DEG,
        tilt_counts_per_deg: float = EVI_D70_TILT_COUNTS_PER_DEG,
        pan_sign: int = -1,
        tilt_sign: int = -1,
        rate_hz: float = 10.0,
        timeout_s: float = 1.0,
        reply_timeout_s: float = 0.1,
        retries: int = 2,
        fault_after_s: float = 1.0,
        on_close: Literal["hold", "home"] = "hold",
        local_port: int = 0,
    ) -> None:
        self.link: Link = parse_link(link)
        check_address(address)
        if not 1 <= pan_speed <= PAN_SPEED_MAX:
            raise ValueError(f"pan_speed must be in 1..0x18, got {pan_speed!r}")
        if not 1 <= tilt_speed <= TILT_SPEED_MAX:
            raise ValueError(f"tilt_speed must be in 1..0x17, got {tilt_speed!r}")
        for name, v in (
            ("pan_counts_per_deg", pan_counts_per_deg),
            ("tilt_counts_per_deg", tilt_counts_per_deg),
            ("rate_hz", rate_hz),
            ("timeout_s", timeout_s),
            ("reply_timeout_s", reply_timeout_s),
            ("fault_after_s", fault_after_s),
        ):
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
        if pan_sign not in (-1, 1):
            raise ValueError(f"pan_sign must be 1 or -1, got {pan_sign!r}")
        if tilt_sign not in (-1, 1):
            raise ValueError(f"tilt_sign must be 1 or -1, got {tilt_sign!r}")
        if not (isinstance(retries, int) and 0 <= retries <= 10):
            raise ValueError(f"retries must be an int in 0..10, got {retries!r}")
        if on_close not in ("hold", "home"):
            raise ValueError(f"on_close must be 'hold' or 'home', got {on_close!r}")
        if not (isinstance(baudrate, int) and baudrate > 0):
            raise ValueError(f"baudrate must be a positive int, got {baudrate!r}")
        if not (isinstance(local_port, int) and 0 <= local_port < 65536):
            raise ValueError(f"local_port must be in 0..65535, got {local_port!r}")
        self.address = address
        self.baudrate = baudrate
        self.pan_speed = pan_speed
        self.tilt_speed = tilt_speed
        self.pan_counts_per_deg = float(pan_counts_per_deg)
        self.tilt_counts_per_deg = float(tilt_counts_per_deg)
        self.pan_sign = pan_sign
        self.tilt_sign = tilt_sign
        self.period_s = 1.0 / rate_hz
        self.timeout_s = float(timeout_s)
        self.reply_timeout_s = float(reply_timeout_s)
        self.retries = retries if self.link.kind == "udp" else 0
        self.fault_after_s = float(fault_after_s)
        self.on_close = on_close
        self.local_port = local_port

        super().__init__()
        self._chan: _Channel | None = None
        self._wake = asyncio.Event()
        self._target: tuple[int, int] | None = None  # counts, newest from send()
        self._acked: tuple[int, int] | None = None  # the last target the head acknowledged
        self._retry_at = 0.0
        self._last_ok = 0.0  # monotonic time of the last valid reply
        self._cmd_fault = ""
        self._inq_fault = ""
        # counters
        self.replies = 0
        self.malformed = 0
        self.timeouts = 0
        self.errors = 0
        self.sent = 0
        self.completions = 0
        self.stale = 0

    # ------------------------------------------------------------------ HeadDriver

    async def open(self, bridge: Any) -> None:
        """Open the link, check the head answers within ``timeout_s``, start the task."""
        self._bind(bridge)
        deadline = time.monotonic() + self.timeout_s
        if self.link.kind == "udp":
            dg = await open_datagram(self.link, local_port=self.local_port)
            self._chan = _IpChannel(self, dg)
        else:
            link = await open_stream(self.link, baudrate=self.baudrate, timeout=self.timeout_s)
            self._chan = _StreamChannel(self, link)
        try:
            why = await self._chan.start(deadline)
            if not why:
                why = await self._first_position(deadline)
            if why:
                raise ConnectionError(f"VISCA head at {self.link}: {why}")
        except BaseException:
            await self._chan.close()
            self._chan = None
            raise
        self._wake = asyncio.Event()
        self._start(self._run(), "visca")
        bridge.log.info("VISCA head %d on %s", self.address, self.link)

    async def _first_position(self, deadline: float) -> str:
        assert self._chan is not None
        why = f"no reply within {self.timeout_s:g} s"
        while time.monotonic() < deadline:
            r = await self._chan.request(encode_inquiry(self.address), inquiry=True)
            if r is None:
                continue
            if r.kind == "position":
                self._position(r)
                return ""
            why = f"device error: {r.error} (to the pan-tilt inquiry)"
            await asyncio.sleep(min(self.reply_timeout_s, max(0.0, deadline - time.monotonic())))
        return why

    def send(self, command: PanTiltCommand, now_ns: int) -> None:
        """Keep ``command``'s angles (rad) as the newest target; the task writes it. Never
        blocks."""
        pan, tilt = command.pan, command.tilt
        if not (math.isfinite(pan) and math.isfinite(tilt)):
            return
        self._target = (
            angle_to_counts(pan, self.pan_counts_per_deg, self.pan_sign),
            angle_to_counts(tilt, self.tilt_counts_per_deg, self.tilt_sign),
        )
        self._wake.set()

    async def close(self) -> None:
        await self._stop()
        if self._chan is None:
            return
        handed_over = self._handed_over
        if self.on_close == "home" and not handed_over:
            with contextlib.suppress(Exception):
                if await self._chan.request(encode_home(self.address), inquiry=False):
                    self.sent += 1
        await self._chan.close()
        self._chan = None

    def info(self) -> dict[str, int | str]:
        return {
            "link": str(self.link),
            "address": self.address,
            "replies": self.replies,
            "malformed": self.malformed,
            "timeouts": self.timeouts,
            "errors": self.errors,
            "sent": self.sent,
            "completions": self.completions,
            "stale": self.stale,
            "fault": self.fault(),
        }

    # ------------------------------------------------------------------ internals

    def fault(self) -> str:
        """ "" while the head answers as expected, else why not."""
        silent = time.monotonic() - self._last_ok
        if self._last_ok and silent > self.fault_after_s:
            return f"no valid reply for {silent:.1f} s"
        return self._cmd_fault or self._inq_fault

    def _alive(self) -> None:
        self._last_ok = time.monotonic()

    def control_reply(self, counted: bool) -> None:
        self._alive()
        self.replies += int(counted)

    def count(self, malformed: int = 0, stale: int = 0) -> None:
        self.malformed += malformed
        self.stale += stale

    def decoded(self, raw: bytes) -> Reply | None:
        """Decode and account for one reply frame; None when malformed or not for us."""
        r = decode_reply(raw)
        if r is None:
            self.malformed += 1
            return None
        if r.address != self.address:
            return None
        self.replies += 1
        self._alive()
        if r.kind == "done":
            self.completions += 1
        return r

    def answers(self, r: Reply, inquiry: bool) -> bool:
        """Whether ``r`` answers the request in flight (side effects for the others)."""
        if inquiry:
            if r.kind == "position":
                return True
            if r.kind == "error":
                if r.socket == 0:
                    return True
                self._command_error(r)  # a command failing while it runs
            return False
        return r.kind in ("ack", "error")

    def _command_error(self, r: Reply) -> None:
        self.errors += 1
        self._cmd_fault = f"device error: {r.error}"
        self._acked = None  # the head may not be where we asked: write it again
        retry = self.period_s if r.code in RETRY_NEXT_CYCLE else ERROR_RETRY_S
        self._retry_at = time.monotonic() + retry

    def _position(self, r: Reply) -> None:
        """Report a position reply (counts) as damn angles."""
        self._measure(
            counts_to_angle(r.pan, self.pan_counts_per_deg, self.pan_sign),
            counts_to_angle(r.tilt, self.tilt_counts_per_deg, self.tilt_sign),
        )

    async def _write_target(self, target: tuple[int, int]) -> None:
        assert self._chan is not None
        frame = encode_absolute(self.address, *target, self.pan_speed, self.tilt_speed)
        self.sent += 1
        r = await self._chan.request(frame, inquiry=False)
        if r is None:
            self.timeouts += 1  # unknown whether it ran: written again next cycle
            self._retry_at = time.monotonic() + self.period_s
        elif r.kind == "ack":
            self._acked = target
            self._cmd_fault = ""
        else:
            self._command_error(r)

    async def _poll(self) -> None:
        assert self._chan is not None
        r = await self._chan.request(encode_inquiry(self.address), inquiry=True)
        if r is None:
            self.timeouts += 1
        elif r.kind == "position":
            self._inq_fault = ""
            self._position(r)
            return
        else:
            self.errors += 1
            self._inq_fault = f"device error: {r.error}"
        # no fresh position: republish the last one with the fault
        self._report_held()

    async def _run(self) -> None:
        next_poll = time.monotonic()
        while True:
            self._wake.clear()
            target = self._target
            now = time.monotonic()
            pending = target is not None and target != self._acked
            try:
                if pending and now >= self._retry_at:
                    assert target is not None
                    await self._write_target(target)
                if time.monotonic() >= next_poll:
                    next_poll = max(next_poll + self.period_s, time.monotonic())
                    await self._poll()
            except OSError as e:  # ConnectionError included
                log.warning("VISCA link %s: %s", self.link, e)
                if self._measured is not None:
                    self._last_ok = min(self._last_ok, time.monotonic() - self.fault_after_s)
                await asyncio.sleep(self.period_s)
                continue
            wake_at = next_poll
            if self._target is not None and self._target != self._acked:
                wake_at = min(wake_at, max(self._retry_at, time.monotonic()))
            with contextlib.suppress(TimeoutError):  # not wait_for: see damn.record
                async with asyncio.timeout(max(0.0, wake_at - time.monotonic())):
                    await self._wake.wait()
