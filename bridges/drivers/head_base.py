"""What every pan-tilt device driver shares: :class:`HeadDriverBase` and :class:`PollingHeadDriver`.

A device driver (FLIR PTU, Pelco-D, VISCA, MAVLink gimbal) runs one asyncio
task that writes the newest target and reads the device; the bridge calls
:meth:`~HeadDriverBase.poll_state` every cycle. :class:`HeadDriverBase` holds
that hand-off (the newest measured :class:`~damn.messages.HeadState`, returned
once), the measured angles with their rates (stamped on the bridge's clock, pan
rates wrapped to the short way round), the task's start and stop, and the
:class:`~bridges.drivers.context.DriverContext` the driver got at open.

:class:`PollingHeadDriver` is the whole life cycle of a request-reply head
over a :class:`~bridges.drivers.links.ByteLink`: open the link, start up, then
at ``poll_hz`` on the bridge's clock write the newest target and query the
position; count replies and timeouts, report silence (``no reply for N s``)
and a lost link in ``HeadState.fault``, and on close stop the head unless the
bridge was handed over. A protocol supplies two hooks, :meth:`~PollingHeadDriver.write_target`
and :meth:`~PollingHeadDriver.query_state`, and optionally ``start_up``,
``on_close``, ``device_fault`` and ``extra_info``.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections.abc import Coroutine
from typing import Any, ClassVar, NoReturn

from bridges.drivers.context import DriverContext
from bridges.drivers.links import ByteLink, Link, LinkLost, open_link, parse_link
from damn.messages import HeadState, PanTiltCommand

NS = 1_000_000_000
KINDS_TEXT = {"serial": "a serial device", "tcp": "'tcp:HOST:PORT'", "udp": "'udp:HOST:PORT'"}


class NoReply(Exception):
    """No reply within the driver's ``timeout_s`` (counted in ``timeouts``)."""


class QueryFailed(Exception):
    """The device answered the position query, but not with a position (a refusal,
    an unreadable value): no new state, the last angles are republished."""


def positive(name: str, value: object) -> float:
    """``value`` as a float when it is a finite number > 0, else ``ValueError`` naming it."""
    if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be > 0, got {value!r}")
    return float(value)


class HeadDriverBase:
    """The newest-state hand-off, the measured angles and the device task of a head driver."""

    def __init__(self) -> None:
        self._ctx: DriverContext | None = None
        self._task: asyncio.Task[None] | None = None
        self._state: HeadState | None = None
        self._fresh = False
        self._measured: tuple[int, float, float] | None = None  # stamp_ns, pan, tilt (rad)

    @property
    def ctx(self) -> DriverContext:
        """The bridge as this driver sees it (set by :meth:`_bind` in ``open``)."""
        if self._ctx is None:
            raise RuntimeError(f"{type(self).__name__} is not open")
        return self._ctx

    def _bind(self, bridge: Any) -> DriverContext:
        """Keep the context of the bridge that opens this driver."""
        self._ctx = DriverContext.of(bridge)
        return self._ctx

    def _start(self, run: Coroutine[Any, Any, None], what: str) -> None:
        """Start the device task (named after the bridge and ``what``)."""
        self._task = asyncio.create_task(run, name=f"{self.ctx.name}-{what}")

    async def _stop(self) -> None:
        """Cancel the device task and wait for it (safe when none runs).

        Cancelled again until it ends: a task that swallowed a cancellation (an
        ``asyncio.wait_for`` on Python 3.11 that completed as it was cancelled) would
        otherwise go on forever."""
        task = self._task
        if task is not None:
            while not task.done():
                task.cancel()
                await asyncio.wait({task}, timeout=0.1)
            if not task.cancelled():
                task.exception()  # retrieved: how the task ended is not close()'s concern
            self._task = None

    @property
    def _handed_over(self) -> bool:
        """True when a replacement bridge drives the head: leave the device as it is."""
        return self._ctx is not None and self._ctx.handed_over()

    def fault(self) -> str:
        """ "" while the device answers as expected, else why not (the subclass's)."""
        return ""

    def _report(
        self,
        pan: float,
        tilt: float,
        pan_rate: float,
        tilt_rate: float,
        fault: str,
        stamp_ns: int | None = None,
    ) -> None:
        """A new measured state from its values (stamped now on the bridge's clock)."""
        now = int(self.ctx.clock.now_ns()) if stamp_ns is None else stamp_ns
        self._state = HeadState(
            stamp_ns=now, pan=pan, tilt=tilt, pan_rate=pan_rate, tilt_rate=tilt_rate, fault=fault
        )
        self._fresh = True

    def _measure(self, pan: float, tilt: float) -> None:
        """Report measured angles (rad), their rates (rad/s) from the previous ones on the
        bridge's clock (pan the short way round), and :meth:`fault`."""
        now = int(self.ctx.clock.now_ns())
        pan_rate = tilt_rate = 0.0
        prev = self._measured
        if prev is not None and now > prev[0]:
            dt = (now - prev[0]) / NS
            pan_rate = math.remainder(pan - prev[1], math.tau) / dt
            tilt_rate = (tilt - prev[2]) / dt
        self._measured = (now, pan, tilt)
        self._report(pan, tilt, pan_rate, tilt_rate, self.fault(), stamp_ns=now)

    def _report_held(self) -> None:
        """No fresh position: the last measured angles (no rates) with :meth:`fault`;
        nothing before the first measurement."""
        if self._measured is not None:
            self._report(self._measured[1], self._measured[2], 0.0, 0.0, self.fault())

    def poll_state(self) -> HeadState | None:
        """The newest measured state not returned before, or None."""
        if not self._fresh:
            return None
        self._fresh = False
        return self._state


class PollingHeadDriver(HeadDriverBase):
    """A request-reply head over a byte link: the loop, silence, faults and counters.

    The subclass sets :attr:`protocol`, calls ``super().__init__`` with the link
    parameters, and implements :meth:`write_target` and :meth:`query_state`. Its
    exchanges call :meth:`heard` for every reply and :meth:`no_reply` when one
    does not come within ``timeout_s``.
    """

    protocol: ClassVar[str] = "head"
    """The protocol's name, in log lines, errors and the task's name."""

    def __init__(
        self,
        *,
        link: str,
        kinds: tuple[str, ...],
        baudrate: int,
        poll_hz: float,
        timeout_s: float,
    ) -> None:
        super().__init__()
        self.link: Link = parse_link(link)
        if self.link.kind not in kinds:
            accepted = " or ".join(KINDS_TEXT[k] for k in kinds)
            raise ValueError(f"link must be {accepted}, got {link!r}")
        if not isinstance(baudrate, int) or baudrate <= 0:
            raise ValueError(f"baudrate must be a positive int, got {baudrate!r}")
        self.baudrate = baudrate
        self.period_s = 1.0 / positive("poll_hz", poll_hz)
        self.timeout_s = positive("timeout_s", timeout_s)
        self.device = f"{self.protocol} on {self.link}"
        """Names the device in log lines and errors (a subclass may add its address)."""
        self._link: ByteLink | None = None
        self._target: tuple[float, float] | None = None  # rad, damn frame; newest from send()
        self._silent = False
        self._heard_at = 0.0  # time.monotonic() of the last reply
        self._link_fault = ""
        self.replies = 0
        self.timeouts = 0
        self.errors = 0
        self.sent = 0

    # ------------------------------------------------------------------ the hooks

    async def write_target(self, pan: float, tilt: float) -> None:
        """Write the newest target (rad, damn frame) when the device needs it; called
        every cycle before :meth:`query_state` once :meth:`send` gave a target."""
        raise NotImplementedError

    async def query_state(self) -> tuple[float, float]:
        """The measured ``(pan, tilt)`` (rad, damn frame); :class:`NoReply` (from
        :meth:`no_reply`), :class:`QueryFailed` or :class:`LinkLost` when there is none."""
        raise NotImplementedError

    async def start_up(self) -> None:
        """After the link opened: the first position (``ConnectionError`` with a
        one-line reason when the device is not usable)."""
        try:
            self._measure(*await self.query_state())
        except (NoReply, TimeoutError):
            raise ConnectionError(
                f"{self.device}: no position reply within {self.timeout_s:g} s"
            ) from None
        except (LinkLost, QueryFailed) as e:
            raise ConnectionError(f"{self.device}: {e}") from None
        self.ctx.log.info("%s answers", self.device)

    async def on_close(self) -> None:
        """Leave the head holding (a halt or stop command); not when handed over."""

    def device_fault(self) -> str:
        """The device's own complaint ("" when none), after silence and a lost link."""
        return ""

    def extra_info(self) -> dict[str, int | str]:
        """The protocol's own counters and facts for :meth:`info`."""
        return {}

    # ------------------------------------------------------------------ for the hooks

    @property
    def port(self) -> ByteLink:
        """The open link."""
        if self._link is None:
            raise LinkLost("not open")
        return self._link

    def heard(self) -> None:
        """A reply came: counted, and the head is not silent."""
        self.replies += 1
        self._silent = False
        self._heard_at = time.monotonic()

    def no_reply(self) -> NoReturn:
        """No reply within ``timeout_s``: counted, the head is silent; raises :class:`NoReply`."""
        self.timeouts += 1
        if not self._silent:
            self._silent = True
            if self.replies == 0:
                self._heard_at = time.monotonic() - self.timeout_s
        raise NoReply

    # ------------------------------------------------------------------ HeadDriver

    async def open(self, bridge: Any) -> None:
        """Open the link, :meth:`start_up`, start the poll task (``ConnectionError``
        when the link cannot be opened or the device does not answer)."""
        self._bind(bridge)
        try:
            self._link = await open_link(
                self.link, baudrate=self.baudrate, timeout=max(self.timeout_s, 1.0)
            )
        except OSError as e:
            if type(e) is ConnectionError:  # already one line naming the link
                raise
            raise ConnectionError(f"cannot open {self.link}: {e}") from e
        try:
            await self.start_up()
        except BaseException:
            await self._close_link()
            raise
        self._start(self._run(), self.protocol.lower().replace(" ", "-"))

    def send(self, command: PanTiltCommand, now_ns: int) -> None:
        """Queue ``command``'s angles (rad, damn frame) as the newest target; the poll task
        writes it. Never blocks."""
        pan, tilt = command.pan, command.tilt
        if math.isfinite(pan) and math.isfinite(tilt):
            self._target = (pan, tilt)

    async def close(self) -> None:
        """Stop the poll task, :meth:`on_close` (unless handed over), close the link."""
        await self._stop()
        if self._link is not None and not self._handed_over:
            with contextlib.suppress(NoReply, TimeoutError, LinkLost):
                await self.on_close()
        await self._close_link()

    def info(self) -> dict[str, int | str]:
        """Counters, the protocol's own (:meth:`extra_info`) and the fault."""
        return {
            "link": str(self.link),
            "replies": self.replies,
            "timeouts": self.timeouts,
            "errors": self.errors,
            "sent": self.sent,
            **self.extra_info(),
            "fault": self.fault(),
        }

    def fault(self) -> str:
        """A lost link, else silence (``no reply for N s``), else :meth:`device_fault`."""
        if self._link_fault:
            return self._link_fault
        if self._silent:
            return f"no reply for {time.monotonic() - self._heard_at:.1f} s"
        return self.device_fault()

    # ------------------------------------------------------------------ the poll task

    async def _run(self) -> None:
        """Every ``1 / poll_hz`` s on the bridge's clock: write the target, query the
        position, report it; a lost link is reported once a second, nothing written."""
        clock = self.ctx.clock
        next_ns = clock.now_ns()
        while True:
            period = self.period_s
            try:
                if self._target is not None and not self._link_fault:
                    await self.write_target(*self._target)  # never one send() did not give
                self._measure(*await self.query_state())
            except (NoReply, TimeoutError, QueryFailed):
                self._report_held()
            except LinkLost as e:
                self._link_fault = f"link lost: {e}"
                self._report_held()
                period = max(period, 1.0)
            next_ns = max(next_ns + int(period * NS), clock.now_ns())
            await clock.sleep_until_ns(next_ns)

    async def _close_link(self) -> None:
        link, self._link = self._link, None
        if link is not None:
            await link.close()
