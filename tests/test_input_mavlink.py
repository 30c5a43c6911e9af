"""The MAVLink sensor bridge as a real process: a pymavlink sender on loopback (an
autopilot's companion computer) sends OBSTACLE_DISTANCE; the RangeScan arrives over Zenoh
with the obstacle where it was sent, refused inputs are counted by reason, and the
standard avoid behavior votes away from the obstacle in that scan."""

from __future__ import annotations

import asyncio
import math
import os
import threading
import time
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
import pytest
from behaviors.avoid import AvoidObstacles

from damn import Inputs
from damn.messages import NodeStatus, Pose2D, RangeScan, VehicleState

from .harness import Collector, free_udp_port, open_cluster, publish_every

pytestmark = pytest.mark.integration

UNKNOWN = 65535
MAV_FRAME_BODY_FRD = 12


def sectors() -> list[int]:
    """5-deg sectors from -90 deg FRD (left) clockwise: 12..16 are 30..10 deg left of
    forward, an obstacle 2 m away there; the rest unknown, sector 18 (forward) free."""
    d = [UNKNOWN] * 72
    for i in range(12, 17):
        d[i] = 200
    d[18] = 1001  # max_distance + 1: no obstacle
    return d


class Sender:
    """A pymavlink peer on ``udpin``: waits for the bridge's heartbeat, then sends."""

    def __init__(self, port: int) -> None:
        os.environ["MAVLINK20"] = "1"
        from pymavlink import mavutil  # type: ignore[import-untyped]

        self.conn: Any = mavutil.mavlink_connection(
            f"udpin:127.0.0.1:{port}", source_system=1, source_component=197, dialect="common"
        )
        self.stop = threading.Event()
        self.t0 = time.monotonic()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def send(self, t_us: int, frame: int = MAV_FRAME_BODY_FRD) -> None:
        self.conn.mav.obstacle_distance_send(t_us, 0, sectors(), 5, 20, 1000, 0.0, -90.0, frame)

    def _run(self) -> None:
        while self.conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.2) is None:
            if self.stop.is_set():
                return
        last = 0
        while not self.stop.is_set():
            last = int((time.monotonic() - self.t0) * 1e6)  # time since "boot"
            self.send(last)
            self.send(last)  # a repeat: refused as stale
            self.send(last + 1, frame=8)  # BODY_NED: not an OBSTACLE_DISTANCE frame
            self.stop.wait(0.1)

    def close(self) -> None:
        self.stop.set()
        self.thread.join(2)
        self.conn.close()


async def test_obstacle_distance_becomes_a_scan_that_avoid_steers_away_from(
    port: int, tmp_path: Path
) -> None:
    udp = free_udp_port()
    sender = Sender(udp)
    try:
        async with open_cluster(port, tmp_path) as c:
            assert c.bus is not None
            t = c.topics
            scans = Collector(c.bus, t.sensor("scan"), RangeScan)
            c.node(
                "bridges.inputs.mavlink_sensors:MavlinkSensors",
                "sensors",
                connection=f"udpout:127.0.0.1:{udp}",
            )
            state = VehicleState(
                stamp_ns=time.time_ns(), pose=Pose2D(x=3.0, y=-1.0, theta=0.5), speed=0, curvature=0
            )
            states = asyncio.create_task(
                publish_every(c.bus, t.state("vehicle"), lambda: state, 20)
            )
            scan = await scans.wait(
                lambda s: s.pose == state.pose, timeout=30, what="a scan at the vehicle pose"
            )
            assert scan.max_range == pytest.approx(10.01)
            pts = scan.points()
            # five sectors, FRD -30..-10 deg (clockwise) = 30..10 deg left, 2 m away
            bearings = sorted(round(math.degrees(math.atan2(y, x)), 3) for x, y in pts)
            assert bearings == pytest.approx([10.0, 15.0, 20.0, 25.0, 30.0], abs=1e-3)
            assert np.hypot(pts[:, 0], pts[:, 1]) == pytest.approx(np.full(5, 2.0), abs=1e-5)
            stamps = [s.stamp_ns for s in scans.messages]
            assert stamps == sorted(set(stamps))  # each scan once, none again

            avoid = AvoidObstacles("avoid", max_curvature=0.5)
            votes = np.asarray(avoid.vote(Inputs(state=state, scan=scan)))
            right, left = votes[: avoid.space.n // 2], votes[avoid.space.n // 2 + 1 :]
            assert avoid.space.values[0] < 0  # the first options turn right
            assert right.mean() > left.mean()
            assert votes[np.argmax(votes)] > votes[-1]

            replies = await c.bus.transport.query(t.node("input", "sensors"), timeout=2)
            info = msgspec.msgpack.decode(replies[0][1], type=NodeStatus).info
            assert int(info["refused_stale"]) >= 1
            assert int(info["refused_frame"]) >= 1
            assert int(info["dropped_unknown"]) >= 66
            assert int(info["scans_published"]) >= 1
            scans.close()
            states.cancel()
    finally:
        sender.close()
