"""The FLIR (Directed Perception) PTU driver: the PTU ASCII command set, over serial or TCP.

Protocol (PTU-D46/D48/E46 command reference; ``/work/shared/design/wave2.md`` C.1):

- A command is ``<name><argument><delimiter>``; the device accepts a space or
  Enter as delimiter. This driver always ends a command with ONE SPACE
  (``PP1234 ``, ``PP ``), never CR or LF, so an echoing device echoes on the
  same line as its reply.
- Every command gets exactly one reply line ended by CR LF: ``*`` (success,
  with the result after it for a query: ``* 1234`` in terse mode, ``* Current
  Pan position is 1234`` in verbose mode) or ``!`` + a message (failure, e.g.
  ``! Maximum allowable Pan position is 3090``). With echo on, the command's
  own text precedes the reply on that line (``ED * Echoing OFF``).
- Start-up: ``ED`` (echo off), ``FT`` (terse replies), ``PR`` / ``TR``
  (resolution, arc-seconds per position, e.g. ``* 92.5714``), ``PN`` / ``PX`` /
  ``TN`` / ``TX`` (position limits in counts), optionally ``PS<n>`` / ``TS<n>``
  (speeds, counts/s), then ``PP`` / ``TP`` (position queries). The driver never
  sends a reset (``R``, which sweeps the head to its limits).
- Running, at ``poll_hz``: ``PP<n>`` / ``TP<n>`` (absolute position in counts)
  for an axis whose newest target, rounded to counts, differs from the last one
  written (a target that moved by less than one count is not rewritten), then
  one ``PP`` and one ``TP`` query. Every exchange waits for its reply (at most
  ``timeout_s``) before the next command is written, so replies cannot be
  attributed to the wrong command; after a timeout the input is drained until
  quiet before the next command (a late reply must not answer the next query).
- ``close()``: ``H`` (halt: the head holds where it is), unless the bridge was
  handed over to a replacement that now drives the head.

Angles. ``counts = angle_deg * 3600 / resolution_arcsec``. damn's pan is
positive LEFT (counter-clockwise seen from above) and tilt positive DOWN; a PTU
counts pan positive to the left and tilt positive up when mounted upright, so
the defaults are ``pan_sign = +1`` and ``tilt_sign = -1`` (``ptu_counts = sign *
damn_angle / resolution``). Targets are clipped to the limits read at start-up.

Robustness. Lines that are not a reply are skipped: printable text before the
first reply is counted as ``unsolicited`` (power-up banners such as
``Pan-Tilt Controller v3.0.4, (C)1993-2006 FLIR``, ros-drivers/flir_ptu#22),
anything else as ``malformed``, as are replies whose result is not a number.
Over-long lines are discarded. A device error (``!``) is counted in ``errors``
and shown in ``HeadState.fault`` (``device error: ...``) until the axis's
next command is accepted; a query without a reply is counted in ``timeouts``
and shown as ``no reply for N s`` until the device answers again. Only targets
given to :meth:`FlirPtuDriver.send` are ever written.

Parameters: ``link`` (a serial device path, or ``tcp:HOST:PORT``: an E-series on
port 4000), ``baudrate`` (9600, the PTU's default; E-series CLI ports use
115200), ``pan_sign`` (+1), ``tilt_sign`` (-1), ``poll_hz`` (10), ``timeout_s``
(1.0, per reply), ``pan_speed`` / ``tilt_speed`` (rad/s written at start-up;
None keeps the device's setting), ``halt_on_close`` (True).
"""

from __future__ import annotations

import math
import re
import time
from dataclasses import dataclass
from typing import ClassVar, NoReturn

from bridges.drivers.head_base import NoReply, PollingHeadDriver, QueryFailed
from bridges.drivers.links import LinkLost

DELIMITER = b" "
"""Ends every command this driver writes (the device also accepts CR)."""
MAX_LINE = 256
"""A reply line longer than this (bytes, without CR LF) is garbage."""
ARCSEC_PER_DEG = 3600.0

_NUMBER = re.compile(r"[-+]?(?:\d+\.?\d*|\.\d+)")
_NAME = re.compile(r"[A-Z@]{1,4}")


# ---------------------------------------------------------------------- codec (pure)


def encode_command(name: str, value: int | None = None) -> bytes:
    """One command with its delimiter: ``encode_command("PP", -120) == b"PP-120 "``."""
    if not _NAME.fullmatch(name):
        raise ValueError(f"command name must be 1-4 capital letters, got {name!r}")
    arg = "" if value is None else str(int(value))
    return name.encode("ascii") + arg.encode("ascii") + DELIMITER


@dataclass(frozen=True, slots=True)
class Reply:
    """A decoded reply line: ``ok`` for ``*``, else ``!``; ``text`` is what follows."""

    ok: bool
    text: str


def decode_line(line: bytes, pending: str = "") -> Reply | None:
    """One reply line (CR LF removed), or None when it is not a reply.

    ``pending`` is the command awaiting its reply (without delimiter): with echo
    on, a line starting with (the end of) that command's text is a reply after
    the echo (``ED * Echoing OFF``). Text lines that are not replies (banners),
    non-ASCII or control bytes give None.
    """
    try:
        text = line.decode("ascii")
    except UnicodeDecodeError:
        return None
    text = text.strip()
    if not text.isprintable():
        return None
    marks = [i for i in (text.find("*"), text.find("!")) if i >= 0]
    if not marks:
        return None
    i = min(marks)
    prefix = text[:i].strip()
    if prefix and not (pending and pending.endswith(prefix)):
        return None
    return Reply(ok=text[i] == "*", text=text[i + 1 :].strip())


def reply_number(reply: Reply) -> float:
    """The one number in a query's result (terse ``92.5714`` or verbose ``Minimum
    Pan position is -3090``); ``ValueError`` when there is not exactly one."""
    found = _NUMBER.findall(reply.text)
    if not reply.ok or len(found) != 1:
        raise ValueError(f"expected one number in reply {reply.text!r}")
    return float(found[0])


def angle_to_counts(angle: float, resolution_arcsec: float, sign: int) -> int:
    """PTU position counts for a damn angle (rad) on an axis with this resolution."""
    return round(sign * math.degrees(angle) * ARCSEC_PER_DEG / resolution_arcsec)


def counts_to_angle(counts: float, resolution_arcsec: float, sign: int) -> float:
    """The damn angle (rad) of a PTU position in counts."""
    return sign * math.radians(counts * resolution_arcsec / ARCSEC_PER_DEG)


def _is_text(line: bytes) -> bool:
    try:
        return line.decode("ascii").isprintable()
    except UnicodeDecodeError:
        return False


# ---------------------------------------------------------------------- driver


class FlirPtuDriver(PollingHeadDriver):
    """A FLIR / Directed Perception PTU (D46, D48, E-series) as a :class:`HeadDriver`.

    See the module docstring for the protocol and the parameters.
    """

    protocol: ClassVar[str] = "FLIR PTU"

    def __init__(
        self,
        *,
        link: str,
        baudrate: int = 9600,
        pan_sign: int = 1,
        tilt_sign: int = -1,
        poll_hz: float = 10.0,
        timeout_s: float = 1.0,
        pan_speed: float | None = None,
        tilt_speed: float | None = None,
        halt_on_close: bool = True,
    ) -> None:
        super().__init__(
            link=link,
            kinds=("serial", "tcp"),
            baudrate=baudrate,
            poll_hz=poll_hz,
            timeout_s=timeout_s,
        )
        if pan_sign not in (1, -1):
            raise ValueError(f"pan_sign must be +1 or -1, got {pan_sign!r}")
        if tilt_sign not in (1, -1):
            raise ValueError(f"tilt_sign must be +1 or -1, got {tilt_sign!r}")
        for pname, speed in (("pan_speed", pan_speed), ("tilt_speed", tilt_speed)):
            if speed is not None and not (math.isfinite(speed) and speed > 0):
                raise ValueError(f"{pname} must be > 0 rad/s (or None), got {speed!r}")
        self.pan_sign = pan_sign
        self.tilt_sign = tilt_sign
        self.pan_speed = pan_speed
        self.tilt_speed = tilt_speed
        self.halt_on_close = halt_on_close
        self._buf = bytearray()
        self._resync = False
        # device facts read at start-up
        self.resolution = (0.0, 0.0)  # arc-seconds per count: pan, tilt
        self.limits = (0, 0, 0, 0)  # counts: pan min, pan max, tilt min, tilt max
        self._written: list[int | None] = [None, None]  # counts per axis
        self._cmd_error = ["", ""]
        self._query_error = ""
        self.malformed = 0
        self.unsolicited = 0

    # ------------------------------------------------------------------ the hooks

    async def write_target(self, pan: float, tilt: float) -> None:
        """``PP<n>`` / ``TP<n>`` for an axis whose target, in counts, changed."""
        pan_c = self._clip(angle_to_counts(pan, self.resolution[0], self.pan_sign), 0)
        tilt_c = self._clip(angle_to_counts(tilt, self.resolution[1], self.tilt_sign), 1)
        for axis, name, counts in ((0, "PP", pan_c), (1, "TP", tilt_c)):
            if self._written[axis] == counts:
                continue
            self.sent += 1
            reply = await self._exchange(name, counts)  # NoReply: retried next cycle
            self._written[axis] = counts
            self._cmd_error[axis] = "" if reply.ok else reply.text

    async def query_state(self) -> tuple[float, float]:
        """``PP`` and ``TP`` queries: the position in counts, as damn angles."""
        values: list[float] = []
        for name in ("PP", "TP"):
            reply = await self._exchange(name)
            try:
                values.append(reply_number(reply))
            except ValueError:
                if reply.ok:
                    self.malformed += 1
                    self._query_error = f"unreadable {name} reply"
                else:
                    self._query_error = reply.text
                raise QueryFailed(f"unusable reply to {name}: {reply.text}") from None
        self._query_error = ""
        return (
            counts_to_angle(values[0], self.resolution[0], self.pan_sign),
            counts_to_angle(values[1], self.resolution[1], self.tilt_sign),
        )

    async def start_up(self) -> None:
        """Echo off, terse replies, resolution, limits, speeds, then the position."""
        for name in ("ED", "FT"):  # echo off first: later replies are then bare
            reply = await self._startup_exchange(name)
            if not reply.ok:
                self.ctx.log.warning("%s: %s refused: %s", self.device, name, reply.text)
        pan_res = await self._startup_number("PR")
        tilt_res = await self._startup_number("TR")
        if not (pan_res > 0 and tilt_res > 0):
            raise ConnectionError(f"{self.device}: bad resolution {pan_res:g}/{tilt_res:g} arcsec")
        self.resolution = (pan_res, tilt_res)
        lim = [round(await self._startup_number(q)) for q in ("PN", "PX", "TN", "TX")]
        if not (lim[0] <= lim[1] and lim[2] <= lim[3]):
            raise ConnectionError(f"{self.device}: bad limits {lim}")
        self.limits = (lim[0], lim[1], lim[2], lim[3])
        for name, speed, res in (
            ("PS", self.pan_speed, pan_res),
            ("TS", self.tilt_speed, tilt_res),
        ):
            if speed is not None:
                counts = max(1, angle_to_counts(speed, res, 1))
                reply = await self._startup_exchange(name, counts)
                if not reply.ok:
                    raise ConnectionError(f"{self.device}: {name}{counts} refused: {reply.text}")
        await super().start_up()  # the first position
        self.ctx.log.info(
            "%s: resolution %.4f/%.4f arcsec, limits pan %d..%d tilt %d..%d",
            self.device,
            *self.resolution,
            *self.limits,
        )

    async def on_close(self) -> None:
        """``H``: halt, the head holds where it is."""
        if self.halt_on_close:
            await self._exchange("H", None)

    def device_fault(self) -> str:
        errs = [e for e in (*self._cmd_error, self._query_error) if e]
        return f"device error: {errs[0]}" if errs else ""

    def extra_info(self) -> dict[str, int | str]:
        """Reply accounting and the device facts read at start-up."""
        return {
            "malformed": self.malformed,
            "unsolicited": self.unsolicited,
            "resolution": f"{self.resolution[0]:g},{self.resolution[1]:g}",
            "limits": ",".join(str(v) for v in self.limits),
        }

    # ------------------------------------------------------------------ start-up

    async def _startup_exchange(self, name: str, value: int | None = None) -> Reply:
        try:
            return await self._exchange(name, value)
        except NoReply:
            raise ConnectionError(
                f"{self.device}: no reply to {name} within {self.timeout_s:g} s"
            ) from None
        except LinkLost as e:
            raise ConnectionError(f"{self.device}: {e}") from None

    async def _startup_number(self, name: str) -> float:
        reply = await self._startup_exchange(name)
        try:
            return reply_number(reply)
        except ValueError:
            raise ConnectionError(
                f"{self.device}: unusable reply to {name}: {'*' if reply.ok else '!'} {reply.text}"
            ) from None

    def _clip(self, counts: int, axis: int) -> int:
        lo, hi = self.limits[2 * axis], self.limits[2 * axis + 1]
        return min(max(counts, lo), hi)

    # ------------------------------------------------------------------ exchanges

    async def _exchange(self, name: str, value: int | None = None) -> Reply:
        """Write one command, return its reply; :class:`NoReply` after ``timeout_s``."""
        if self._resync:
            await self._drain_quiet()
        data = encode_command(name, value)
        deadline = time.monotonic() + self.timeout_s
        try:
            await self.port.write(data)
        except TimeoutError:
            self._timed_out()
        pending = data[:-1].decode("ascii")
        while True:
            line = await self._read_line(deadline)
            if line is None:
                self._timed_out()
            if not line.strip():
                continue
            reply = decode_line(line, pending)
            if reply is None:
                if self.replies == 0 and _is_text(line):
                    self.unsolicited += 1
                    self.ctx.log.info("%s says: %r", self.device, line)
                else:
                    self.malformed += 1
                    self.ctx.log.debug("%s: skipped %r", self.device, line)
                continue
            self.heard()
            if not reply.ok:
                self.errors += 1
                self.ctx.log.warning("%s: %s -> ! %s", self.device, pending, reply.text)
            return reply

    def _timed_out(self) -> NoReturn:
        self._resync = True  # a late reply must not answer the next command
        self.no_reply()

    async def _read_line(self, deadline: float) -> bytes | None:
        """The next line (without CR LF), or None at ``deadline`` (time.monotonic)."""
        while True:
            nl = self._buf.find(b"\n")
            if nl >= 0:
                line = bytes(self._buf[:nl]).rstrip(b"\r")
                del self._buf[: nl + 1]
                if len(line) > MAX_LINE:
                    self.malformed += 1
                    continue
                return line
            if len(self._buf) > MAX_LINE:
                self.malformed += 1
                self._buf.clear()
            chunk = await self.port.read(deadline - time.monotonic())
            if chunk is None:
                return None
            self._buf += chunk

    async def _drain_quiet(self) -> None:
        """Discard input until none arrives for a short while (late replies)."""
        self._buf.clear()
        await self.port.discard(min(0.05, self.timeout_s / 4), self.timeout_s)
        self._resync = False
