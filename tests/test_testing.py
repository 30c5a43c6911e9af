"""damn.testing: the autojump clock and the lockstep runner, on real nodes."""

from __future__ import annotations

import asyncio

import pytest
from behaviors.scripted import Bump
from bridges.vehicle import VehicleBridge

from damn.arbiters import ArbiterNode
from damn.bus import Bus
from damn.clock import NS, ManualClock, Rate
from damn.messages import ArbiterReport, DriveCommand, EStop, TurnCommand
from damn.node import Node, serve
from damn.testing import AutojumpClock, Lockstep, wait_all_idle
from damn.transport import MemoryNetwork, MemoryTransport

T0 = 1_800_000_000 * NS


async def test_autojump_clock_jumps_only_when_every_task_waits() -> None:
    clock = AutojumpClock(T0)
    woke: list[tuple[str, int]] = []
    busy_done = False

    async def sleeper(name: str, s: float) -> None:
        await clock.sleep(s)
        woke.append((name, clock.now_ns() - T0))

    async def busy() -> None:
        nonlocal busy_done
        for _ in range(200):  # ready all along: time must not move meanwhile
            assert clock.now_ns() == T0
            await asyncio.sleep(0)
        busy_done = True

    await asyncio.gather(sleeper("long", 3600.0), sleeper("short", 10.0), busy())
    assert busy_done
    assert woke == [("short", 10 * NS), ("long", 3600 * NS)]
    assert clock.jumps == 2  # straight to each deadline: an hour of clock in two jumps


async def test_autojump_clock_drives_rate_loops_exactly() -> None:
    clock = AutojumpClock(T0)
    rate = Rate(clock, 10.0)
    stamps = []
    for _ in range(50):
        await rate.tick()
        stamps.append(clock.now_ns() - T0)
    assert stamps == [k * NS // 10 for k in range(50)]
    assert rate.stats.overruns == 0


async def test_a_watchdog_stop_on_the_autojump_clock() -> None:
    """A real bridge over the in-memory transport: a command, then silence; the bridge
    stops after its deadline and keeps commanding the stop (0.5 s of clock, no wall wait)."""
    clock = AutojumpClock(T0)
    net = MemoryNetwork()
    bridge = VehicleBridge("bridge", ns="t", driver="sim", deadline_s=0.5, rate_hz=20)
    task = asyncio.create_task(serve(bridge, MemoryTransport(net), clock=clock))
    bus = Bus(MemoryTransport(net))
    hw = bus.subscribe("damn/t/hw/vehicle/cmd", DriveCommand, capacity=10_000)
    pub = bus.publisher("damn/t/cmd/drive", DriveCommand)
    await clock.sleep(0.2)
    pub.publish(DriveCommand(source="a", seq=1, stamp_ns=clock.now_ns(), curvature=0.1, speed=1.0))
    await clock.sleep(2.0)
    sent = [m for _, m in hw.drain()]
    moving = [m for m in sent if m.speed > 0]
    assert moving, "the command was never sent"
    last_move = max(m.stamp_ns for m in moving)
    after = [m for m in sent if m.stamp_ns > last_move]
    # stopped, and kept stopped
    assert after
    assert all(m.speed == 0.0 for m in after)
    assert (last_move - moving[0].stamp_ns) / NS <= 0.5 + 0.05 + 1e-9
    assert bridge.counters.stops_by_watchdog == 1
    task.cancel()
    await asyncio.gather(task, return_exceptions=True)


async def test_lockstep_runs_real_nodes_deterministically() -> None:
    async def once() -> list[tuple[int, float]]:
        async with Lockstep(ManualClock(T0)) as ls:
            arb = await ls.add(
                ArbiterNode("turn", ns="t", rate_hz=10, turn={"weights": {"a": 0.8, "b": 0.2}})
            )
            a = await ls.add(Bump("a", ns="t", desired=0.04, rate_hz=20))
            b = await ls.add(Bump("b", ns="t", desired=0.0, rate_hz=5))
            bus = ls.bus()
            reports = bus.subscribe("damn/t/report/turn", ArbiterReport, capacity=1000)
            cmds = bus.subscribe("damn/t/cmd/turn", TurnCommand, capacity=1000)
            ls.every(a.rate_hz, a.step)
            ls.every(b.rate_hz, b.step)
            ls.every(arb.rate_hz, arb.cycle)
            for _ in range(100):  # 1 s in steps of 10 ms
                await ls.run_due()
                ls.clock.advance(0.01)
            await wait_all_idle()
            reps = [r for _, r in reports.drain()]
            assert len(reps) == 10
            assert [r.seq for r in reps] == list(range(1, 11))
            # The first cycle already sees both votes: they ran before it in the same instant.
            assert reps[0].status == "ok"
            assert {x.name for x in reps[0].behaviors} == {"a", "b"}
            assert reps[-1].command == pytest.approx(0.0330, abs=5e-5)  # Figure 3
            return [(c.stamp_ns, c.curvature) for _, c in cmds.drain()]

    first, second = await once(), await once()
    assert first == second
    assert len(first) == 10


class Fragile(Node):
    """A node whose reader task fails on the first message it gets."""

    async def setup(self) -> None:
        self._sub = self.bus.subscribe("damn/t/poke", EStop)
        self.spawn(self._read())

    async def _read(self) -> None:
        await self._sub.recv()
        raise RuntimeError("fragile node broke")


async def test_lockstep_raises_when_a_node_fails() -> None:
    async with Lockstep(ManualClock(T0)) as ls:
        bridge = await ls.add(VehicleBridge("bridge", ns="t", driver="sim"))
        await ls.add(Fragile("fragile", ns="t"))
        bus = ls.bus()
        estop = bus.publisher("damn/t/estop", EStop)
        await ls.call(lambda: estop.publish(EStop(engaged=True, source="op", stamp_ns=T0)))
        assert bridge.latched  # the bridge's own reader task ran within the call
        poke = bus.publisher("damn/t/poke", EStop)
        with pytest.raises(RuntimeError, match="node 'fragile' failed"):
            await ls.call(lambda: poke.publish(EStop(engaged=False, source="op", stamp_ns=T0)))
