"""The MAVLink driver: ArduPilot Rover in GUIDED mode, over pymavlink.

What goes out (as a ground station, system id ``source_system``, default 255):

- ``HEARTBEAT`` (MAV_TYPE_GCS) at ``heartbeat_hz`` (1 Hz);
- once the vehicle's heartbeat is seen: GUIDED (``MAV_CMD_DO_SET_MODE``,
  custom mode 15) until the heartbeat reports it, arming
  (``MAV_CMD_COMPONENT_ARM_DISARM``) until armed when ``arm=true`` (each only
  until achieved once: a later mode change or disarm by a pilot or a failsafe
  is logged and respected, never undone), and
  ``MAV_CMD_SET_MESSAGE_INTERVAL`` requests for LOCAL_POSITION_NED, ATTITUDE
  and GLOBAL_POSITION_INT at ``state_hz``;
- every control cycle of the bridge: ``SET_POSITION_TARGET_LOCAL_NED`` with
  frame ``MAV_FRAME_BODY_NED`` (8) and type mask 1511 (use vx, vy and yaw
  rate; ignore position, vz, acceleration and yaw). The rover stops by itself
  3 s after the last one, so a stalled bridge is safe.

Setpoint mapping. damn's curvature is positive for a LEFT turn (CCW seen from
above). MAVLink's body NED frame has z down, so a positive yaw rate turns the
vehicle clockwise (RIGHT); ArduPilot Rover passes ``yaw_rate`` straight to its
turn-rate controller (``target_turn_rate_cds = degrees(yaw_rate) * 100``). So::

    vx = speed          (m/s, forward; negative reverses, ArduPilot reads the sign of vx)
    vy = 0
    yaw_rate = -speed * curvature   (rad/s, NED: positive = clockwise)

State mapping (NED local frame -> damn world frame, x east, y north, theta
CCW from east)::

    x_world = y_ned (east), y_world = x_ned (north), theta = pi/2 - yaw_ned
    speed = forward component of the NED velocity (vx_ned cos yaw + vy_ned sin yaw)
    curvature = -yawspeed / speed   (0 below 0.05 m/s)

Position comes from LOCAL_POSITION_NED, else from GLOBAL_POSITION_INT
relative to the first fix (equirectangular); heading from ATTITUDE, else from
GLOBAL_POSITION_INT.hdg.

pymavlink I/O blocks, so it never runs on the event loop: one thread reads
(``recv_match`` with a timeout), one thread writes (heartbeats, mode and arm
requests, setpoints); :meth:`send` only puts into a thread-safe queue and
:meth:`poll_state` only reads a lock-protected snapshot. MAVLink 2 is used
(``MAVLINK20=1`` is set in this process's environment before connecting).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import os
import queue
import threading
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from damn.geometry import wrap_angle
from damn.messages import Pose2D, VehicleState

if TYPE_CHECKING:
    from damn.bridge import VehicleBridge

log = logging.getLogger("damn.bridge.mavlink")

MAV_FRAME_BODY_NED = 8
TYPE_MASK_VELOCITY_YAW_RATE = 1511
"""Bits set: ignore x, y, z (0-2), vz (5), ax, ay, az (6-8), yaw (10); use vx, vy, yaw rate."""
ROVER_MODE_GUIDED = 15
ROVER_MODE_HOLD = 4
MAV_TYPE_GCS = 6
MAV_TYPE_GROUND_ROVER = 10
MAV_AUTOPILOT_INVALID = 8
MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_STATE_ACTIVE = 4
MSG_ATTITUDE = 30
MSG_LOCAL_POSITION_NED = 32
MSG_GLOBAL_POSITION_INT = 33
MIN_SPEED_FOR_CURVATURE = 0.05
EARTH_RADIUS_M = 6_378_137.0


def setpoint(curvature: float, speed: float) -> tuple[float, float, float]:
    """``(vx, vy, yaw_rate)`` of a body-NED setpoint for a damn (curvature, speed)."""
    return speed, 0.0, -speed * curvature


def ned_to_world(x_ned: float, y_ned: float, yaw_ned: float) -> tuple[float, float, float]:
    """NED (north, east, yaw CW from north) -> damn world (east, north, theta CCW from east)."""
    return y_ned, x_ned, wrap_angle(math.pi / 2 - yaw_ned)


def geodetic_offset(lat: float, lon: float, lat0: float, lon0: float) -> tuple[float, float]:
    """(north, east) metres of (lat, lon) from (lat0, lon0), degrees (equirectangular)."""
    north = math.radians(lat - lat0) * EARTH_RADIUS_M
    east = math.radians(lon - lon0) * EARTH_RADIUS_M * math.cos(math.radians(lat0))
    return north, east


@dataclass
class Telemetry:
    """The newest values received from the vehicle (NED, SI units)."""

    local: tuple[float, float, float, float] | None = None
    """LOCAL_POSITION_NED (x, y, vx, vy)."""
    attitude: tuple[float, float] | None = None
    """ATTITUDE (yaw, yawspeed)."""
    global_pos: tuple[float, float, float, float, float | None] | None = None
    """GLOBAL_POSITION_INT (lat deg, lon deg, vx, vy, heading rad or None)."""
    origin: tuple[float, float] | None = None
    rx_mono_ns: int = 0
    version: int = 0

    def state(self, stamp_ns: int, frame: str) -> VehicleState | None:
        """A VehicleState, or None while position or heading is unknown."""
        if self.attitude is not None:
            yaw: float | None = self.attitude[0]
        elif self.global_pos is not None:
            yaw = self.global_pos[4]
        else:
            yaw = None
        if self.local is not None:
            xn, ye, vxn, vye = self.local
        elif self.global_pos is not None and self.origin is not None:
            lat, lon, vxn, vye, _ = self.global_pos
            xn, ye = geodetic_offset(lat, lon, *self.origin)
        else:
            return None
        if yaw is None:
            return None
        x, y, theta = ned_to_world(xn, ye, yaw)
        v = vxn * math.cos(yaw) + vye * math.sin(yaw)
        k = 0.0
        if self.attitude is not None and abs(v) >= MIN_SPEED_FOR_CURVATURE:
            k = -self.attitude[1] / v
        return VehicleState(
            stamp_ns=stamp_ns, pose=Pose2D(x=x, y=y, theta=theta, frame=frame), speed=v, curvature=k
        )


class MavlinkDriver:
    """ArduPilot Rover over MAVLink: GUIDED velocity + yaw-rate setpoints every cycle.

    Parameters: ``connection`` (pymavlink string: ``udpout:HOST:PORT``,
    ``udpin:HOST:PORT``, ``tcp:HOST:PORT``, a serial device ``/dev/ttyACM0``...),
    ``source_system`` (255, the GCS id ArduPilot expects), ``source_component``
    (190), ``target_system`` (None: the first vehicle heartbeat seen),
    ``target_component`` (1), ``arm`` (False), ``set_guided`` (True),
    ``disarm_on_close`` (False), ``heartbeat_hz`` (1), ``state_hz`` (10, the
    telemetry rate requested), ``retry_s`` (1, mode/arm/interval request
    period), ``stop_repeats`` (3 zero setpoints on close), ``frame`` (pose
    frame name, ``"odom"``). Setpoints are never sent before a vehicle is known
    (no broadcast motion commands).
    """

    def __init__(
        self,
        *,
        connection: str = "udpout:127.0.0.1:14550",
        source_system: int = 255,
        source_component: int = 190,
        target_system: int | None = None,
        target_component: int = 1,
        arm: bool = False,
        set_guided: bool = True,
        disarm_on_close: bool = False,
        heartbeat_hz: float = 1.0,
        state_hz: float = 10.0,
        retry_s: float = 1.0,
        stop_repeats: int = 3,
        frame: str = "odom",
    ) -> None:
        if not 1 <= source_system <= 255:
            raise ValueError(f"source_system must be in [1, 255], got {source_system}")
        if not heartbeat_hz > 0 or not state_hz > 0 or not retry_s > 0:
            raise ValueError("heartbeat_hz, state_hz and retry_s must be > 0")
        self.connection = connection
        self.source_system = source_system
        self.source_component = source_component
        self.target_system = target_system
        self.target_component = target_component
        self.arm = arm
        self.set_guided = set_guided
        self.disarm_on_close = disarm_on_close
        self.heartbeat_s = 1.0 / heartbeat_hz
        self.state_hz = state_hz
        self.retry_s = retry_s
        self.stop_repeats = max(1, stop_repeats)
        self.frame = frame

        self._bridge: VehicleBridge | None = None
        self._conn: Any = None
        self._out: queue.Queue[tuple[Any, ...]] = queue.Queue(maxsize=64)
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._tel = Telemetry()
        self._polled_version = 0
        self._threads: list[threading.Thread] = []
        self._t0 = time.monotonic()
        # vehicle status (written by the reader thread; ints/bools are atomic to read)
        self.vehicle_mode: int | None = None
        self.vehicle_armed = False
        self._guided_seen = False
        self._armed_seen = False
        self.vehicle_type: int | None = None
        self.last_heartbeat_mono = 0.0
        self.last_statustext = ""
        # counters
        self.setpoints_sent = 0
        self.setpoints_dropped = 0
        self.heartbeats_sent = 0
        self.messages_in = 0
        self.io_errors = 0

    # ------------------------------------------------------------------ loop side

    async def open(self, bridge: VehicleBridge) -> None:
        self._bridge = bridge
        os.environ["MAVLINK20"] = "1"  # before the dialect loads: both threads speak v2
        from pymavlink import mavutil  # type: ignore[import-untyped]

        def connect() -> Any:
            return mavutil.mavlink_connection(
                self.connection,
                source_system=self.source_system,
                source_component=self.source_component,
                dialect="ardupilotmega",
                autoreconnect=True,
            )

        self._conn = await asyncio.to_thread(connect)
        self._t0 = time.monotonic()
        self._stop.clear()
        for name, target in (("mavlink-rx", self._rx_loop), ("mavlink-tx", self._tx_loop)):
            th = threading.Thread(target=target, name=name, daemon=True)
            th.start()
            self._threads.append(th)
        log.info("MAVLink on %s as system %d", self.connection, self.source_system)

    def send(self, curvature: float, speed: float, now_ns: int) -> None:
        if self._conn is None:
            return
        self._put(("sp", *setpoint(curvature, speed)))

    def poll_state(self) -> VehicleState | None:
        if self._bridge is None:
            return None
        with self._lock:
            if self._tel.version == self._polled_version:
                return None
            self._polled_version = self._tel.version
            age_ns = time.monotonic_ns() - self._tel.rx_mono_ns
            return self._tel.state(self._bridge.clock.now_ns() - max(0, age_ns), self.frame)

    async def close(self) -> None:
        if self._conn is None:
            return
        tx = [t for t in self._threads if t.name == "mavlink-tx"]
        if self._bridge is None or not self._bridge.handed_over:  # else a replacement drives
            self._put(("stop",))
        self._put(("quit",))
        for th in tx:
            await asyncio.to_thread(th.join, 3.0)
        self._stop.set()
        for th in self._threads:
            await asyncio.to_thread(th.join, 3.0)
        self._threads.clear()
        with contextlib.suppress(Exception):
            self._conn.close()
        self._conn = None

    def info(self) -> dict[str, str]:
        hb_age = time.monotonic() - self.last_heartbeat_mono if self.last_heartbeat_mono else -1
        return {
            "connection": self.connection,
            "target": f"{self.target_system}/{self.target_component}",
            "vehicle_mode": str(self.vehicle_mode),
            "vehicle_armed": "1" if self.vehicle_armed else "0",
            "heartbeat_age_s": f"{hb_age:.2f}",
            "setpoints_sent": str(self.setpoints_sent),
            "setpoints_dropped": str(self.setpoints_dropped),
            "messages_in": str(self.messages_in),
            "io_errors": str(self.io_errors),
            "statustext": self.last_statustext,
        }

    def _put(self, item: tuple[Any, ...]) -> None:
        while True:
            try:
                self._out.put_nowait(item)
                return
            except queue.Full:
                with contextlib.suppress(queue.Empty):
                    self._out.get_nowait()  # the newest setpoint is the one that counts

    # ------------------------------------------------------------------ threads

    def _boot_ms(self) -> int:
        return int((time.monotonic() - self._t0) * 1000) & 0xFFFFFFFF

    def _rx_loop(self) -> None:
        conn = self._conn
        while not self._stop.is_set():
            try:
                m = conn.recv_match(blocking=True, timeout=0.2)
            except Exception as e:
                self.io_errors += 1
                log.warning("MAVLink receive failed: %r", e)
                self._stop.wait(0.2)
                continue
            if m is not None:
                self._handle(m)

    def _handle(self, m: Any) -> None:
        mtype = m.get_type()
        if mtype == "BAD_DATA":
            return
        self.messages_in += 1
        src = m.get_srcSystem()
        if mtype == "HEARTBEAT":
            if m.type == MAV_TYPE_GCS or m.autopilot == MAV_AUTOPILOT_INVALID:
                return  # another ground station or a router
            if self.target_system is None:
                self.target_system = src
                self.target_component = m.get_srcComponent()
                log.info("vehicle found: system %d component %d", src, self.target_component)
            if src != self.target_system:
                return
            mode = int(m.custom_mode)
            armed = bool(m.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)
            if mode != self.vehicle_mode and self._guided_seen:
                log.warning("vehicle mode %s -> %s (not forced back)", self.vehicle_mode, mode)
            if armed != self.vehicle_armed and self._armed_seen:
                log.warning("vehicle %s (not re-armed)", "armed" if armed else "disarmed")
            self.vehicle_type = m.type
            self.vehicle_mode = mode
            self.vehicle_armed = armed
            self._guided_seen |= mode == ROVER_MODE_GUIDED
            self._armed_seen |= armed
            self.last_heartbeat_mono = time.monotonic()
            return
        if src != self.target_system:
            return
        now = time.monotonic_ns()
        with self._lock:
            tel = self._tel
            if mtype == "LOCAL_POSITION_NED":
                tel.local = (float(m.x), float(m.y), float(m.vx), float(m.vy))
            elif mtype == "ATTITUDE":
                tel.attitude = (float(m.yaw), float(m.yawspeed))
            elif mtype == "GLOBAL_POSITION_INT":
                lat, lon = m.lat / 1e7, m.lon / 1e7
                hdg = None if m.hdg == 65535 else math.radians(m.hdg / 100.0)
                tel.global_pos = (lat, lon, m.vx / 100.0, m.vy / 100.0, hdg)
                if tel.origin is None:
                    tel.origin = (lat, lon)
            else:
                if mtype == "STATUSTEXT":
                    self.last_statustext = str(m.text)
                    log.info("vehicle: %s", m.text)
                elif mtype == "COMMAND_ACK":
                    log.debug("COMMAND_ACK %s result %s", m.command, m.result)
                return
            tel.rx_mono_ns = now
            tel.version += 1

    def _tx_loop(self) -> None:
        mav = self._conn.mav
        next_hb = 0.0
        next_retry = 0.0
        interval_requests = 0
        while True:
            now = time.monotonic()
            if now >= next_hb:
                self._io(
                    mav.heartbeat_send, MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID, 0, 0, MAV_STATE_ACTIVE
                )
                self.heartbeats_sent += 1
                next_hb = now + self.heartbeat_s
            if now >= next_retry:
                if self.target_system is None:
                    next_retry = now + 0.1  # look again soon for the vehicle's heartbeat
                else:
                    next_retry = now + self.retry_s
                    interval_requests = self._housekeeping(mav, interval_requests)
            timeout = max(0.0, min(next_hb, next_retry) - time.monotonic())
            try:
                item = self._out.get(timeout=timeout)
            except queue.Empty:
                continue
            items = [item]
            while True:
                try:
                    items.append(self._out.get_nowait())
                except queue.Empty:
                    break
            last_sp = None
            for it in items:
                if it[0] == "sp":
                    last_sp = it
                elif it[0] == "stop":
                    last_sp = None
                    for _ in range(self.stop_repeats):
                        self._send_setpoint(mav, 0.0, 0.0, 0.0)
                    if self.disarm_on_close and self.target_system is not None:
                        self._command(mav, MAV_CMD_COMPONENT_ARM_DISARM, 0)
                elif it[0] == "quit":
                    return
            if last_sp is not None:
                self._send_setpoint(mav, last_sp[1], last_sp[2], last_sp[3])

    def _housekeeping(self, mav: Any, interval_requests: int) -> int:
        # Only until achieved once: if a pilot or a failsafe later leaves GUIDED or
        # disarms, that decision stands (logged by the reader), never overridden.
        if self.set_guided and not self._guided_seen:
            self._command(
                mav, MAV_CMD_DO_SET_MODE, MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, ROVER_MODE_GUIDED
            )
        if self.arm and not self._armed_seen:
            self._command(mav, MAV_CMD_COMPONENT_ARM_DISARM, 1)
        with self._lock:
            have_state = self._tel.version > 0
        if interval_requests == 0 or (not have_state and interval_requests < 10):
            interval_us = int(1e6 / self.state_hz)
            for msg_id in (MSG_LOCAL_POSITION_NED, MSG_ATTITUDE, MSG_GLOBAL_POSITION_INT):
                self._command(mav, MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, interval_us)
            interval_requests += 1
        return interval_requests

    def _command(self, mav: Any, command: int, *params: float) -> None:
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        self._io(mav.command_long_send, self.target_system, self.target_component, command, 0, *p)

    def _send_setpoint(self, mav: Any, vx: float, vy: float, yaw_rate: float) -> None:
        if self.target_system is None:
            self.setpoints_dropped += 1  # never broadcast motion commands
            return
        self._io(
            mav.set_position_target_local_ned_send,
            self._boot_ms(),
            self.target_system,
            self.target_component,
            MAV_FRAME_BODY_NED,
            TYPE_MASK_VELOCITY_YAW_RATE,
            0.0,
            0.0,
            0.0,
            vx,
            vy,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            yaw_rate,
        )
        self.setpoints_sent += 1

    def _io(self, fn: Any, *args: Any) -> None:
        try:
            fn(*args)
        except Exception as e:
            self.io_errors += 1
            log.warning("MAVLink send failed: %r", e)
