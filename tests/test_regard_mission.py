"""The camera head in a running mission: every piece a process over Zenoh on loopback.

What the head (the actuator) was commanded is read on ``hw/head/cmd``, what it did
on ``state/head``; the field-of-regard arbiter is killed and frozen mid-mission.
"""

from __future__ import annotations

import math
import os
import signal
import tomllib
from pathlib import Path

import pytest

from damn.demo import build_demo_deployment
from damn.deploy import parse_deployment
from damn.deploy.supervisor import Supervisor
from damn.messages import ArbiterReport, HeadState, PanTiltCommand, SimStatus

from .harness import Collector

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parent.parent

# The vehicle stands still at the origin; one behavior votes for a region to the left.
STILL = """
name = "look"
namespace = "look"
sim_time = true
[hub]
host = "localhost"
port = 0
[hosts.localhost]
address = "127.0.0.1"
[zenoh]
multicast_scouting = false
[[process]]
name = "sim"
entry = "damn.sim.node:SimNode"
params = { scenario = "default", speedup = 2.0, head = { height = 1.5, range_max = 25 } }
[[process]]
name = "bridge"
entry = "bridges.vehicle:VehicleBridge"
params = { driver = "sim" }
[[process]]
name = "head_bridge"
entry = "bridges.pantilt:PanTiltBridge"
params = { driver = "sim", command = "regard" }
[[process]]
name = "regard"
entry = "damn.arbiters:ArbiterNode"
params = { core = "damn.arbiters.regard:RegardCore", rate_hz = 10, config = { height_m = 1.5, range_max_m = 25 } }
[[process]]
name = "look_goal"
entry = "behaviors.regard:LookAtGoal"
params = { goal = [10.0, 10.0], near_m = 12.0, far_m = 16.0, width_m = 2.0 }
"""


async def test_the_head_points_at_the_voted_region(tmp_path: Path) -> None:
    dep = parse_deployment(tomllib.loads(STILL), "still.toml")
    sup = Supervisor(dep, log_dir=tmp_path / "logs", echo=None, root=ROOT)
    await sup.start()
    try:
        assert sup.bus is not None
        heads = Collector(sup.bus, sup.topics.state("head"), HeadState)
        reports = Collector(sup.bus, sup.topics.report("regard"), ArbiterReport)
        # The goal square at (10, 10) is 14.1 m away at 45 degrees left.
        want_pan, want_tilt = math.radians(45.0), math.atan2(1.5, math.hypot(10, 10))
        await heads.wait(
            lambda h: abs(h.pan - want_pan) < math.radians(3) and abs(h.tilt - want_tilt) < 0.05,
            timeout=60,
            what="the head pointing at the voted region",
        )
        rep = await reports.wait(lambda r: r.status == "ok", what="an ok report")
        assert {b.name: b.status for b in rep.behaviors} == {"look_goal": "valid"}
        assert rep.decision["target_x"] == pytest.approx(10.0, abs=1.0)
        assert rep.decision["target_y"] == pytest.approx(10.0, abs=1.0)
    finally:
        await sup.shutdown()


async def test_killed_or_frozen_regard_arbiter_leaves_the_head_holding(tmp_path: Path) -> None:
    dep = build_demo_deployment(
        ROOT / "deployments" / "demo.toml", scenario="default", seed=1, speedup=2.0
    )
    sup = Supervisor(dep, log_dir=tmp_path / "logs", echo=None, root=ROOT)
    await sup.start()
    try:
        assert sup.bus is not None
        t = sup.topics
        status = Collector(sup.bus, t.sim_status, SimStatus)
        hw = Collector(sup.bus, t.hw("head", "cmd"), PanTiltCommand)
        regard = Collector(sup.bus, t.cmd("regard"), PanTiltCommand)
        await status.wait(lambda s: s.speed > 0.5, timeout=60, what="vehicle moving")
        await regard.wait(lambda c: True, timeout=30, what="the arbiter aiming the head")
        for how in ("kill", "freeze"):
            child = sup.children["regard"]
            pid = child.pid
            assert pid is not None
            if how == "kill":
                await sup.stop_child("regard")
            else:
                os.kill(pid, signal.SIGSTOP)
            # Past the bridge's deadline, the head is held: every command the same.
            n = len(hw.items)
            await hw.wait(lambda _, n=n: len(hw.items) > n + 40, timeout=30, what=f"{how}: cmds")
            tail = hw.messages[-20:]
            assert len({(c.pan, c.tilt) for c in tail}) == 1, f"{how}: the head still moved"
            assert all(math.isfinite(c.pan) and math.isfinite(c.tilt) for c in tail)
            if how == "kill":
                await sup.start_child("regard")
            else:
                os.kill(pid, signal.SIGCONT)
            # It aims again: new commands, following the moving vehicle.
            n = len(regard.items)
            await regard.wait(lambda _, n=n: len(regard.items) > n + 20, timeout=60, what="resumed")
            recent = hw.messages[-20:]
            assert len({(c.pan, c.tilt) for c in recent}) > 1, f"{how}: head not following"
        status.close()
        hw.close()
        regard.close()
    finally:
        await sup.shutdown()
