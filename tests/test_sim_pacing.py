"""The simulator never outruns the other processes: it holds its clock while the
arbiters' reports fall behind simulated time, and reports the real-time factor."""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from damn.messages import (
    ArbiterReport,
    ClockTick,
    DriveCommand,
    Message,
    Pose2D,
    SimStatus,
    TurnVotes,
    VoteHeader,
    pack_f32,
    space_spec,
)
from damn.sim.node import pace
from damn.spaces import curvature_space

from .harness import Collector, open_cluster

pytestmark = pytest.mark.integration


def _report(seq: int, now: int) -> tuple[str, Message]:
    return "report/turn", ArbiterReport(
        arbiter="turn", seq=seq, stamp_ns=now, strategy="fusion", status="ok"
    )


def _command(seq: int, now: int) -> tuple[str, Message]:
    return "hw/vehicle/cmd", DriveCommand(
        source="bridge", seq=seq, stamp_ns=now, curvature=0.0, speed=0.0
    )


@pytest.mark.parametrize("sender", [_report, _command], ids=["arbiter", "bridge"])
async def test_the_simulator_waits_for_a_slow_process_and_not_for_a_dead_one(
    port: int, tmp_path: Path, sender: Callable[[int, int], tuple[str, Message]]
) -> None:
    async with open_cluster(port, tmp_path) as c:
        assert c.bus is not None
        ticks = Collector(c.bus, "damn/test/clock", ClockTick)
        status = Collector(c.bus, "damn/test/sim/status", SimStatus)
        c.node("damn.sim.node:SimNode", "sim", speedup=10.0, max_lag_s=0.3, max_hold_s=5.0)
        await ticks.wait(lambda t: True, what="the clock")
        key, first = sender(0, 0)
        pub = c.bus.publisher(f"damn/test/{key}", type(first))
        # A slow "arbiter" (or bridge): one message every 0.5 s of wall time, stamped
        # with the simulated time it has seen. At 10x the world would run 5 s ahead each.
        stamps = []
        for seq in range(1, 7):
            now = ticks.last().stamp_ns
            stamps.append(now)
            pub.publish(sender(seq, now)[1])
            await asyncio.sleep(0.5)  # the slow sender's own period, not a wait
        ahead = (ticks.last().stamp_ns - stamps[-1]) / 1e9
        assert ahead <= 0.3 + 0.05, ahead  # held within max_lag_s of the newest report
        held = await status.wait(lambda s: s.held_s > 1.0, what="the hold reported")
        assert 0 < held.real_time_factor < 10.0
        # The arbiter dies: after max_hold_s the world goes on (the vehicle stops by itself).
        last = ticks.last().stamp_ns
        await ticks.wait(lambda t: t.stamp_ns - last > 3e9, timeout=30, what="the world goes on")
        ticks.close()
        status.close()


async def test_the_simulator_waits_for_a_behavior_that_falls_behind(
    port: int, tmp_path: Path
) -> None:
    """One behavior, starved of CPU, votes late (the arbiters keep up). The simulator
    holds until its newest vote is within ``max_lag_s`` plus its own period, and once it
    stops voting, goes on after ``max_hold_s``."""
    async with open_cluster(port, tmp_path) as c:
        assert c.bus is not None
        ticks = Collector(c.bus, "damn/test/clock", ClockTick)
        c.node("damn.sim.node:SimNode", "sim", speedup=10.0, max_lag_s=0.3, max_hold_s=3.0)
        await ticks.wait(lambda t: True, what="the clock")
        pub = c.bus.publisher("damn/test/votes/turn/slow", TurnVotes)
        space = curvature_space(5, 0.5)
        stamps: list[int] = []

        def vote(stamp_ns: int) -> None:
            stamps.append(stamp_ns)
            header = VoteHeader(
                source="slow", seq=len(stamps), stamp_ns=stamp_ns, pose=Pose2D(x=0, y=0, theta=0)
            )
            pub.publish(
                TurnVotes(header=header, space=space_spec(space), votes=pack_f32(np.zeros(5)))
            )

        # Two votes 0.1 s (simulated) apart: its period is known.
        vote(ticks.last().stamp_ns)
        await ticks.wait(lambda t: t.stamp_ns >= stamps[-1] + 100_000_000, what="0.1 s on")
        vote(stamps[-1] + 100_000_000)
        # Then one vote every 0.5 s of wall time (at 10x the world would run 5 s ahead).
        for _ in range(5):
            await asyncio.sleep(0.5)  # the slow behavior's own pace, not a wait
            vote(max(stamps[-1] + 100_000_000, ticks.last().stamp_ns))
        await asyncio.sleep(0.5)
        ahead = (ticks.last().stamp_ns - stamps[-1]) / 1e9
        assert ahead <= 0.3 + 0.1 + 0.05, ahead  # max_lag_s + its period (+ a step or two)
        # It stops voting: after max_hold_s the world goes on without it.
        last = ticks.last().stamp_ns
        await ticks.wait(lambda t: t.stamp_ns - last > 3e9, timeout=30, what="going on")
        ticks.close()


async def test_the_simulator_does_not_wait_for_a_behavior_that_goes_silent(
    port: int, tmp_path: Path
) -> None:
    """A behavior on another host is cut off (or dies): its votes stop coming. That is
    not a behavior falling behind: the world and the vehicle host's own traffic go on
    (issue #13: a cut between hosts must not stall the hub host), and the arbiters drop
    its votes as they age. The hold the simulator reports stays at zero."""
    async with open_cluster(port, tmp_path) as c:
        assert c.bus is not None
        ticks = Collector(c.bus, "damn/test/clock", ClockTick)
        status = Collector(c.bus, "damn/test/sim/status", SimStatus)
        c.node("damn.sim.node:SimNode", "sim", speedup=1.0, max_lag_s=0.3, max_hold_s=5.0)
        await ticks.wait(lambda t: True, what="the clock")
        pub = c.bus.publisher("damn/test/votes/turn/remote", TurnVotes)
        space = curvature_space(5, 0.5)
        seq = 0
        # It votes on time, at 10 Hz of simulated time, for 1 s ...
        last = ticks.last().stamp_ns
        while seq < 10:
            due = last + 100_000_000
            await ticks.wait(lambda t, due=due: t.stamp_ns >= due, what="0.1 s on")
            last, seq = ticks.last().stamp_ns, seq + 1
            header = VoteHeader(
                source="remote", seq=seq, stamp_ns=last, pose=Pose2D(x=0, y=0, theta=0)
            )
            pub.publish(
                TurnVotes(header=header, space=space_spec(space), votes=pack_f32(np.zeros(5)))
            )
        # ... then falls silent; 2 s of simulated time go by.
        await ticks.wait(lambda t: t.stamp_ns > last + 2_000_000_000, timeout=30, what="2 s on")
        after = await status.wait(lambda s: s.stamp_ns > last + 2_000_000_000, what="a status")
        assert after.held_s == 0.0, after.held_s
        ticks.close()
        status.close()


def test_pacing_drops_the_simulators_own_lateness_instead_of_bursting() -> None:
    step = 0.02 / 10  # 20 ms steps at 10x
    # On time: wait for the step.
    assert pace(100.0, 50 * step, 100.0 + 49 * step, 2 * step) == pytest.approx((100.0, step))
    # Slightly late (within two steps): catch up, start unchanged.
    start, delay = pace(100.0, 50 * step, 100.0 + 51 * step, 2 * step)
    assert start == 100.0
    assert delay == pytest.approx(-step)
    # Descheduled for 0.5 s: the schedule moves on, at most two steps to catch up.
    start, delay = pace(100.0, 50 * step, 100.0 + 50 * step + 0.5, 2 * step)
    assert delay == pytest.approx(-2 * step)
    assert start == pytest.approx(100.0 + 0.5 - 2 * step)
