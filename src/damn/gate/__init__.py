"""The safety gate (layer 5): watchdog, e-stop latch and limits for any actuator command.

Every bridge that moves something (the vehicle, a pan-tilt camera head, ...)
follows the same rules between the arbiter's commands and the driver. They
live here once, generic over the command type ``C``:

- :class:`SafetyGate` is the pure decision logic, synchronous and bus-free:
  feed it commands, e-stops and ``now_ns``; on every :meth:`SafetyGate.cycle`
  it hands exactly one command to its *sink* (the driver).
- :class:`GatePolicy` is what a command type supplies: whether a command is
  usable (:meth:`~GatePolicy.check_command`: finite values; optionally more in
  :meth:`~GatePolicy.accept_command`), the safe command
  (:meth:`~GatePolicy.safe_command`, from the last one sent: a vehicle stops, a
  head holds its position), and the limits
  (:meth:`~GatePolicy.limit_command`: clip, then move from the previous command
  toward the target by at most what the rate limits allow in ``dt`` seconds).
- :class:`GatedBridge` is the async :class:`~damn.node.Node` around a gate:
  subscriptions (``cmd/<command>``, newest wins, and ``estop``), the start-up
  ``estop/state`` query, the control cycle at ``rate_hz``, the driver
  (registered name, ``module:Class`` or instance), measured state republished
  on ``state/<name>``, status info. :class:`damn.bridge.VehicleBridge` is one.

The package by concept: :mod:`damn.gate.policy` (:class:`GatePolicy`, :data:`GateMode`,
:class:`GateState`, the counters, :func:`finite`), :mod:`damn.gate.safety`
(:class:`SafetyGate`), :mod:`damn.gate.drivers` (:class:`BridgeDriver`,
:class:`CommandDriver`, :class:`DriverContext`), :mod:`damn.gate.runtime` (:class:`GatedBridge`,
:data:`ENV_STANDBY`). Every name is importable from ``damn.gate``.

The rules (:class:`SafetyGate`):

- **Watchdog.** A command is *fresh* while ``now - arrival <= deadline_s``
  (arrival on the node clock, not the sender's stamp). Without a fresh command
  the gate sends ``safe_command(last sent)`` and keeps sending it on every
  cycle (mode ``watchdog_stop``); fresh commands resume.
- **E-stop.** ``EStop(engaged=True)`` latches at once and sends the safe
  command immediately (once the gate is open). Only ``EStop(engaged=False)``
  releases it; commands received while latched are discarded, and a release
  forgets the last command, so motion resumes only on a command that arrives
  after the release. ``start_estopped`` starts latched.
- **Limits.** Every command sent while following is
  ``limit_command(previous sent, target, dt)`` with ``dt`` one period; with
  ``on_arrival`` the time actually elapsed since the previous send (at most one
  period), so rate limits hold per second whichever path sends. Safe commands
  are not ramped.
- **On arrival** (``on_arrival=True``): :meth:`SafetyGate.forward` sends each
  accepted command at once, between cycles; the cycle still runs (watchdog).
- **Malformed input never moves anything.** A command failing
  ``accept_command`` is refused and counted (``rejected``), and does not feed
  the watchdog; an outgoing command failing ``check_command`` (cannot happen
  with a sane policy) is replaced by ``safe_command(None)``.

Modes (:data:`GateMode`): ``idle`` (no command yet, or since the last release),
``driving`` (following a fresh command), ``watchdog_stop``, ``estop``; each
transition is logged (``mode <old> -> <new> (<reason>)``).
"""

from __future__ import annotations

from damn.gate.drivers import BridgeDriver, CommandDriver, DriverContext, check_driver
from damn.gate.policy import (
    BridgeCounters,
    GateCounters,
    GateMode,
    GatePolicy,
    GateState,
    check_positive,
    finite,
)
from damn.gate.runtime import ENV_STANDBY, GatedBridge
from damn.gate.safety import SafetyGate

__all__ = [
    "ENV_STANDBY",
    "BridgeCounters",
    "BridgeDriver",
    "CommandDriver",
    "DriverContext",
    "GateCounters",
    "GateMode",
    "GatePolicy",
    "GateState",
    "GatedBridge",
    "SafetyGate",
    "check_driver",
    "check_positive",
    "finite",
]
