"""What a :class:`~damn.gate.runtime.GatedBridge` and its driver know of each other.

:class:`BridgeDriver` is the life cycle every driver has (``open``,
``poll_state``, ``close``); :class:`CommandDriver` adds ``send(command,
now_ns)`` with the gate's command message as it is. A bridge with its own
driver interface (:class:`damn.bridge.Driver`, :class:`damn.pantilt.HeadDriver`)
refines them. :func:`check_driver` is the check a bridge makes on a driver it
builds or is given.

:class:`DriverContext` is what a driver may use of its bridge: the bridge's
name (task names, log lines), its logger, its clock (state stamps, a poll
loop), and whether a replacement bridge has taken over the device (then close
leaves the device as it is). A driver keeps ``DriverContext.of(bridge)`` from
``open``; a bridge whose drivers need more hands them a subclass
(:class:`damn.bridge.VehicleDriverContext`). Tests build a context directly.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol, TypeVar, runtime_checkable

from damn.clock import Clock

S_co = TypeVar("S_co", covariant=True)
C_contra = TypeVar("C_contra", contravariant=True)


@runtime_checkable
class BridgeDriver(Protocol[S_co]):
    """What a :class:`GatedBridge` needs from every driver (its subclass calls the
    driver's ``send``, whatever its signature).

    ``__init__`` is pure configuration (no I/O). ``open`` runs once in the
    bridge's ``setup`` (it must not block the event loop). ``poll_state`` returns
    the newest measured state not returned before, or None. ``close`` must leave
    the device commanded safe where the protocol allows, and must be safe to call
    after a failed or missing ``open``.
    """

    async def open(self, bridge: Any) -> None: ...

    def poll_state(self) -> S_co | None: ...

    async def close(self) -> None: ...


@runtime_checkable
class CommandDriver(BridgeDriver[S_co], Protocol[C_contra, S_co]):
    """A driver that takes the gate's command as it is: ``send(command, now_ns)``,
    called once per send of the gate; it must never block."""

    def send(self, command: C_contra, now_ns: int) -> None: ...


def check_driver(drv: object, what: str) -> None:
    """``ValueError`` naming ``what`` unless ``drv`` has the four driver methods."""
    for method in ("open", "send", "poll_state", "close"):
        if not callable(getattr(drv, method, None)):
            raise ValueError(f"driver {what!r} has no {method}() method")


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
        or ``bridge`` itself when it already is one (of any subclass)."""
        if isinstance(bridge, DriverContext):
            return bridge
        return DriverContext(
            name=str(bridge.name),
            log=bridge.log,
            clock=bridge.clock,
            handed_over=lambda: bool(getattr(bridge, "handed_over", False)),
        )
