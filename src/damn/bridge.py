"""The vehicle bridge base (layer 5): drive commands in, actuator commands out, safely.

A :class:`VehicleBridge` is the one process allowed to move the vehicle. It
subscribes to the combined command ``cmd/drive`` (:class:`DriveCommand`) and to
``estop`` (:class:`EStop`), and on every control cycle (``rate_hz`` on the
node clock, so simulated time works) it hands exactly one :class:`DriveCommand`
to a :class:`Driver`, which talks to the real controller (the simulator's
hardware interface, MAVLink, ROS 2 ``cmd_vel``, ...). The safety logic is the
generic :class:`damn.gate.SafetyGate` (shared with other bridges), independent
of the driver; for the vehicle it means:

- **Watchdog.** A command is *fresh* while ``now - arrival <= deadline_s``
  (arrival time on the node clock, not the sender's stamp, so clock offsets
  between machines do not matter). Without a fresh command the bridge commands
  a stop (speed 0, curvature held at the last value sent) and keeps commanding
  it on every cycle; fresh commands resume driving.
- **E-stop.** ``EStop(engaged=True)`` latches at once (a stop is sent
  immediately, not at the next cycle). Only an explicit
  ``EStop(engaged=False)`` releases it; drive commands received while latched
  are discarded, so after a release the vehicle moves only on a command that
  arrives after the release.
- **Limits.** ``|curvature| <= max_curvature``; ``0 <= speed <= max_speed``
  (``-max_reverse_speed <= speed`` when reversing is allowed); per cycle, the
  speed moves away from zero by at most ``max_accel / rate_hz`` and toward zero
  by at most ``max_decel / rate_hz`` (default ``2 * max_accel``); curvature by
  at most ``max_curvature_rate / rate_hz``. ``None`` disables a rate limit.
  Safety stops (watchdog, e-stop) are *not* ramped: they command speed 0 at
  once and leave braking to the controller; driving resumes from speed 0.
- **On arrival** (``on_arrival=True``, off by default). Each accepted command is
  also passed to the driver as soon as it arrives, not only at the next cycle,
  which takes up to one period of latency off the vote-to-actuator chain. The
  cycle still runs (watchdog, state), and the rate limits then apply to the time
  actually elapsed since the previous send, so per second they hold as in
  fixed-rate mode. The driver sees one send per command plus one per cycle.
- **Malformed input never moves the vehicle.** The bus already drops
  payloads that fail to decode or check; :meth:`VehicleBridge.submit` also
  refuses non-finite values, and a refused command does not feed the watchdog.

The state the driver measures is published on ``state/<vehicle>``.
:attr:`VehicleBridge.state` is a :class:`BridgeState` (mode ``idle``,
``driving``, ``watchdog_stop`` or ``estop``), logged on every transition.

Drivers are chosen with the ``driver`` parameter: a name registered in
:attr:`VehicleBridge.drivers` (``bridges.vehicle.VehicleBridge`` registers
``sim``, ``mavlink`` and ``ros2``), a ``module:Class`` entry, or a
:class:`Driver` instance (tests). Every other keyword parameter is passed to
the driver's constructor.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar, Protocol, runtime_checkable

import msgspec

from damn.bus import Bus, Subscription
from damn.gate import BridgeCounters as BridgeCounters
from damn.gate import DriverContext, GatedBridge, GateMode, finite
from damn.geometry import toward
from damn.messages import DriveCommand, NodeStatus, VehicleState
from damn.topics import Topics

BridgeMode = GateMode
"""``idle``: no command yet (or since the last e-stop release); ``driving``:
a fresh command is being followed; ``watchdog_stop``: the last command went
stale; ``estop``: an e-stop is latched."""


@runtime_checkable
class Driver(Protocol):
    """What a vehicle bridge needs from a controller-specific driver.

    Required, in the order the bridge calls them:

    - ``__init__(**params)``: pure configuration (no I/O); every bridge parameter
      that is not the bridge's own. A bad value raises ``ValueError`` naming it.
    - ``open(ctx)``: once, in the bridge's ``setup``, with the
      :class:`VehicleDriverContext` (the only view of the bridge a driver gets;
      keep it). Must not block the event loop (drivers with blocking I/O use
      their own thread).
    - ``send(command, now_ns)``: once per send of the gate (every control
      cycle, plus one per accepted command with ``on_arrival``), with the
      :class:`DriveCommand` to carry out, already checked and limited (its
      ``curvature`` and ``speed`` are what to command; ``source``, ``seq`` and
      ``stamp_ns`` are the arbiter's, or, for a stop the bridge makes itself, see
      :meth:`VehicleBridge.safe_command`); ``now_ns`` is the bridge clock at the
      send. Must never block. Exceptions are counted (``driver_errors``) and
      logged, and the next send goes on.
    - ``poll_state()``: every control cycle; the newest measured state not
      returned before, or None.
    - ``close()``: once, in ``teardown`` (after the gate's last stop, if it was
      driving); must leave the vehicle commanded to stop where the protocol allows
      (unless ``ctx.handed_over()``: a replacement drives, leave it alone), and
      must be safe to call after a failed or missing ``open``.

    Optional hooks (looked up with ``getattr``; a driver without them is fine):

    - ``check_bridge(bridge)``: once, when the :class:`VehicleBridge` is built
      (before anything runs), with the bridge node; it may read ``rate_hz`` and
      ``limits`` and raises ``ValueError`` naming the parameter when it cannot
      work with them (the MAVLink driver refuses ``rate_hz`` <= 2 for PX4).
    - ``info()``: on every status request; ``{name: value}`` shown as
      ``driver.<name>`` in the bridge's NodeStatus info (an exception is shown as
      ``driver.info_error``, never fails the status).
    """

    async def open(self, ctx: VehicleDriverContext) -> None: ...

    def send(self, command: DriveCommand, now_ns: int) -> None: ...

    def poll_state(self) -> VehicleState | None: ...

    async def close(self) -> None: ...


VehicleDriver = Driver
"""The vehicle driver protocol (:class:`Driver`), by its longer name."""


def _check_limit(name: str, value: float | None, *, optional: bool = False) -> None:
    if value is None and optional:
        return
    if value is None or not finite(value) or value < 0:
        raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")


@dataclass(frozen=True, slots=True)
class Limits:
    """Command limits (SI units); ``None`` disables a rate limit."""

    max_speed: float = 2.0
    max_reverse_speed: float = 0.0
    max_curvature: float = 1.0
    max_accel: float | None = 1.0
    max_decel: float | None = None
    max_curvature_rate: float | None = 1.0

    def __post_init__(self) -> None:
        _check_limit("max_speed", self.max_speed)
        _check_limit("max_reverse_speed", self.max_reverse_speed)
        _check_limit("max_curvature", self.max_curvature)
        _check_limit("max_accel", self.max_accel, optional=True)
        _check_limit("max_decel", self.max_decel, optional=True)
        _check_limit("max_curvature_rate", self.max_curvature_rate, optional=True)

    @property
    def decel(self) -> float | None:
        """The speed-toward-zero limit: ``max_decel``, else ``2 * max_accel``."""
        if self.max_decel is not None:
            return self.max_decel
        return None if self.max_accel is None else 2.0 * self.max_accel

    def clip(self, curvature: float, speed: float) -> tuple[float, float]:
        """Clip to the curvature and speed envelopes."""
        k = min(max(curvature, -self.max_curvature), self.max_curvature)
        v = min(max(speed, -self.max_reverse_speed), self.max_speed)
        return k, v + 0.0  # +0.0 turns -0.0 into 0.0

    def step(
        self, prev: tuple[float, float], target: tuple[float, float], dt: float
    ) -> tuple[float, float]:
        """Move from ``prev`` toward ``target`` (both ``(curvature, speed)``) in ``dt`` s."""
        pk, pv = prev
        tk, tv = target
        k = toward(
            pk, tk, None if self.max_curvature_rate is None else self.max_curvature_rate * dt
        )
        if pv * tv < 0:  # reversing direction: come to a stop first
            tv = 0.0
        if abs(tv) > abs(pv):
            v = toward(pv, tv, None if self.max_accel is None else self.max_accel * dt)
        else:
            decel = self.decel
            v = toward(pv, tv, None if decel is None else decel * dt)
        return k, v


@dataclass(frozen=True, slots=True, kw_only=True)
class VehicleDriverContext(DriverContext):
    """The vehicle bridge as its driver sees it: a :class:`~damn.gate.DriverContext`
    (``name``, ``log``, ``clock``, ``handed_over()``) plus what vehicle drivers read.
    Built once by :meth:`VehicleBridge.driver_context`, in ``setup``."""

    bus: Bus
    """The bridge's bus: typed publishers and subscriptions (the simulator's ``hw``
    keys), ``bus.transport`` for raw bytes (CDR ``cmd_vel``) and queryables."""
    topics: Topics
    """The bridge's key expressions (``topics.hw(...)``, ``topics.prefix``)."""
    role: str
    """The bridge's role (``"bridge"``): with ``name``, the node's own keys."""
    limits: Limits
    """The bridge's command limits (a driver may ramp as the bridge does)."""
    rate_hz: float
    """The bridge's control cycle (Hz): ``send`` comes at least this often while open."""
    status: Callable[[], NodeStatus]
    """The bridge's NodeStatus now (a driver answering a query with it)."""


@dataclass(frozen=True, slots=True)
class BridgeState:
    """What the bridge is doing, and since when (node clock, ns)."""

    mode: BridgeMode
    since_ns: int
    reason: str = ""
    curvature: float = 0.0
    """Last curvature sent to the driver (1/m)."""
    speed: float = 0.0
    """Last speed sent to the driver (m/s)."""
    estop_source: str = ""

    def as_info(self) -> dict[str, str]:
        return {
            "mode": self.mode,
            "mode_since_ns": str(self.since_ns),
            "mode_reason": self.reason,
            "curvature": f"{self.curvature:.6g}",
            "speed": f"{self.speed:.6g}",
            "estop_source": self.estop_source,
        }


class VehicleBridge(GatedBridge[DriveCommand, VehicleState, Driver]):
    """Turns ``cmd/drive`` into controller commands, with watchdog, e-stop and limits.

    Parameters (all keyword): ``driver`` (registered name, ``module:Class``,
    or a :class:`Driver`), ``rate_hz`` (control cycle, 20), ``deadline_s``
    (watchdog, 0.5), ``vehicle`` (state topic name, ``"vehicle"``), the
    :class:`Limits` fields (``max_speed`` 2.0, ``max_reverse_speed`` 0.0,
    ``max_curvature`` 1.0, ``max_accel`` 1.0, ``max_decel`` None = 2*max_accel,
    ``max_curvature_rate`` 1.0), ``command`` (the drive command topic's
    arbiter name, ``"drive"``), ``start_estopped`` (False: when True the
    bridge starts latched and needs an explicit release before it moves),
    ``on_arrival`` (False: when True every accepted command is also sent at
    once, between cycles); any other keyword goes to the driver.

    The safety rules are its :class:`~damn.gate.SafetyGate`'s (``self.gate``);
    this class is the gate's policy for :class:`DriveCommand`: finite values,
    the stop holds the last curvature at speed 0, :class:`Limits` clip and ramp.
    """

    command_kind: ClassVar[str] = "drive"
    state_kind: ClassVar[str] = "vehicle"

    def __init__(
        self,
        name: str,
        *,
        ns: str | None = None,
        driver: str | Driver = "sim",
        rate_hz: float = 20.0,
        deadline_s: float = 0.5,
        vehicle: str = "vehicle",
        command: str = "drive",
        max_speed: float = 2.0,
        max_reverse_speed: float = 0.0,
        max_curvature: float = 1.0,
        max_accel: float | None = 1.0,
        max_decel: float | None = None,
        max_curvature_rate: float | None = 1.0,
        start_estopped: bool = False,
        on_arrival: bool = False,
        **driver_params: Any,
    ) -> None:
        super().__init__(
            name,
            ns=ns,
            command_type=DriveCommand,
            state_type=VehicleState,
            command=command,
            state_name=vehicle,
            rate_hz=rate_hz,
            deadline_s=deadline_s,
            start_estopped=start_estopped,
            on_arrival=on_arrival,
        )
        self.vehicle = vehicle
        self.limits = Limits(
            max_speed=max_speed,
            max_reverse_speed=max_reverse_speed,
            max_curvature=max_curvature,
            max_accel=max_accel,
            max_decel=max_decel,
            max_curvature_rate=max_curvature_rate,
        )
        self.driver_name, self.driver = self.make_driver(driver, driver_params)
        self._stopped = DriveCommand(source=self.name, seq=0, stamp_ns=0, curvature=0.0, speed=0.0)
        check = getattr(self.driver, "check_bridge", None)
        if callable(check):
            check(self)  # ValueError naming the parameter, before anything runs

    def driver_context(self) -> VehicleDriverContext:
        """What the driver's ``open`` gets: this bridge's :class:`VehicleDriverContext`."""
        return VehicleDriverContext(
            name=self.name,
            log=self.log,
            clock=self.clock,
            handed_over=lambda: self.handed_over,
            bus=self.bus,
            topics=self.topics,
            role=self.role,
            limits=self.limits,
            rate_hz=self.rate_hz,
            status=self.status,
        )

    @property
    def state(self) -> BridgeState:
        """What the bridge is doing (the gate's state and the last command sent)."""
        g, sent = self.gate.state, self.gate.last_sent
        return BridgeState(
            mode=g.mode,
            since_ns=g.since_ns,
            reason=g.reason,
            curvature=sent.curvature,
            speed=sent.speed,
            estop_source=g.estop_source,
        )

    @property
    def _drive(self) -> Subscription[DriveCommand]:
        """The drive command subscription (``damn.navbench`` drains it directly)."""
        return self._commands

    # ------------------------------------------------------------------ the gate's policy

    def check_command(self, cmd: DriveCommand) -> bool:
        return finite(cmd.curvature, cmd.speed)

    def safe_command(self, last: DriveCommand | None) -> DriveCommand:
        """The bridge's own stop: speed 0, curvature held at the last value sent (0
        before any send). A command message from this bridge (``source`` its name,
        ``seq`` 0, ``stamp_ns`` 0: it answers no arbiter command), so a driver can
        tell a safety stop (watchdog, e-stop, shutdown) from an arbiter's."""
        if last is None:
            return self._stopped
        return msgspec.structs.replace(self._stopped, curvature=last.curvature)

    def seed_command(self, state: VehicleState | None) -> DriveCommand | None:
        """Taking over from another bridge: the limits start from the measured motion."""
        if state is None:
            return None
        k, v = self.limits.clip(state.curvature, state.speed)
        return msgspec.structs.replace(self._stopped, curvature=k, speed=v)

    def limit_command(self, prev: DriveCommand, target: DriveCommand, dt: float) -> DriveCommand:
        k, v = self.limits.step(
            (prev.curvature, prev.speed), self.limits.clip(target.curvature, target.speed), dt
        )
        return msgspec.structs.replace(target, curvature=k, speed=v)

    def command_source(self, cmd: DriveCommand) -> str:
        return cmd.source

    def is_stop(self, cmd: DriveCommand) -> bool:
        return cmd.speed == 0.0

    def command_info(self, cmd: DriveCommand) -> dict[str, str]:
        return {"curvature": f"{cmd.curvature:.6g}", "speed": f"{cmd.speed:.6g}"}

    def send_command(self, cmd: DriveCommand, now_ns: int) -> None:
        self.driver.send(cmd, now_ns)

    def describe_limits(self) -> object:
        return self.limits
