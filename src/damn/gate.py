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

import abc
import logging
import math
import os
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from typing import Any, ClassVar, Generic, Literal, Protocol, TypeVar, runtime_checkable

from damn.bus import Publisher, Subscription
from damn.clock import NS
from damn.messages import EStop, Handover, Message, WireError
from damn.node import Node, load_entry
from damn.wiring import Port, Wiring

C = TypeVar("C")
"""The command type of a gate (any value; a bridge's is a Message)."""
CM = TypeVar("CM", bound=Message)
SM = TypeVar("SM", bound=Message)
D = TypeVar("D", bound="BridgeDriver[Any]")
S_co = TypeVar("S_co", covariant=True)
C_contra = TypeVar("C_contra", contravariant=True)

GateMode = Literal["idle", "driving", "watchdog_stop", "estop"]
"""``idle``: no command yet (or since the last e-stop release); ``driving``:
a fresh command is being followed; ``watchdog_stop``: the last command went
stale; ``estop``: an e-stop is latched."""

_log = logging.getLogger("damn.gate")


def finite(*values: float) -> bool:
    """True when every value is a real, finite int or float (a command a driver can use)."""
    return all(isinstance(v, (int, float)) and math.isfinite(v) for v in values)


def _check_positive(name: str, value: float) -> None:
    if not (finite(value) and value > 0):
        raise ValueError(f"{name} must be > 0, got {value!r}")


# =========================================================================== the pure gate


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


class SafetyGate(Generic[C]):
    """Watchdog, e-stop latch, limits and on-arrival sends for commands of type ``C``.

    Synchronous and bus-free: the caller passes ``now_ns`` (node clock) to each
    call. ``sink(cmd, now_ns)`` receives every command sent and must not raise.
    An e-stop latch sends the safe command at once only between :meth:`open`
    (the driver is ready) and :meth:`close`; :meth:`cycle` and :meth:`forward`
    always send (call them only while open). ``counters`` may be a subclass instance
    (a bridge's :class:`BridgeCounters`); ``name`` is the e-stop source of
    ``start_estopped``.
    """

    def __init__(
        self,
        policy: GatePolicy[C],
        sink: Callable[[C, int], None],
        *,
        deadline_s: float,
        period_s: float,
        on_arrival: bool = False,
        start_estopped: bool = False,
        name: str = "",
        counters: GateCounters | None = None,
        log: logging.Logger | None = None,
    ) -> None:
        _check_positive("deadline_s", deadline_s)
        _check_positive("period_s", period_s)
        self.policy = policy
        self.sink = sink
        self.deadline_s = float(deadline_s)
        self.deadline_ns = int(deadline_s * NS)
        self.period_s = float(period_s)
        self.on_arrival = bool(on_arrival)
        self.counters = counters if counters is not None else GateCounters()
        self.log = log if log is not None else _log
        self.state = GateState(mode="idle", since_ns=0, reason="no command yet")
        self.latched = False
        """True while an e-stop is latched."""
        if start_estopped:
            self.latched = True
            self.state = GateState(
                mode="estop", since_ns=0, reason="started e-stopped", estop_source=name
            )
        self.latest: C | None = None
        """The newest accepted command (None: none, or forgotten by an e-stop)."""
        self.arrival_ns = 0
        self.instance = ""  # the process whose commands are followed (``instance`` field)
        self.retired: set[str] = set()  # processes it replaced (an arbiter swap)
        self.from_retired = 0  # commands ignored because they came from one of those
        self.sent: C | None = None
        """The last command sent (None: nothing sent yet)."""
        self.sent_ns: int | None = None
        self.live = False
        """True between :meth:`open` and :meth:`close`."""

    @property
    def last_sent(self) -> C:
        """The last command sent, or ``safe_command(None)`` before the first send."""
        return self.sent if self.sent is not None else self.policy.safe_command(None)

    # ------------------------------------------------------------------ lifecycle

    def open(self, since_ns: int) -> None:
        """The sink is ready: e-stops send at once from now on; the mode dates from
        ``since_ns``."""
        self.state = replace(self.state, since_ns=since_ns)
        self.live = True

    def close(self, now_ns: int) -> None:
        """Send the safe command a last time (mode ``idle``, "shutdown"); no-op unless open."""
        if not self.live:
            return
        try:
            self._set_mode("idle", "shutdown", now_ns)
            self._send(self.policy.safe_command(self.sent), now_ns)
        finally:
            self.live = False

    # ------------------------------------------------------------------ inputs

    def submit(self, cmd: C, now_ns: int) -> bool:
        """Take one command arriving at ``now_ns``. False when it is refused
        (``accept_command``) or discarded (e-stop latched); neither feeds the watchdog."""
        if not self.policy.accept_command(cmd, now_ns):
            self.counters.rejected += 1
            return False
        if not self._follow(str(getattr(cmd, "instance", "")), now_ns):
            return False
        if self.latched:
            self.counters.discarded_while_estop += 1
            return False
        self.counters.commands += 1
        self.latest = cmd
        self.arrival_ns = now_ns
        return True

    def _follow(self, instance: str, now_ns: int) -> bool:
        """Which sending process to follow when two publish commands (an arbiter swap):
        the newest, from its first accepted command; the one it replaced is ignored
        while the newest's commands are fresh (it counts again once they go stale)."""
        if instance == self.instance:
            return True
        fresh = now_ns - self.arrival_ns <= self.deadline_ns
        if instance in self.retired and fresh:
            self.from_retired += 1
            return False
        if self.instance:
            self.retired.add(self.instance)
        self.retired.discard(instance)
        self.instance = instance
        return True

    def on_estop(self, msg: EStop, now_ns: int) -> None:
        """Latch (engaged) or release an e-stop; a latch sends the safe command at once."""
        if msg.engaged:
            if self.latched:
                return
            self.latched = True
            self.counters.estop_latched += 1
            self.latest = None
            why = f"e-stop by {msg.source}" + (f": {msg.reason}" if msg.reason else "")
            self._set_mode("estop", why, now_ns, estop_source=msg.source)
            if self.live:
                self._send(self.policy.safe_command(self.sent), now_ns)
        elif self.latched:
            self.latched = False
            self.counters.estop_released += 1
            self.latest = None  # move again only on a command that arrives from now on
            self._set_mode("idle", f"e-stop released by {msg.source}", now_ns)

    # ------------------------------------------------------------------ decisions

    def decide(self, now_ns: int) -> tuple[GateMode, str, C | None]:
        """The mode at ``now_ns``, a reason, and the command to follow (if driving)."""
        if self.latched:
            return "estop", self.state.reason, None
        cmd = self.latest
        if cmd is None:
            reason = self.state.reason if self.state.mode == "idle" else "no command"
            return "idle", reason, None
        age_ns = now_ns - self.arrival_ns
        if age_ns > self.deadline_ns:
            return "watchdog_stop", f"no command for {age_ns / NS:.3f} s", None
        return "driving", f"following {self.policy.command_source(cmd)}", cmd

    def cycle(self, now_ns: int) -> C:
        """One control cycle: decide, limit, send; returns what was sent."""
        mode, reason, cmd = self.decide(now_ns)
        out = self._limited(cmd, now_ns) if cmd is not None else self.policy.safe_command(self.sent)
        self._set_mode(mode, reason, now_ns)
        return self._send(out, now_ns)

    def forward(self, now_ns: int) -> bool:
        """Send the newest command now, between cycles (``on_arrival``); False when
        there is nothing to follow (latched, idle or stale: the cycle handles those)."""
        mode, reason, cmd = self.decide(now_ns)
        if cmd is None:
            return False
        self._set_mode(mode, reason, now_ns)
        out = self._limited(cmd, now_ns)
        self.counters.forwards += 1
        self._send(out, now_ns)
        return True

    def _limited(self, cmd: C, now_ns: int) -> C:
        """``cmd`` limited over the time since the previous send (one period in
        fixed-rate mode, as the cycle is the only sender there)."""
        dt = self.period_s
        if self.on_arrival and self.sent_ns is not None:
            dt = min(self.period_s, max(0.0, (now_ns - self.sent_ns) / NS))
        return self.policy.limit_command(self.last_sent, cmd, dt)

    def _send(self, cmd: C, now_ns: int) -> C:
        if not self.policy.check_command(cmd):  # cannot happen; never pass garbage on
            cmd = self.policy.safe_command(None)
        self.sent = cmd
        self.sent_ns = now_ns
        self.counters.sends += 1
        if self.policy.is_stop(cmd):
            self.counters.stop_sends += 1
        self.sink(cmd, now_ns)
        return cmd

    def _set_mode(
        self, mode: GateMode, reason: str, now_ns: int, *, estop_source: str | None = None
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
        logf = self.log.warning if mode in ("watchdog_stop", "estop") else self.log.info
        logf("mode %s -> %s (%s)", prev, mode, reason)

    # ------------------------------------------------------------------ status

    def state_info(self) -> dict[str, str]:
        """Mode, since, reason, the last command sent (``command_info``), e-stop source."""
        s = self.state
        return {
            "mode": s.mode,
            "mode_since_ns": str(s.since_ns),
            "mode_reason": s.reason,
            **self.policy.command_info(self.last_sent),
            "estop_source": s.estop_source,
        }

    def info(self) -> dict[str, str]:
        """``latched``, ``on_arrival`` (``1``/``0``), :meth:`state_info`, the counters."""
        out = {
            "latched": "1" if self.latched else "0",
            "on_arrival": "1" if self.on_arrival else "0",
        }
        out.update(self.state_info())
        out.update(self.counters.as_info())
        out["following_instance"] = self.instance
        out["commands_from_retired"] = str(self.from_retired)
        return out


# =========================================================================== the bridge base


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


def _check_driver(drv: object, what: str) -> None:
    for method in ("open", "send", "poll_state", "close"):
        if not callable(getattr(drv, method, None)):
            raise ValueError(f"driver {what!r} has no {method}() method")


ENV_STANDBY = "DAMN_STANDBY"
"""Set to ``1`` by the supervisor for a bridge started as a swap's replacement."""


class GatedBridge(Node, GatePolicy[CM], Generic[CM, SM, D]):
    """A bridge node around a :class:`SafetyGate`: command type ``CM``, measured state
    type ``SM``, driver type ``D``.

    The subclass is the gate's policy (implements :class:`GatePolicy`'s
    ``check_command``, ``safe_command``, ``limit_command``, optionally the
    others), implements :meth:`send_command` (hand one command to the driver),
    and in its ``__init__``, after ``super().__init__`` and its own
    configuration, sets ``self.driver_name, self.driver = self.make_driver(spec,
    params)``. ``command_kind`` names the command reader task and
    ``state_kind`` the measured thing in logs.
    """

    role: ClassVar[str] = "bridge"
    drivers: ClassVar[Mapping[str, str]] = {}
    """Short driver names -> ``module:Class`` entries (subclasses fill it)."""
    command_kind: ClassVar[str] = "command"
    state_kind: ClassVar[str] = "device"

    driver: D
    driver_name: str

    def __init__(
        self,
        name: str,
        *,
        ns: str | None = None,
        command_type: type[CM],
        state_type: type[SM],
        command: str,
        state_name: str,
        rate_hz: float = 20.0,
        deadline_s: float = 0.5,
        start_estopped: bool = False,
        on_arrival: bool = False,
        standby: bool | None = None,
    ) -> None:
        super().__init__(name, ns=ns)
        # A replacement started by a swap waits, without sending, for its hand-over.
        self.standby = os.environ.get(ENV_STANDBY) == "1" if standby is None else bool(standby)
        self.handed_over = False
        self._last_state: SM | None = None
        _check_positive("rate_hz", rate_hz)
        _check_positive("deadline_s", deadline_s)
        self.command_type = command_type
        self.state_type = state_type
        self.command_topic = command
        self.state_name = state_name
        self.rate_hz = float(rate_hz)
        self.period_s = 1.0 / self.rate_hz
        self.deadline_s = float(deadline_s)
        self.deadline_ns = int(deadline_s * NS)
        self.counters = BridgeCounters()
        self.gate: SafetyGate[CM] = SafetyGate(
            self,
            self._deliver,
            deadline_s=deadline_s,
            period_s=self.period_s,
            on_arrival=on_arrival,
            start_estopped=start_estopped,
            name=self.name,
            counters=self.counters,
            log=self.log,
        )
        self._last_error_log = 0.0

    # ------------------------------------------------------------------ subclass hooks

    @abc.abstractmethod
    def send_command(self, cmd: CM, now_ns: int) -> None:
        """Hand ``cmd`` (already checked and limited) to the driver; must not block.
        Exceptions are counted (``driver_errors``) and logged."""

    def describe_limits(self) -> object:
        """The limits, for the start-up log line."""
        return "none"

    def command_key(self) -> str:
        """The command subscription's key: ``cmd/<command>``."""
        return self.topics.cmd(self.command_topic)

    def state_key(self) -> str:
        """Where measured states are republished: ``state/<state_name>``."""
        return self.topics.state(self.state_name)

    def wiring(self) -> Wiring:
        return Wiring(
            publishes=[Port(self.state_key(), self.state_type)],
            subscribes=[
                Port(self.command_key(), self.command_type),
                Port(self.topics.estop, EStop),
                Port(self.topics.handover(self.role, self.name), Handover),
            ],
        )

    # ------------------------------------------------------------------ configuration

    @property
    def latched(self) -> bool:
        """True while an e-stop is latched."""
        return self.gate.latched

    @property
    def on_arrival(self) -> bool:
        """True when each accepted command is also sent at once, between cycles."""
        return self.gate.on_arrival

    def make_driver(self, spec: str | D, params: dict[str, Any]) -> tuple[str, D]:
        """``(name, driver)`` from a registered name, a ``module:Class`` entry (built
        with ``params``), or a driver object (``params`` must then be empty)."""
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
        out = {"driver": self.driver_name}
        out.update(self.gate.info())
        out["standby"] = "1" if self.standby else "0"
        out["handed_over"] = "1" if self.handed_over else "0"
        out["instance"] = self.instance
        driver_info = getattr(self.driver, "info", None)
        if callable(driver_info):
            try:
                out.update({f"driver.{k}": str(v) for k, v in driver_info().items()})
            except Exception as e:  # status must never fail because of a driver
                out["driver.info_error"] = repr(e)
        return out

    # ------------------------------------------------------------------ lifecycle

    async def setup(self) -> None:
        started = self.clock.now_ns()
        self._commands: Subscription[CM] = self.bus.subscribe(
            self.command_key(), self.command_type, delivery="latest"
        )
        self._estop: Subscription[EStop] = self.bus.subscribe(
            self.topics.estop, EStop, delivery="fifo"
        )
        self._state_pub: Publisher[SM] = self.bus.publisher(self.state_key(), self.state_type)
        self._handover: Subscription[Handover] = self.bus.subscribe(
            self.topics.handover(self.role, self.name), Handover, delivery="fifo"
        )
        await self.driver.open(self)
        if not self.standby:
            self.gate.open(started)
        self.log.info(
            "driver %s open; %g Hz, deadline %g s, limits %s",
            self.driver_name,
            self.rate_hz,
            self.deadline_s,
            self.describe_limits(),
        )
        await self._ask_estop_state()
        self.spawn(self._read_estop(), name="estop")
        self.spawn(self._read_commands(), name=self.command_kind)
        self.spawn(self._read_handover(), name="handover")
        if self.standby:
            self.log.info("standby: a replacement, waiting for its hand-over")

    @property
    def active(self) -> bool:
        """True while this bridge drives (not a replacement in standby, not handed over)."""
        return not self.standby and not self.handed_over

    def seed_command(self, state: SM | None) -> CM | None:
        """The command to start the limits from when taking over from another bridge
        (a bumpless transfer from the measured ``state``); None: from the safe command."""
        return None

    def supervisor_lost(self) -> None:
        """The supervisor died: latch a stop at once (the driver gets it now), then the
        node shuts down, commanding the stop once more on its way out."""
        self.log.error("the supervisor died: stopping the %s and shutting down", self.state_kind)
        now = self.clock.now_ns()
        self.gate.on_estop(
            EStop(engaged=True, source="supervisor", stamp_ns=now, reason="the supervisor died"),
            now,
        )

    async def _read_handover(self) -> None:
        while True:
            _, msg = await self._handover.recv()
            now = self.clock.now_ns()
            if msg.instance == self.instance and self.standby:
                seed = self.seed_command(self._last_state)
                if seed is not None and self.check_command(seed):
                    self.gate.sent = seed
                self.standby = False
                self.gate.open(now)
                self.log.info("hand-over: this bridge drives now")
                self.cycle()
            elif msg.instance != self.instance and self.active:
                # A replacement drives from now on: stop sending, without a last stop.
                self.handed_over = True
                self.gate.live = False
                self.log.info("handed over to %s: no longer sending", msg.instance)

    async def _ask_estop_state(self) -> None:
        """A bridge that starts after an e-stop was engaged must not move: ask whoever
        holds the e-stop state (the supervisor) and latch if it is engaged."""
        for msg in await self.bus.query(self.topics.estop_state, EStop, timeout=0.5):
            if msg.engaged:
                self.on_estop(msg)

    async def run(self) -> None:
        await self.every(self.rate_hz, self.cycle)

    async def teardown(self) -> None:
        if not self.gate.live:
            await self.driver.close()
            return
        try:
            self.gate.close(self.clock.now_ns())
        finally:
            await self.driver.close()

    # ------------------------------------------------------------------ inputs

    async def _read_commands(self) -> None:
        while True:
            _, cmd = await self._commands.recv()
            if self.submit(cmd) and self.on_arrival and self.active:
                self.forward()

    async def _read_estop(self) -> None:
        while True:
            _, msg = await self._estop.recv()
            self.on_estop(msg)

    def submit(self, cmd: CM) -> bool:
        """Take one command (what the subscription does for each message; usable
        in-process from ``setup`` on).

        Returns False when it is refused (non-finite values) or discarded
        (e-stop latched); a refused command does not feed the watchdog.
        """
        return self.gate.submit(cmd, self.clock.now_ns())

    def on_estop(self, msg: EStop) -> None:
        """Latch (engaged) or release an e-stop; a latch commands a stop at once."""
        self.gate.on_estop(msg, self.clock.now_ns())

    # ------------------------------------------------------------------ control cycle

    def decide(self, now_ns: int) -> tuple[GateMode, str, CM | None]:
        """The mode for this cycle, a reason, and the command to follow (if driving)."""
        return self.gate.decide(now_ns)

    def cycle(self) -> None:
        """One control cycle: decide, limit, send, publish the measured state (a bridge
        in standby or handed over sends nothing)."""
        if self.active:
            self.gate.cycle(self.clock.now_ns())
        self._publish_state()

    def forward(self) -> bool:
        """Send the newest command now, between cycles (``on_arrival``); False when
        there is nothing to follow (latched, idle or stale: the cycle handles those)."""
        return self.gate.forward(self.clock.now_ns())

    def _deliver(self, cmd: CM, now_ns: int) -> None:
        try:
            self.send_command(cmd, now_ns)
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
            self._log_error("driver produced a bad %s state: %s", self.state_kind, e)
            return
        self._last_state = st
        self._state_pub.publish(st)
        self.counters.states += 1

    def _log_error(self, fmt: str, *args: Any) -> None:
        now = time.monotonic()
        if now - self._last_error_log >= 2.0:
            self._last_error_log = now
            self.log.error(fmt, *args)
