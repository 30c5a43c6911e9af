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
from typing import ClassVar

from bridges.drivers.sim import HwLink
from damn.messages import HeadState, PanTiltCommand
from damn.node import Node
from damn.sim.head import SimHead


class SimHeadDriver(HwLink[PanTiltCommand, HeadState]):
    """Publishes PanTiltCommand on ``hw/<device>/cmd``, reads ``hw/<device>/state``. A
    head holds where it is: no last command on close."""

    command_type = PanTiltCommand
    state_type = HeadState

    def __init__(self, *, device: str = "head") -> None:
        super().__init__(device=device)

    def send(self, command: PanTiltCommand, now_ns: int) -> None:
        """Publish ``command``'s angles on ``hw/<device>/cmd``, from this bridge (source
        its name, the driver's own seq, stamped ``now_ns``)."""
        self._publish(
            lambda source, seq: PanTiltCommand(
                source=source, seq=seq, stamp_ns=now_ns, pan=command.pan, tilt=command.tilt
            )
        )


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
