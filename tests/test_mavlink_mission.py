"""A whole mission on the emulated MAVLink rover: ``deployments/mavlink_mission.toml``.

The project's rover emulator (``python -m bridges.mavlink_rover``) is the vehicle:
the supervisor runs the drive arbiter, SeekGoal, Cruise, GoalApproach and the
vehicle bridge with the ``mavlink`` driver; the bridge arms the rover, puts it in
GUIDED, sends body-frame velocity + yaw-rate setpoints and republishes its
telemetry as VehicleState, which closes the loop through the behaviors.
"""

from __future__ import annotations

import contextlib
import math
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from damn.deploy import load_deployment
from damn.deploy.supervisor import Supervisor
from damn.messages import VehicleState

from .conftest import terminate, wait_for
from .harness import Collector, free_udp_port, rover_log

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parent.parent
DEPLOYMENT = ROOT / "deployments" / "mavlink_mission.toml"
GOAL = (4.0, 7.0)  # m, world frame (east, north); the rover starts at the origin facing north


def group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


@contextlib.contextmanager
def rover(port: int, log: Path, out: Path) -> Iterator[subprocess.Popen[bytes]]:
    """The rover emulator on ``udpin:127.0.0.1:PORT``; killed by pid and reaped at the end."""
    with out.open("wb") as fh:
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "bridges.mavlink_rover",
                "--listen",
                f"udpin:127.0.0.1:{port}",
                "--log",
                str(log),
            ],
            cwd=ROOT,
            stdin=subprocess.DEVNULL,
            stdout=fh,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
    try:
        yield proc
    finally:
        terminate(proc, 5)


def distance_to_goal(s: VehicleState) -> float:
    return math.hypot(GOAL[0] - s.pose.x, GOAL[1] - s.pose.y)


def test_deployment_checks() -> None:
    r = subprocess.run(
        [sys.executable, "-m", "damn", "check", str(DEPLOYMENT)],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=60,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    dep = load_deployment(DEPLOYMENT, {"mavlink": "udpout:127.0.0.1:1", "goal": [1.0, 2.0]})
    bridge = dep.by_name("bridge").params
    assert bridge["driver"] == "mavlink"
    assert bridge["connection"] == "udpout:127.0.0.1:1"
    assert dep.by_name("seek_goal").params["goal"] == [1.0, 2.0]
    assert dep.by_name("goal_approach").params["goal"] == [1.0, 2.0]
    assert not dep.sim_time
    assert all(p.entry != "damn.sim.node:SimNode" for p in dep.process)


async def test_emulated_mavlink_rover_drives_the_mission_to_the_goal(tmp_path: Path) -> None:
    pytest.importorskip("pymavlink")
    port = free_udp_port()
    log = tmp_path / "rover.jsonl"
    with rover(port, log, tmp_path / "rover.out") as rover_proc:
        await wait_for(
            lambda: any(e["msg"] == "start" for e in rover_log(log)), timeout=20, what="rover up"
        )
        dep = load_deployment(
            DEPLOYMENT, {"mavlink": f"udpout:127.0.0.1:{port}", "goal": list(GOAL)}
        )
        sup = Supervisor(dep, log_dir=tmp_path / "logs", echo=None, root=ROOT)
        try:
            await sup.start()
            assert sup.bus is not None
            states = Collector(sup.bus, sup.topics.state("vehicle"), VehicleState)
            first = await states.wait(lambda s: True, timeout=30, what="state from the rover")
            assert distance_to_goal(first) > 7.0  # it starts about 8 m away
            await states.wait(lambda s: s.speed > 0.5, timeout=30, what="rover moving")
            arrived = await states.wait(
                lambda s: distance_to_goal(s) < 1.0, timeout=40, what="rover within 1 m of goal"
            )
            assert arrived.pose.x > 1.0  # it turned right (east) toward the goal on the way
            # GoalApproach stops it on the goal; the bridge keeps commanding the stop.
            stopped = await states.wait(
                lambda s: abs(s.speed) < 0.05 and distance_to_goal(s) < 1.0,
                timeout=20,
                what="rover stopped at the goal",
            )
            assert distance_to_goal(stopped) < 1.0
            states.close()
        finally:
            await sup.shutdown()
        assert rover_proc.poll() is None  # the emulator is not part of the deployment
        events = rover_log(log)
    for name, child in sup.children.items():
        assert child.proc is not None, name
        assert child.proc.returncode is not None, name
        assert not group_alive(child.proc.pid), f"{name}: process group still alive"
    assert sup.transport is None
    setpoints = [e for e in events if e["msg"] == "setpoint"]
    accepted = [e for e in setpoints if e["accepted"]]
    assert accepted, "the rover accepted no setpoint"
    assert all(e["frame"] == 8 and e["type_mask"] == 1511 for e in setpoints)
    assert any(e["vx"] > 0.5 for e in accepted)
    assert any(e["yaw_rate"] > 0.0 for e in accepted)  # NED: positive = turning right (east)
    assert any(e["msg"] == "mode" and e["custom_mode"] == 15 for e in events)
    assert any(e["msg"] == "arm" and e["armed"] and e["src"] == 255 for e in events)
