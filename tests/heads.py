"""What the pan-tilt driver tests share: a driver context, a condition wait, a state log."""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable
from typing import Any

from bridges.drivers.context import DriverContext

from damn.clock import SystemClock
from damn.messages import HeadState, PanTiltCommand
from damn.pantilt import HeadDriver


def driver_context(log: str = "test.head", **kw: Any) -> DriverContext:
    """The context a head driver gets from its bridge: name ``head``, a logger, the
    system clock; ``handed_over`` (a callable) defaults to never."""
    return DriverContext(name="head", log=logging.getLogger(log), clock=SystemClock(), **kw)


def head_command(pan: float, tilt: float) -> PanTiltCommand:
    """The command a head driver's ``send`` gets: point at ``(pan, tilt)`` (rad, damn frame;
    the values are not checked, so a test can send garbage)."""
    return PanTiltCommand(source="regard", seq=1, stamp_ns=0, pan=pan, tilt=tilt)


async def until(cond: Callable[[], Any], what: str, timeout: float = 10.0) -> Any:
    """Poll ``cond()`` until it is truthy and return its value; fail after ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while True:
        value = cond()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.01)


class States:
    """Every state a driver reported (each poll drains it)."""

    def __init__(self, drv: HeadDriver) -> None:
        self.drv = drv
        self.seen: list[HeadState] = []

    def poll(self) -> HeadState | None:
        s = self.drv.poll_state()
        if s is not None:
            self.seen.append(s)
        return s

    def any(self, pred: Callable[[HeadState], bool]) -> bool:
        """Whether the next new state satisfies ``pred`` (False when there is none)."""
        s = self.poll()
        return s is not None and pred(s)

    async def where(self, pred: Callable[[HeadState], bool], what: str) -> HeadState:
        """Wait for a new state satisfying ``pred``."""

        def check() -> HeadState | None:
            s = self.poll()
            return s if s is not None and pred(s) else None

        found: HeadState = await until(check, what)
        return found

    @property
    def last(self) -> HeadState:
        return self.seen[-1]


class Rig:
    """An emulator, the driver talking to it, and the states the driver reported."""

    def __init__(self, emu: Any, driver: Any) -> None:
        self.emu = emu
        self.driver = driver
        self.log = States(driver)
        self.states = self.log.seen

    def poll(self) -> HeadState | None:
        return self.log.poll()

    async def state_where(self, cond: Callable[[HeadState], bool], what: str) -> HeadState:
        return await self.log.where(cond, what)
