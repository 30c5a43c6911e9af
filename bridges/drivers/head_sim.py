"""The simulated head driver: the simulator's pan-tilt unit over the bus.

The simulator (``damn.sim.node.SimNode`` with ``head`` set) serves a camera
head on two keys, as a head controller would on its own link:

- ``damn/<ns>/hw/<device>/cmd``: :class:`PanTiltCommand` from the bridge (its
  limited, watchdog-checked output);
- ``damn/<ns>/hw/<device>/state``: :class:`HeadState` measured by the head.

The simulated head moves toward the newest command at its own rate limits.
:class:`FakeHead` is a tiny stand-in for it (for tests, and to try the bridge
without the simulator).
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

from damn.bus import Publisher, Subscription
from damn.messages import HeadState, PanTiltCommand
from damn.node import Node
from damn.sim.head import SimHead


class SimHeadDriver:
    """Publishes PanTiltCommand on ``hw/<device>/cmd``, reads ``hw/<device>/state``."""

    def __init__(self, *, device: str = "head") -> None:
        self.device = device
        self._bridge: Any = None
        self._pub: Publisher[PanTiltCommand] | None = None
        self._sub: Subscription[HeadState] | None = None
        self._seq = 0
        self.states_in = 0

    async def open(self, bridge: Any) -> None:
        self._bridge = bridge
        t = bridge.topics
        self._pub = bridge.bus.publisher(t.hw(self.device, "cmd"), PanTiltCommand, kind="command")
        self._sub = bridge.bus.subscribe(t.hw(self.device, "state"), HeadState, delivery="latest")

    def send(self, pan: float, tilt: float, now_ns: int) -> None:
        if self._pub is None or self._bridge is None:
            return
        self._seq += 1
        self._pub.publish(
            PanTiltCommand(
                source=self._bridge.name, seq=self._seq, stamp_ns=now_ns, pan=pan, tilt=tilt
            )
        )

    def poll_state(self) -> HeadState | None:
        if self._sub is None:
            return None
        pending = self._sub.drain()
        if not pending:
            return None
        self.states_in += len(pending)
        return pending[-1][1]

    async def close(self) -> None:
        # A head holds where it is: no last command on the way out.
        if self._pub is not None:
            self._pub.close()
            self._pub = None
        if self._sub is not None:
            self._sub.close()
            self._sub = None

    def info(self) -> dict[str, str]:
        return {"device": self.device, "sent": str(self._seq), "states_in": str(self.states_in)}


class FakeHead(Node):
    """A pan-tilt unit answering on ``hw/<device>/cmd`` and ``hw/<device>/state``, on the
    node's clock: it moves toward the newest command at ``pan_rate`` / ``tilt_rate``
    (rad/s) and publishes its angles at ``state_hz``. For tests and for trying the
    bridge without the simulator: ``damn run bridges.drivers.head_sim:FakeHead --name hw``.
    """

    role: ClassVar[str] = "hw"

    def __init__(
        self,
        name: str,
        *,
        ns: str | None = None,
        device: str = "head",
        rate_hz: float = 50.0,
        state_hz: float = 20.0,
        pan_rate: float = math.radians(90.0),
        tilt_rate: float = math.radians(60.0),
    ) -> None:
        super().__init__(name, ns=ns)
        self.device = device
        self.rate_hz = rate_hz
        self.state_every = max(1, round(rate_hz / state_hz))
        self.head = SimHead(pan_rate=pan_rate, tilt_rate=tilt_rate, tilt=0.0)
        self.commands = 0
        self._ticks = 0

    def info(self) -> dict[str, str]:
        return {
            "commands": str(self.commands),
            "pan": f"{self.head.pan:.6g}",
            "tilt": f"{self.head.tilt:.6g}",
        }

    async def setup(self) -> None:
        t = self.topics
        self._cmd = self.bus.subscribe(t.hw(self.device, "cmd"), PanTiltCommand, delivery="latest")
        self._pub = self.bus.publisher(t.hw(self.device, "state"), HeadState)

    async def run(self) -> None:
        await self.every(self.rate_hz, self.step)

    def step(self) -> None:
        for _, cmd in self._cmd.drain():
            self.commands += 1
            self.head.command(cmd.pan, cmd.tilt)
        self.head.step(1.0 / self.rate_hz)
        self._ticks += 1
        if self._ticks % self.state_every == 0:
            p, t = self.head.rates
            self._pub.publish(
                HeadState(
                    stamp_ns=self.clock.now_ns(),
                    pan=self.head.pan,
                    tilt=self.head.tilt,
                    pan_rate=p,
                    tilt_rate=t,
                )
            )
