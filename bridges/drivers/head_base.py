"""What every pan-tilt device driver shares (:class:`HeadDriverBase`).

A device driver (FLIR PTU, Pelco-D, VISCA, MAVLink gimbal) runs one asyncio
task that writes the newest target and reads the device; the bridge calls
:meth:`~HeadDriverBase.poll_state` every cycle. The base holds that hand-off
(the newest measured :class:`~damn.messages.HeadState`, returned once), the
task's start and stop, and whether the bridge was handed over to a
replacement (then a driver leaves the device as it is on close).
"""

from __future__ import annotations

import asyncio
from collections.abc import Coroutine
from typing import Any

from damn.messages import HeadState


class HeadDriverBase:
    """The newest-state hand-off and the device task of a head driver."""

    def __init__(self) -> None:
        self._bridge: Any = None
        self._task: asyncio.Task[None] | None = None
        self._state: HeadState | None = None
        self._fresh = False

    def _start(self, run: Coroutine[Any, Any, None], what: str) -> None:
        """Start the device task (named after the bridge and ``what``)."""
        name = getattr(self._bridge, "name", "head")
        self._task = asyncio.create_task(run, name=f"{name}-{what}")

    async def _stop(self) -> None:
        """Cancel the device task and wait for it (safe when none runs).

        Cancelled again until it ends: on Python 3.11 ``asyncio.wait_for`` returns the
        inner result, swallowing the cancellation, when both come at once (a read that
        completes as the bridge closes), and the task would go on forever."""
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
        return bool(getattr(self._bridge, "handed_over", False))

    def _put(self, state: HeadState) -> None:
        """A new measured state, for the next :meth:`poll_state`."""
        self._state = state
        self._fresh = True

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
        now = int(self._bridge.clock.now_ns()) if stamp_ns is None else stamp_ns
        self._put(
            HeadState(
                stamp_ns=now,
                pan=pan,
                tilt=tilt,
                pan_rate=pan_rate,
                tilt_rate=tilt_rate,
                fault=fault,
            )
        )

    def poll_state(self) -> HeadState | None:
        """The newest measured state not returned before, or None."""
        if not self._fresh:
            return None
        self._fresh = False
        return self._state
