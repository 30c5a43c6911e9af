"""What a command type supplies to a safety gate, and what the gate reports.

:class:`GatePolicy` is the pure per-command-type part of a
:class:`~damn.gate.safety.SafetyGate`: validity (:meth:`~GatePolicy.check_command`,
:meth:`~GatePolicy.accept_command`), the safe command
(:meth:`~GatePolicy.safe_command`) and the limits
(:meth:`~GatePolicy.limit_command`). :data:`GateMode`, :class:`GateState` and the
counters (:class:`GateCounters`, :class:`BridgeCounters`) are what a gate (and
its bridge) shows in logs and in NodeStatus info.
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass
from typing import Generic, Literal, TypeVar

C = TypeVar("C")
"""The command type of a gate (any value; a bridge's is a Message)."""

GateMode = Literal["idle", "driving", "watchdog_stop", "estop"]
"""``idle``: no command yet (or since the last e-stop release); ``driving``:
a fresh command is being followed; ``watchdog_stop``: the last command went
stale; ``estop``: an e-stop is latched."""


def finite(*values: float) -> bool:
    """True when every value is a real, finite int or float (a command a driver can use)."""
    return all(isinstance(v, (int, float)) and math.isfinite(v) for v in values)


def check_positive(name: str, value: float) -> None:
    """``ValueError`` naming ``name`` unless ``value`` is a finite number > 0."""
    if not (finite(value) and value > 0):
        raise ValueError(f"{name} must be > 0, got {value!r}")


class GatePolicy(abc.ABC, Generic[C]):
    """What a command type supplies to a :class:`SafetyGate` (pure, no I/O)."""

    @abc.abstractmethod
    def check_command(self, cmd: C) -> bool:
        """True when ``cmd``'s values are usable (finite, in the type's domain).
        Also the last guard on every outgoing command."""

    def accept_command(self, cmd: C, now_ns: int) -> bool:
        """True when an incoming ``cmd`` is taken (default: :meth:`check_command`;
        override to refuse more, e.g. stamps too old)."""
        return self.check_command(cmd)

    @abc.abstractmethod
    def safe_command(self, last: C | None) -> C:
        """The command that stops (or holds), given the last one sent (None: none yet)."""

    @abc.abstractmethod
    def limit_command(self, prev: C, target: C, dt: float) -> C:
        """``target`` clipped to the envelope, then moved from ``prev`` (the last
        command sent) by at most what the rate limits allow in ``dt`` seconds."""

    def command_source(self, cmd: C) -> str:
        """Who sent ``cmd`` (for the ``following <source>`` reason)."""
        return str(getattr(cmd, "source", ""))

    def is_stop(self, cmd: C) -> bool:
        """True when sending ``cmd`` is a stop (counted in ``stop_sends``)."""
        return bool(cmd == self.safe_command(cmd))

    def command_info(self, cmd: C) -> dict[str, str]:
        """Status info of the last command sent (default: none)."""
        return {}


@dataclass(frozen=True, slots=True)
class GateState:
    """What the gate is doing, and since when (node clock, ns)."""

    mode: GateMode
    since_ns: int
    reason: str = ""
    estop_source: str = ""


@dataclass
class GateCounters:
    """Monotonic counters of one gate (in its bridge's NodeStatus info)."""

    commands: int = 0
    """Commands accepted."""
    rejected: int = 0
    """Commands refused by the gate itself (``accept_command`` false: non-finite values)."""
    discarded_while_estop: int = 0
    stops_by_watchdog: int = 0
    """Transitions into ``watchdog_stop``."""
    estop_latched: int = 0
    """Times an e-stop latched."""
    estop_released: int = 0
    sends: int = 0
    forwards: int = 0
    """Sends made on arrival, between cycles (``on_arrival``)."""
    stop_sends: int = 0

    def as_info(self) -> dict[str, str]:
        return {k: str(v) for k, v in self.__dict__.items()}


@dataclass
class BridgeCounters(GateCounters):
    """A gate's counters plus those of its bridge's state path and driver."""

    states: int = 0
    """States published."""
    bad_states: int = 0
    driver_errors: int = 0
