"""The typed bus: what a subscription does with samples it cannot use."""

from __future__ import annotations

import asyncio

from damn.bus import Bus
from damn.messages import ClockTick, Pose2D, VehicleState, encode
from damn.node import Node
from damn.transport import MemoryNetwork, MemoryTransport


async def test_a_sample_of_another_type_on_a_key_degrades_the_process() -> None:
    """A VehicleState arriving on `clock` (seen after a Zenoh reconnect): counted as a
    wrong type and the node's status says it is degraded; other garbage is not that."""
    net = MemoryNetwork()
    node = Node("n", ns="t")
    bus = Bus(MemoryTransport(net), node.stats)
    sub = bus.subscribe("damn/t/clock", ClockTick)
    pub = MemoryTransport(net).publisher("damn/t/clock")
    pub.put(b"\xc1")  # not msgpack: refused, but not another message type
    await asyncio.sleep(0)
    assert sub.drain() == []
    assert node.stats.wrong_type == 0
    assert node.health() == "ok"
    state = VehicleState(stamp_ns=1, pose=Pose2D(x=0.0, y=0.0, theta=0.0), speed=0.0, curvature=0.0)
    pub.put(encode(state))
    pub.put(encode(ClockTick(stamp_ns=2)))
    await asyncio.sleep(0)
    got = sub.drain()
    assert [m.stamp_ns for _, m in got] == [2]  # the tick still comes through
    assert node.stats.wrong_type == 1
    assert node.health() == "degraded: VehicleState on damn/t/clock (expects ClockTick)"
    assert node.stats.as_dict()["wrong_type"] == 1
