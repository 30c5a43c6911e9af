"""The simulator driver: talk to the simulator's low-level "hardware" interface.

The simulator serves a vehicle controller on two keys, as a real controller
board would over its own link:

- ``damn/<ns>/hw/<device>/cmd``: :class:`DriveCommand` from the bridge (the
  bridge's limited, watchdog-checked output, every control cycle);
- ``damn/<ns>/hw/<device>/state``: :class:`VehicleState` measured by the
  "hardware" (latest value wins).

:class:`FakeHardware` is a tiny stand-in for that controller (a unicycle
integrated at ``rate_hz``), for tests and for trying a bridge without the
simulator: ``damn run bridges.drivers.sim:FakeHardware --name hw``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, ClassVar, Generic, TypeVar

import msgspec

from damn.bus import Bus, Publisher, Subscription
from damn.clock import NS
from damn.gate import DriverContext
from damn.messages import DriveCommand, Message, Pose2D, VehicleState
from damn.node import Node
from damn.topics import Topics

C = TypeVar("C", bound=Message)
S = TypeVar("S", bound=Message)


class HwLink(Generic[C, S]):
    """A simulated device's link over the bus: commands of type ``C`` out on
    ``hw/<device>/cmd``, measured states of type ``S`` in on ``hw/<device>/state``.
    The simulator's drivers (vehicle and head) are its subclasses."""

    command_type: type[C]
    state_type: type[S]

    def __init__(self, *, device: str) -> None:
        self.device = device
        self._ctx: DriverContext | None = None
        self._pub: Publisher[C] | None = None
        self._sub: Subscription[S] | None = None
        self._seq = 0
        self.states_in = 0

    async def open(self, bridge: Any) -> None:
        """Publish on ``hw/<device>/cmd``, subscribe to ``hw/<device>/state``. ``bridge``
        is anything with a bus and topics besides a :class:`DriverContext`'s fields: a
        :class:`~damn.bridge.VehicleDriverContext`, or a bridge node (the head bridge's);
        only its :class:`DriverContext` is kept."""
        self._ctx = DriverContext.of(bridge)
        bus: Bus = bridge.bus
        topics: Topics = bridge.topics
        self._pub = bus.publisher(topics.hw(self.device, "cmd"), self.command_type, kind="command")
        self._sub = bus.subscribe(
            topics.hw(self.device, "state"), self.state_type, delivery="latest"
        )

    def _publish(self, make: Callable[[str, int], C]) -> None:
        """Publish ``make(source, seq)`` (a no-op before ``open`` or after ``close``)."""
        if self._pub is None or self._ctx is None:
            return
        self._seq += 1
        self._pub.publish(make(self._ctx.name, self._seq))

    def poll_state(self) -> S | None:
        if self._sub is None:
            return None
        pending = self._sub.drain()
        if not pending:
            return None
        self.states_in += len(pending)
        return pending[-1][1]

    async def close(self) -> None:
        if self._pub is not None:
            self._pub.close()
            self._pub = None
        if self._sub is not None:
            self._sub.close()
            self._sub = None

    def info(self) -> dict[str, str]:
        return {"device": self.device, "sent": str(self._seq), "states_in": str(self.states_in)}


class SimDriver(HwLink[DriveCommand, VehicleState]):
    """Publishes DriveCommand on ``hw/<device>/cmd``, reads ``hw/<device>/state``."""

    command_type = DriveCommand
    state_type = VehicleState

    def __init__(self, *, device: str = "vehicle") -> None:
        super().__init__(device=device)
        self._k = 0.0  # the last curvature sent (1/m): held by the last stop

    def send(self, command: DriveCommand, now_ns: int) -> None:
        """Publish ``command``'s curvature and speed on ``hw/<device>/cmd``, from this
        bridge (source its name, the driver's own seq, stamped ``now_ns``)."""
        self._k = command.curvature
        self._publish(
            lambda source, seq: msgspec.structs.replace(
                command, source=source, seq=seq, stamp_ns=now_ns
            )
        )

    async def close(self) -> None:
        ctx = self._ctx
        if self._pub is not None and ctx is not None and not ctx.handed_over():
            # A last stop (unless a replacement drives: then no last command from here).
            now = ctx.clock.now_ns()
            stop = DriveCommand(source=ctx.name, seq=0, stamp_ns=now, curvature=self._k, speed=0.0)
            self.send(stop, now)
        await super().close()


class FakeHardware(Node):
    """A unicycle "controller" answering on ``hw/<device>/cmd`` and ``hw/<device>/state``.

    Follows the newest command at once (no dynamics), and stops by itself when
    no command came for ``timeout_s`` (as real controllers do). Publishes the
    state at ``state_hz``. Pose in the ``frame`` frame, theta CCW from +x.
    """

    role: ClassVar[str] = "hw"

    def __init__(
        self,
        name: str,
        *,
        ns: str | None = None,
        device: str = "vehicle",
        rate_hz: float = 50.0,
        state_hz: float = 20.0,
        timeout_s: float = 1.0,
        x: float = 0.0,
        y: float = 0.0,
        theta: float = 0.0,
        frame: str = "odom",
    ) -> None:
        super().__init__(name, ns=ns)
        self.device = device
        self.rate_hz = rate_hz
        self.state_every = max(1, round(rate_hz / state_hz))
        self.timeout_ns = int(timeout_s * NS)
        self.x, self.y, self.theta = x, y, theta
        self.frame = frame
        self.v = 0.0
        self.k = 0.0
        self.commands = 0
        self._last_cmd_ns: int | None = None
        self._last_step_ns: int | None = None
        self._ticks = 0

    def info(self) -> dict[str, str]:
        return {
            "commands": str(self.commands),
            "pose": f"{self.x:.3f},{self.y:.3f},{self.theta:.3f}",
            "speed": f"{self.v:.3f}",
        }

    async def setup(self) -> None:
        t = self.topics
        self._cmd = self.bus.subscribe(t.hw(self.device, "cmd"), DriveCommand, delivery="latest")
        self._pub = self.bus.publisher(t.hw(self.device, "state"), VehicleState)

    async def run(self) -> None:
        await self.every(self.rate_hz, self.step)

    def step(self) -> None:
        now = self.clock.now_ns()
        for _, cmd in self._cmd.drain():
            self.commands += 1
            self.v, self.k = cmd.speed, cmd.curvature
            self._last_cmd_ns = now
        if self._last_cmd_ns is not None and now - self._last_cmd_ns > self.timeout_ns:
            self.v = 0.0
        dt = 0.0 if self._last_step_ns is None else (now - self._last_step_ns) / NS
        self._last_step_ns = now
        w = self.v * self.k
        self.x += self.v * math.cos(self.theta) * dt
        self.y += self.v * math.sin(self.theta) * dt
        self.theta = math.atan2(math.sin(self.theta + w * dt), math.cos(self.theta + w * dt))
        self._ticks += 1
        if self._ticks % self.state_every == 0:
            self._pub.publish(
                VehicleState(
                    stamp_ns=now,
                    pose=Pose2D(x=self.x, y=self.y, theta=self.theta, frame=self.frame),
                    speed=self.v,
                    curvature=self.k,
                )
            )
