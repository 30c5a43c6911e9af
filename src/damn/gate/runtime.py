"""The async bridge around a safety gate: :class:`GatedBridge`.

A :class:`GatedBridge` is the :class:`~damn.node.Node` that owns a
:class:`~damn.gate.safety.SafetyGate`: its subscriptions (``cmd/<command>``,
newest wins, ``estop`` and its hand-over key), the start-up ``estop/state``
query, the control cycle at ``rate_hz``, the driver (registered name,
``module:Class`` or instance), the measured state republished on
``state/<name>``, standby and hand-over for a swap, and the status info.
:class:`damn.bridge.VehicleBridge` and :class:`damn.pantilt.PanTiltBridge` are
its subclasses.
"""

from __future__ import annotations

import abc
import os
import time
from collections.abc import Mapping
from typing import Any, ClassVar, Generic, TypeVar

from damn.bus import Publisher, Subscription
from damn.clock import NS
from damn.gate.drivers import BridgeDriver, check_driver
from damn.gate.policy import BridgeCounters, GateMode, GatePolicy, check_positive
from damn.gate.safety import SafetyGate
from damn.messages import EStop, Handover, Message, WireError
from damn.node import Node, load_entry
from damn.wiring import Port, Wiring

CM = TypeVar("CM", bound=Message)
SM = TypeVar("SM", bound=Message)
D = TypeVar("D", bound=BridgeDriver[Any])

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
        check_positive("rate_hz", rate_hz)
        check_positive("deadline_s", deadline_s)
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

    def driver_context(self) -> Any:
        """What the driver's ``open`` receives, once, in ``setup`` (the bus and the clock
        exist by then). Default: this node, of which a driver keeps
        :meth:`DriverContext.of <damn.gate.drivers.DriverContext.of>`; a bridge whose
        drivers need more returns a :class:`~damn.gate.drivers.DriverContext` subclass."""
        return self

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
            check_driver(spec, type(spec).__name__)
            return type(spec).__name__, spec
        entry = self.drivers.get(spec, spec)
        if ":" not in entry:
            known = ", ".join(sorted(self.drivers)) or "none registered"
            raise ValueError(f"unknown driver {spec!r} (known: {known}; or give 'module:Class')")
        factory = load_entry(entry)
        if not callable(factory):
            raise ValueError(f"driver {entry!r} is not callable")
        drv = factory(**params)  # TypeError on bad parameters: reported by make_node
        check_driver(drv, entry)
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
        await self.driver.open(self.driver_context())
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
