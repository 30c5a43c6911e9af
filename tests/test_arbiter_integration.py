"""Turn arbiter over real Zenoh: real processes on loopback, scripted behaviors."""

from __future__ import annotations

import asyncio
import signal
import time
from pathlib import Path

import pytest

from damn.messages import ArbiterReport, Pose2D, TurnCommand, VehicleState

from .harness import Collector, open_cluster, publish_every, statuses

pytestmark = pytest.mark.integration

BUMP = "behaviors.scripted:Bump"
ARBITER = "damn.arbiter:ArbiterNode"


def vehicle_at_origin() -> VehicleState:
    return VehicleState(
        stamp_ns=time.time_ns(), pose=Pose2D(x=0.0, y=0.0, theta=0.0), speed=0.0, curvature=0.0
    )


async def test_fusion_liveliness_ttl_pose_future(port: int, tmp_path: Path) -> None:
    async with open_cluster(port, tmp_path) as c:
        assert c.bus is not None
        t = c.topics
        reports = Collector(c.bus, t.report("turn"), ArbiterReport)
        cmds = Collector(c.bus, t.cmd("turn"), TurnCommand)
        alive = c.bus.transport.watch_liveliness(t.alive_all("behavior"))
        state = asyncio.create_task(publish_every(c.bus, t.state("vehicle"), vehicle_at_origin, 20))
        try:
            c.node(
                ARBITER,
                "turn",
                rate_hz=20,
                turn={"weights": {"b1": 0.8, "b2": 0.2}, "default_weight": 1.0},
            )
            b1 = c.node(BUMP, "b1", desired=0.04, rate_hz=20)
            c.node(BUMP, "b2", desired=0.0, rate_hz=20)

            # Figure 3 over the wire: 0.8 at 0.04 and 0.2 at 0.0 fuse to ~0.0330.
            rep = await reports.wait(
                lambda r: statuses(r) == {"b1": "valid", "b2": "valid"}, what="b1+b2 valid"
            )
            assert rep.status == "ok"
            assert rep.command == pytest.approx(0.0330, abs=5e-5)
            assert set(rep.latency_s) == {"b1", "b2"}
            await cmds.wait(lambda m: m.curvature == pytest.approx(0.0330, abs=5e-5))

            # SIGKILL b1: the command shifts to b2's 0.0 within one cycle of the token loss.
            c.kill(b1)
            while True:
                ev = await asyncio.wait_for(alive.recv(), 20)
                if ev.key.endswith("/b1") and not ev.alive:
                    break
            seen_at = reports.last().seq
            rep = await reports.wait(lambda r: "b1" not in statuses(r), what="b1 forgotten")
            assert rep.seq <= seen_at + 2, (rep.seq, seen_at)
            assert rep.command == pytest.approx(0.0, abs=1e-9)

            # A behavior that stays alive but stops voting drops out after its TTL...
            c.node(BUMP, "b3", desired=-0.1, rate_hz=20, ttl_s=0.5, silent_after_s=1.0)
            await reports.wait(lambda r: statuses(r).get("b3") == "valid", what="b3 valid")
            await reports.wait(lambda r: statuses(r).get("b3") == "stale", what="b3 stale")
            rep = reports.last()
            assert rep.command == pytest.approx(0.0, abs=1e-9)  # only b2 counts
            # ...and counts again once restarted.
            b3 = next(ch for ch in c.children if ch.name == "b3")
            c.kill(b3, signal.SIGTERM)
            assert c.reap(b3) == 0
            c.node(BUMP, "b3", desired=-0.1, rate_hz=20, ttl_s=0.5)
            await reports.wait(lambda r: statuses(r).get("b3") == "valid", what="b3 valid again")

            # Votes for a far-away pose, or stamped in the future, are reported and ignored.
            c.node(BUMP, "far", desired=0.12, rate_hz=20, pose_offset_m=25.0)
            c.node(BUMP, "ahead", desired=0.12, rate_hz=20, stamp_offset_s=5.0)
            rep = await reports.wait(
                lambda r: statuses(r).get("far") == "pose" and statuses(r).get("ahead") == "future",
                what="far=pose, ahead=future",
            )
            assert set(rep.latency_s) == {"b2", "b3"}
            assert rep.command is not None
            assert rep.command < 0  # b3 (-0.1) and b2 (0.0) only
        finally:
            state.cancel()
            reports.close()
            cmds.close()
            alive.close()


async def test_no_valid_votes_is_explicit(port: int, tmp_path: Path) -> None:
    async with open_cluster(port, tmp_path) as c:
        assert c.bus is not None
        reports = Collector(c.bus, c.topics.report("turn"), ArbiterReport)
        cmds = Collector(c.bus, c.topics.cmd("turn"), TurnCommand)
        try:
            c.node(ARBITER, "turn", rate_hz=20)
            rep = await reports.wait(lambda r: r.seq >= 3, what="three reports")
            assert rep.status == "no_valid_votes"
            assert rep.command is None
            assert rep.chosen_bin == -1
            assert cmds.items == []
        finally:
            reports.close()
            cmds.close()
