"""What a :class:`~damn.gate.runtime.GatedBridge` needs from a driver: the driver protocols.

:class:`BridgeDriver` is the life cycle every driver has (``open``,
``poll_state``, ``close``); :class:`CommandDriver` adds ``send(command,
now_ns)`` with the gate's command message as it is. A bridge with its own
driver interface (:class:`damn.bridge.Driver`, :class:`damn.pantilt.HeadDriver`)
refines them. :func:`check_driver` is the check a bridge makes on a driver it
builds or is given.
"""

from __future__ import annotations

from typing import Any, Protocol, TypeVar, runtime_checkable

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
