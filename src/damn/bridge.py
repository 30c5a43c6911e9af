"""The vehicle bridge base (layer 5): drive commands in, actuator commands out, safely.

A :class:`VehicleBridge` is the one process allowed to move the vehicle. It
subscribes to the combined command ``cmd/drive`` (:class:`DriveCommand`) and to
``estop`` (:class:`EStop`), and on every control cycle (``rate_hz`` on the
node clock, so simulated time works) it hands exactly one ``(curvature, speed)``
to a :class:`Driver`, which talks to the real controller (the simulator's
hardware interface, MAVLink, ROS 2 ``cmd_vel``, ...). The safety logic lives
here, once, independent of the driver:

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

import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any, ClassVar, Literal, Protocol, runtime_checkable

from damn.bus import Publisher, Subscription
from damn.clock import NS
from damn.messages import DriveCommand, EStop, VehicleState, WireError
from damn.node import Node, load_entry

BridgeMode = Literal["idle", "driving", "watchdog_stop", "estop"]
"""``idle``: no command yet (or since the last e-stop release); ``driving``:
a fresh command is being followed; ``watchdog_stop``: the last command went
stale; ``estop``: an e-stop is latched."""


@runtime_checkable
class Driver(Protocol):
    """What a vehicle bridge needs from a controller-specific driver.

    ``__init__`` is pure configuration (no I/O). ``open`` runs once in the
    bridge's ``setup`` (it must not block the event loop; drivers with blocking
    I/O use their own thread). ``send`` is called once per control cycle and
    must never block. ``poll_state`` returns the newest measured state not
    returned before, or None. ``close`` must leave the vehicle commanded to
    stop where the protocol allows, and must be safe to call after a failed
    or missing ``open``.
    """

    async def open(self, bridge: VehicleBridge) -> None: ...

    def send(self, curvature: float, speed: float, now_ns: int) -> None: ...

    def poll_state(self) -> VehicleState | None: ...

    async def close(self) -> None: ...


def _finite(*values: float) -> bool:
    return all(isinstance(v, (int, float)) and math.isfinite(v) for v in values)


def _check_limit(name: str, value: float | None, *, optional: bool = False) -> None:
    if value is None and optional:
        return
    if value is None or not _finite(value) or value < 0:
        raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")


def _check_driver(drv: object, what: str) -> None:
    for method in ("open", "send", "poll_state", "close"):
        if not callable(getattr(drv, method, None)):
            raise ValueError(f"driver {what!r} has no {method}() method")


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
        k = _toward(
            pk, tk, None if self.max_curvature_rate is None else self.max_curvature_rate * dt
        )
        if pv * tv < 0:  # reversing direction: come to a stop first
            tv = 0.0
        if abs(tv) > abs(pv):
            v = _toward(pv, tv, None if self.max_accel is None else self.max_accel * dt)
        else:
            decel = self.decel
            v = _toward(pv, tv, None if decel is None else decel * dt)
        return k, v


def _toward(cur: float, target: float, max_step: float | None) -> float:
    if max_step is None:
        return target
    return cur + min(max(target - cur, -max_step), max_step)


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


@dataclass
class BridgeCounters:
    """Monotonic counters of one bridge (in its NodeStatus info)."""

    commands: int = 0
    """Drive commands accepted."""
    rejected: int = 0
    """Drive commands refused by the bridge itself (non-finite values)."""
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
    states: int = 0
    """Vehicle states published."""
    bad_states: int = 0
    driver_errors: int = 0

    def as_info(self) -> dict[str, str]:
        return {k: str(v) for k, v in self.__dict__.items()}


@dataclass
class _Latest:
    cmd: DriveCommand | None = None
    arrival_ns: int = 0


class VehicleBridge(Node):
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
    """

    role: ClassVar[str] = "bridge"
    drivers: ClassVar[Mapping[str, str]] = {}
    """Short driver names -> ``module:Class`` entries (subclasses fill it)."""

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
        super().__init__(name, ns=ns)
        if not (_finite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate_hz must be > 0, got {rate_hz!r}")
        if not (_finite(deadline_s) and deadline_s > 0):
            raise ValueError(f"deadline_s must be > 0, got {deadline_s!r}")
        self.rate_hz = float(rate_hz)
        self.period_s = 1.0 / self.rate_hz
        self.deadline_s = float(deadline_s)
        self.deadline_ns = int(deadline_s * NS)
        self.vehicle = vehicle
        self.command_topic = command
        self.on_arrival = bool(on_arrival)
        self.limits = Limits(
            max_speed=max_speed,
            max_reverse_speed=max_reverse_speed,
            max_curvature=max_curvature,
            max_accel=max_accel,
            max_decel=max_decel,
            max_curvature_rate=max_curvature_rate,
        )
        self.driver_name, self.driver = self._make_driver(driver, driver_params)
        self.counters = BridgeCounters()
        self.state = BridgeState(mode="idle", since_ns=0, reason="no command yet")
        self.latched = False
        """True while an e-stop is latched."""
        if start_estopped:
            self.latched = True
            self.state = BridgeState(
                mode="estop", since_ns=0, reason="started e-stopped", estop_source=self.name
            )
        self._latest = _Latest()
        self._k = 0.0  # last curvature sent
        self._v = 0.0  # last speed sent
        self._sent_ns: int | None = None  # when they were sent (node clock)
        self._opened = False
        self._last_error_log = 0.0

    # ------------------------------------------------------------------ configuration

    def _make_driver(self, spec: str | Driver, params: dict[str, Any]) -> tuple[str, Driver]:
        if not isinstance(spec, str):
            if params:
                raise TypeError(f"driver parameters {sorted(params)} given with a driver object")
            _check_driver(spec, type(spec).__name__)
            return type(spec).__name__, spec
        entry = self.drivers.get(spec, spec)
        if ":" not in entry:
            known = ", ".join(sorted(self.drivers)) or "none registered"
            raise ValueError(f"unknown driver {spec!r} (known: {known}; or give 'module:Class')")
        factory = load_entry(entry)
        if not callable(factory):
            raise ValueError(f"driver {entry!r} is not callable")
        drv = factory(**params)  # TypeError on bad parameters: reported by make_node
        _check_driver(drv, entry)
        return spec, drv

    def info(self) -> dict[str, str]:
        out = {
            "driver": self.driver_name,
            "latched": "1" if self.latched else "0",
            "on_arrival": "1" if self.on_arrival else "0",
        }
        out.update(self.state.as_info())
        out.update(self.counters.as_info())
        driver_info = getattr(self.driver, "info", None)
        if callable(driver_info):
            try:
                out.update({f"driver.{k}": str(v) for k, v in driver_info().items()})
            except Exception as e:  # status must never fail because of a driver
                out["driver.info_error"] = repr(e)
        return out

    # ------------------------------------------------------------------ lifecycle

    async def setup(self) -> None:
        t = self.topics
        self.state = replace(self.state, since_ns=self.clock.now_ns())
        self._drive: Subscription[DriveCommand] = self.bus.subscribe(
            t.cmd(self.command_topic), DriveCommand, delivery="latest"
        )
        self._estop: Subscription[EStop] = self.bus.subscribe(t.estop, EStop, delivery="fifo")
        self._state_pub: Publisher[VehicleState] = self.bus.publisher(
            t.state(self.vehicle), VehicleState
        )
        await self.driver.open(self)
        self._opened = True
        self.log.info(
            "driver %s open; %g Hz, deadline %g s, limits %s",
            self.driver_name,
            self.rate_hz,
            self.deadline_s,
            self.limits,
        )
        await self._ask_estop_state()
        self.spawn(self._read_estop(), name="estop")
        self.spawn(self._read_drive(), name="drive")

    async def _ask_estop_state(self) -> None:
        """A bridge that starts after an e-stop was engaged must not drive: ask whoever
        holds the e-stop state (the supervisor) and latch if it is engaged."""
        for msg in await self.bus.query(self.topics.estop_state, EStop, timeout=0.5):
            if msg.engaged:
                self.on_estop(msg)

    async def run(self) -> None:
        await self.every(self.rate_hz, self.cycle)

    async def teardown(self) -> None:
        if not self._opened:
            await self.driver.close()
            return
        try:
            self._set_mode("idle", "shutdown", self.clock.now_ns())
            self._send(self._k, 0.0, self.clock.now_ns())
        finally:
            await self.driver.close()
            self._opened = False

    # ------------------------------------------------------------------ inputs

    async def _read_drive(self) -> None:
        while True:
            _, cmd = await self._drive.recv()
            if self.submit(cmd) and self.on_arrival:
                self.forward()

    async def _read_estop(self) -> None:
        while True:
            _, msg = await self._estop.recv()
            self.on_estop(msg)

    def submit(self, cmd: DriveCommand) -> bool:
        """Take one drive command (what the subscription does for each message;
        usable in-process from ``setup`` on).

        Returns False when it is refused (non-finite values) or discarded
        (e-stop latched); a refused command does not feed the watchdog.
        """
        if not _finite(cmd.curvature, cmd.speed):
            self.counters.rejected += 1
            return False
        if self.latched:
            self.counters.discarded_while_estop += 1
            return False
        self.counters.commands += 1
        self._latest.cmd = cmd
        self._latest.arrival_ns = self.clock.now_ns()
        return True

    def on_estop(self, msg: EStop) -> None:
        """Latch (engaged) or release an e-stop; a latch commands a stop at once."""
        now = self.clock.now_ns()
        if msg.engaged:
            if self.latched:
                return
            self.latched = True
            self.counters.estop_latched += 1
            self._latest.cmd = None
            why = f"e-stop by {msg.source}" + (f": {msg.reason}" if msg.reason else "")
            self._set_mode("estop", why, now, estop_source=msg.source)
            if self._opened:
                self._send(self._k, 0.0, now)
        elif self.latched:
            self.latched = False
            self.counters.estop_released += 1
            self._latest.cmd = None  # move again only on a command that arrives from now on
            self._set_mode("idle", f"e-stop released by {msg.source}", now)

    # ------------------------------------------------------------------ control cycle

    def decide(self, now_ns: int) -> tuple[BridgeMode, str, DriveCommand | None]:
        """The mode for this cycle, a reason, and the command to follow (if driving)."""
        if self.latched:
            return "estop", self.state.reason, None
        cmd = self._latest.cmd
        if cmd is None:
            reason = self.state.reason if self.state.mode == "idle" else "no command"
            return "idle", reason, None
        age_ns = now_ns - self._latest.arrival_ns
        if age_ns > self.deadline_ns:
            return "watchdog_stop", f"no command for {age_ns / NS:.3f} s", None
        return "driving", f"following {cmd.source}", cmd

    def cycle(self) -> None:
        """One control cycle: decide, limit, send, publish the measured state."""
        now = self.clock.now_ns()
        mode, reason, cmd = self.decide(now)
        k, v = self._limited(cmd, now) if cmd is not None else (self._k, 0.0)
        self._set_mode(mode, reason, now)
        self._send(k, v, now)
        self._publish_state()

    def forward(self) -> bool:
        """Send the newest command now, between cycles (``on_arrival``); False when
        there is nothing to drive (latched, idle or stale: the cycle handles those)."""
        now = self.clock.now_ns()
        mode, reason, cmd = self.decide(now)
        if cmd is None:
            return False
        self._set_mode(mode, reason, now)
        k, v = self._limited(cmd, now)
        self.counters.forwards += 1
        self._send(k, v, now)
        return True

    def _limited(self, cmd: DriveCommand, now_ns: int) -> tuple[float, float]:
        """``cmd`` clipped, then rate-limited over the time since the previous send
        (one period in fixed-rate mode, as the cycle is the only sender there)."""
        dt = self.period_s
        if self.on_arrival and self._sent_ns is not None:
            dt = min(self.period_s, max(0.0, (now_ns - self._sent_ns) / NS))
        target = self.limits.clip(cmd.curvature, cmd.speed)
        return self.limits.step((self._k, self._v), target, dt)

    def _send(self, curvature: float, speed: float, now_ns: int) -> None:
        if not _finite(curvature, speed):  # cannot happen; never pass garbage on
            curvature, speed = 0.0, 0.0
        self._k, self._v = curvature, speed
        self._sent_ns = now_ns
        self.counters.sends += 1
        if speed == 0.0:
            self.counters.stop_sends += 1
        self.state = replace(self.state, curvature=curvature, speed=speed)
        try:
            self.driver.send(curvature, speed, now_ns)
        except Exception as e:
            self.counters.driver_errors += 1
            self._log_error("driver send failed: %r", e)

    def _publish_state(self) -> None:
        try:
            st = self.driver.poll_state()
        except Exception as e:
            self.counters.driver_errors += 1
            self._log_error("driver poll_state failed: %r", e)
            return
        if st is None:
            return
        try:
            st.check()
        except WireError as e:
            self.counters.bad_states += 1
            self._log_error("driver produced a bad vehicle state: %s", e)
            return
        self._state_pub.publish(st)
        self.counters.states += 1

    def _set_mode(
        self, mode: BridgeMode, reason: str, now_ns: int, *, estop_source: str | None = None
    ) -> None:
        if mode == self.state.mode:
            return
        prev = self.state.mode
        if mode == "watchdog_stop":
            self.counters.stops_by_watchdog += 1
        self.state = replace(
            self.state,
            mode=mode,
            since_ns=now_ns,
            reason=reason,
            estop_source=estop_source if estop_source is not None else "",
        )
        log = self.log.warning if mode in ("watchdog_stop", "estop") else self.log.info
        log("mode %s -> %s (%s)", prev, mode, reason)

    def _log_error(self, fmt: str, *args: Any) -> None:
        now = time.monotonic()
        if now - self._last_error_log >= 2.0:
            self._last_error_log = now
            self.log.error(fmt, *args)
