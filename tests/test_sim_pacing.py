"""The simulator never outruns the other processes: it holds its clock while the
arbiters' reports fall behind simulated time, and reports the real-time factor."""

from __future__ import annotations

import asyncio
from pathlib import Path

import pytest

from damn.messages import ArbiterReport, ClockTick, SimStatus

from .harness import Collector, open_cluster

pytestmark = pytest.mark.integration


async def test_the_simulator_waits_for_a_slow_arbiter_and_not_for_a_dead_one(
    port: int, tmp_path: Path
) -> None:
    async with open_cluster(port, tmp_path) as c:
        assert c.bus is not None
        ticks = Collector(c.bus, "damn/test/clock", ClockTick)
        status = Collector(c.bus, "damn/test/sim/status", SimStatus)
        c.node("damn.sim.node:SimNode", "sim", speedup=10.0, max_lag_s=0.3, max_hold_s=5.0)
        await ticks.wait(lambda t: True, what="the clock")
        pub = c.bus.publisher("damn/test/report/turn", ArbiterReport)
        # A slow "arbiter": one report every 0.5 s of wall time, stamped with the
        # simulated time it has seen. At 10x the world would run 5 s ahead per report.
        stamps = []
        for seq in range(1, 7):
            now = ticks.last().stamp_ns
            stamps.append(now)
            pub.publish(
                ArbiterReport(arbiter="turn", seq=seq, stamp_ns=now, strategy="fusion", status="ok")
            )
            await asyncio.sleep(0.5)
        ahead = (ticks.last().stamp_ns - stamps[-1]) / 1e9
        assert ahead <= 0.3 + 0.05, ahead  # held within max_lag_s of the newest report
        held = await status.wait(lambda s: s.held_s > 1.0, what="the hold reported")
        assert 0 < held.real_time_factor < 10.0
        # The arbiter dies: after max_hold_s the world goes on (the vehicle stops by itself).
        last = ticks.last().stamp_ns
        await ticks.wait(lambda t: t.stamp_ns - last > 3e9, timeout=30, what="the world goes on")
        ticks.close()
        status.close()
