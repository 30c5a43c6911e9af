"""What a device driver may use of its bridge: :class:`DriverContext`.

A bridge hands its driver ``open(bridge)``; the driver keeps only a
:class:`DriverContext` made from it (:meth:`DriverContext.of`): the bridge's
name (task names, log lines), its logger, its clock (state stamps, the poll
loop), and whether a replacement bridge has taken over the device (then close
leaves the device as it is). Tests build the context directly.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from damn.clock import Clock


def _never() -> bool:
    return False


@dataclass(frozen=True, slots=True)
class DriverContext:
    """The bridge as its driver sees it (frozen: a driver cannot change its bridge)."""

    name: str
    """The bridge's name: names the driver's task and its log lines."""
    log: logging.Logger
    clock: Clock
    """The bridge's clock: stamps every measured state and paces a polling driver."""
    handed_over: Callable[[], bool] = _never
    """True once a replacement bridge drives the device: close leaves it as it is."""

    @classmethod
    def of(cls, bridge: Any) -> DriverContext:
        """The context of a bridge node (``name``, ``log``, ``clock``, ``handed_over``),
        or ``bridge`` itself when it already is one."""
        if isinstance(bridge, DriverContext):
            return bridge
        return cls(
            name=str(bridge.name),
            log=bridge.log,
            clock=bridge.clock,
            handed_over=lambda: bool(getattr(bridge, "handed_over", False)),
        )
