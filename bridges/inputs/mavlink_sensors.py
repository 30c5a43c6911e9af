"""The MAVLink sensor bridge: an autopilot's range readings as a RangeScan on the bus.

Run it as ``damn run bridges.inputs.mavlink_sensors:MavlinkSensors --name sensors
--params '{"connection": "udpout:127.0.0.1:14551"}'``. It opens its own pymavlink link
(a router port, or a second UDP port of the autopilot: the vehicle bridge keeps its
own), sends a ground-station HEARTBEAT at 1 Hz so a router or the autopilot learns its
address, and reads:

- ``OBSTACLE_DISTANCE`` (``source="obstacle_distance"``, the default): each message
  becomes one scan at once (:func:`bridges.inputs.scans.obstacle_distance_to_rangescan`);
  north-aligned frames are turned into the body frame by the latest ``ATTITUDE.yaw``;
- ``DISTANCE_SENSOR`` (``source="distance_sensor"``): the newest reading of each
  rangefinder (by system, component, ``id`` and ``orientation``) younger than
  ``max_age_s``, as one 8-beam scan at ``rate_hz``
  (:func:`~bridges.inputs.scans.distance_sensors_to_rangescan`), published only when a
  new reading arrived since the last scan.

Both are published on ``damn/<ns>/sensor/<scan>`` (``scan="scan"``, the key the
standard behaviors read), stamped with the reading's time on this node's clock
(:class:`bridges.inputs.freshness.Freshness`) and the latest vehicle pose from
``damn/<ns>/state/<vehicle>`` (until one arrives: the origin in frame ``base_link``,
which no behavior moves). A reading that is stale (a repeat), old, from the future,
of the wrong length, in an unknown frame or orientation, or mostly invalid is refused
and counted by reason (``refused_<reason>`` in the status info); dropped beams are
counted as ``dropped_<reason>``. A sensor that goes silent publishes nothing: the
behaviors' votes expire. Run two bridges (two ``scan`` names) for both sources.
"""

from __future__ import annotations

import asyncio
import os
import threading
import time
from collections import Counter
from typing import Any, Literal

from bridges.inputs.freshness import Freshness
from bridges.inputs.scans import (
    Converted,
    Refused,
    distance_sensors_to_rangescan,
    obstacle_distance_to_rangescan,
)
from damn.messages import Pose2D, RangeScan, VehicleState
from damn.node import Node
from damn.wiring import Port, Wiring

Source = Literal["obstacle_distance", "distance_sensor"]
MESSAGES = {"obstacle_distance": "OBSTACLE_DISTANCE", "distance_sensor": "DISTANCE_SENSOR"}
MAV_TYPE_GCS = 6
MAV_AUTOPILOT_INVALID = 8
MAV_STATE_ACTIVE = 4
NO_POSE = Pose2D(x=0.0, y=0.0, theta=0.0, frame="base_link")


class MavlinkSensors(Node):
    """DISTANCE_SENSOR or OBSTACLE_DISTANCE over MAVLink -> RangeScan (see the module doc).

    Params: ``connection`` (pymavlink string, ``"udpout:127.0.0.1:14551"``), ``source``
    (``"obstacle_distance"`` or ``"distance_sensor"``), ``scan`` (``"scan"``),
    ``vehicle`` (``"vehicle"``, the state key for the pose), ``rate_hz`` (10, the
    DISTANCE_SENSOR scan rate), ``max_age_s`` (0.5), ``future_s`` (0.2),
    ``source_system`` (255), ``source_component`` (191, onboard computer).
    """

    role = "input"

    def __init__(
        self,
        name: str,
        *,
        connection: str = "udpout:127.0.0.1:14551",
        source: Source = "obstacle_distance",
        scan: str = "scan",
        vehicle: str = "vehicle",
        rate_hz: float = 10.0,
        max_age_s: float = 0.5,
        future_s: float = 0.2,
        source_system: int = 255,
        source_component: int = 191,
        ns: str | None = None,
    ) -> None:
        super().__init__(name, ns=ns)
        if source not in MESSAGES:
            raise ValueError(f"source must be one of {sorted(MESSAGES)}, got {source!r}")
        for what, v in (("rate_hz", rate_hz), ("max_age_s", max_age_s), ("future_s", future_s)):
            if not v > 0:
                raise ValueError(f"{what} must be > 0, got {v!r}")
        self.connection = connection
        self.source: Source = source
        self.scan_key = self.topics.sensor(scan)
        self.state_key = self.topics.state(vehicle)
        self.rate_hz = float(rate_hz)
        self.freshness = Freshness(max_age_s=max_age_s, future_s=future_s)
        self.source_system, self.source_component = source_system, source_component
        self.refused: Counter[str] = Counter()
        self.dropped: Counter[str] = Counter()
        self.published = 0
        self.last_scan_ns = 0
        self._pose = NO_POSE
        self._yaw_ned: float | None = None
        self._readings: dict[tuple[int, ...], tuple[int, Any]] = {}  # key -> (when ns, msg)
        self._new_reading = False
        self._conn: Any = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def wiring(self) -> Wiring:
        return Wiring(
            publishes=[Port(self.scan_key, RangeScan)],
            subscribes=[Port(self.state_key, VehicleState)],
        )

    async def setup(self) -> None:
        self._pub = self.bus.publisher(self.scan_key, RangeScan)
        self._state = self.bus.subscribe(self.state_key, VehicleState, delivery="latest")
        os.environ["MAVLINK20"] = "1"  # before the dialect loads
        from pymavlink import mavutil  # type: ignore[import-untyped]

        def connect() -> Any:
            return mavutil.mavlink_connection(
                self.connection,
                source_system=self.source_system,
                source_component=self.source_component,
                dialect="common",
                autoreconnect=True,
            )

        self._conn = await asyncio.to_thread(connect)
        loop = asyncio.get_running_loop()
        self._thread = threading.Thread(
            target=self._rx_loop, args=(loop,), name="mavlink-sensors", daemon=True
        )
        self._thread.start()
        if self.source == "distance_sensor":
            self.spawn(self.every(self.rate_hz, self._publish_distance), name="distance-scan")

    async def teardown(self) -> None:
        self._stop.set()
        if self._thread is not None:
            await asyncio.to_thread(self._thread.join, 2.0)
        if self._conn is not None:
            self._conn.close()

    def info(self) -> dict[str, str]:
        age = (self.clock.now_ns() - self.last_scan_ns) / 1e9 if self.last_scan_ns else -1.0
        out = {
            "connection": self.connection,
            "source": MESSAGES[self.source],
            "scan_key": self.scan_key,
            "scans_published": str(self.published),
            "scan_age_s": f"{age:.2f}",
        }
        out.update({f"refused_{k}": str(v) for k, v in sorted(self.refused.items())})
        out.update({f"dropped_{k}": str(v) for k, v in sorted(self.dropped.items())})
        return out

    # ------------------------------------------------------------------ reader thread

    def _rx_loop(self, loop: asyncio.AbstractEventLoop) -> None:
        """Heartbeats out, readings in (pymavlink blocks: never on the event loop)."""
        wanted = [MESSAGES[self.source], "ATTITUDE"]
        next_hb = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_hb:
                next_hb = now + 1.0
                try:
                    self._conn.mav.heartbeat_send(
                        MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID, 0, 0, MAV_STATE_ACTIVE
                    )
                except OSError as e:
                    self.log.warning("MAVLink heartbeat failed: %r", e)
            try:
                m = self._conn.recv_match(type=wanted, blocking=True, timeout=0.2)
            except Exception as e:  # a closed or broken link: keep trying until stopped
                self.log.warning("MAVLink receive failed: %r", e)
                self._stop.wait(0.2)
                continue
            if m is not None:
                loop.call_soon_threadsafe(self._on_message, m)

    # ------------------------------------------------------------------ loop side

    def _on_message(self, m: Any) -> None:
        if m.get_type() == "ATTITUDE":
            self._yaw_ned = float(m.yaw)
            return
        for _, state in self._state.drain():
            self._pose = state.pose
        if m.get_type() == "OBSTACLE_DISTANCE":
            self._on_obstacle_distance(m)
        else:
            self._on_distance_sensor(m)

    def _fresh(self, source: tuple[int, ...], stamp_ns: int) -> int | None:
        reason, when = self.freshness.check(source, stamp_ns, self.clock.now_ns())
        if reason:
            self.refused[reason] += 1
            return None
        return when

    def _convert(self, fn: Any, *args: Any, **kw: Any) -> Converted | None:
        try:
            out: Converted = fn(*args, **kw)
        except Refused as e:
            self.refused[e.reason] += 1
            return None
        self.dropped.update(out.dropped)
        return out

    def _on_obstacle_distance(self, m: Any) -> None:
        when = self._fresh((m.get_srcSystem(), m.get_srcComponent()), int(m.time_usec) * 1000)
        if when is None:
            return
        out = self._convert(
            obstacle_distance_to_rangescan,
            list(m.distances),
            increment=int(m.increment),
            min_distance=int(m.min_distance),
            max_distance=int(m.max_distance),
            increment_f=float(m.increment_f),
            angle_offset=float(m.angle_offset),
            frame=int(m.frame),
            yaw_ned=self._yaw_ned,
            stamp_ns=when,
            pose=self._pose,
        )
        if out is not None:
            self._publish(out.scan)

    def _on_distance_sensor(self, m: Any) -> None:
        key = (m.get_srcSystem(), m.get_srcComponent(), int(m.id), int(m.orientation))
        when = self._fresh(key, int(m.time_boot_ms) * 1_000_000)
        if when is None:
            return
        # one reading on its own first: an unusable one is counted once, and never kept
        alone = self._convert(distance_sensors_to_rangescan, [m], when, self._pose)
        if alone is None:
            return
        self._readings[key] = (when, m)
        self._new_reading = True

    def _publish_distance(self) -> None:
        if not self._new_reading:
            return  # nothing new: never the same scan again
        self._new_reading = False
        now = self.clock.now_ns()
        horizon = now - int(self.freshness.max_age_s * 1e9)
        self._readings = {k: v for k, v in self._readings.items() if v[0] >= horizon}
        if not self._readings:
            return
        newest = max(when for when, _ in self._readings.values())
        try:
            out = distance_sensors_to_rangescan(
                [m for _, m in self._readings.values()], newest, self._pose
            )
        except Refused as e:  # each reading passed alone: not expected, still counted
            self.refused[e.reason] += 1
            return
        self._publish(out.scan)

    def _publish(self, scan: RangeScan) -> None:
        self._pub.publish(scan)
        self.published += 1
        self.last_scan_ns = scan.stamp_ns
