"""The MAVLink driver: ArduPilot Rover in GUIDED or PX4 in OFFBOARD, over pymavlink, and a pilot
who can always take the vehicle back.

What goes out (as a ground station, system id ``source_system``, default 255):

- ``HEARTBEAT`` (MAV_TYPE_GCS) at ``heartbeat_hz`` (1 Hz);
- once the vehicle's heartbeat is seen: the guided mode, requested with
  ``MAV_CMD_DO_SET_MODE`` until the heartbeat reports it (ArduPilot: custom mode
  15, GUIDED; PX4: main mode 6, OFFBOARD, requested only after setpoints have
  streamed for more than a second, as PX4 requires), arming
  (``MAV_CMD_COMPONENT_ARM_DISARM``) until armed when ``arm=true``,
  ``MAV_CMD_SET_MESSAGE_INTERVAL`` for LOCAL_POSITION_NED, ATTITUDE and
  GLOBAL_POSITION_INT at ``state_hz`` and (ArduPilot) ``MAV_CMD_REQUEST_MESSAGE``
  for GPS_GLOBAL_ORIGIN until the EKF origin is known;
- every control cycle of the bridge: one ``SET_POSITION_TARGET_LOCAL_NED``.

**The pilot comes first.** A setpoint that moves is sent only while the driver is
*engaged*, the vehicle is in its guided mode (GUIDED / OFFBOARD), armed, and its
heartbeat is fresh (``heartbeat_timeout_s``, 3 s); otherwise the setpoint is a
stop (zero velocity and turn rate), counted in ``setpoints_held`` when the bridge
wanted motion, with the reason in ``hold``. The start is the first engagement
(``engage_on_start``, true): the driver requests the guided mode and arming, each
until achieved once. Once the vehicle has been driven (guided and armed), leaving
the guided mode or a disarm -- a pilot's switch or an autopilot failsafe -- is a
*takeover*: the driver disengages, logs it, and forces nothing back. It sends
stops until an explicit re-engagement: ``damn engage`` (a query on
``damn/<ns>/engage/bridge/<name>``, answered with the bridge's NodeStatus) or
:meth:`MavlinkDriver.engage`; with ``reengage="guided"`` (a deployment option)
the pilot putting the vehicle back in the guided mode, armed, is that
re-engagement. An engagement requests the guided mode and arming again (only
``set_guided`` and ``arm`` allow), and motion resumes from a standstill: the speed
sent is capped at ``max_accel`` times the time since motion became allowed.
ArduPilot drops these setpoints without an EKF origin; the driver warns when none
is known ``origin_timeout_s`` (5 s) after the first heartbeat.

Setpoints, ArduPilot Rover (``autopilot="ardupilot"``): frame
``MAV_FRAME_BODY_NED`` (8), type mask 1511 (Rover reads velocity from bits 3-4 and
the yaw rate from bit 11: velocity + yaw rate, position, acceleration and yaw
ignored). damn's curvature is positive for a LEFT turn (CCW seen from above);
body NED has z down, so a positive yaw rate turns RIGHT; Rover passes
``yaw_rate`` to its turn-rate controller::

    vx = speed          (m/s, forward; negative reverses, ArduPilot reads the sign of vx)
    vy = 0
    yaw_rate = -speed * curvature   (rad/s, NED: positive = clockwise)

The rover stops by itself 3 s after the last one, so a stalled bridge is safe.

Setpoints, PX4 (``autopilot="px4"``): PX4's supported velocity combination uses
vx, vy and vz (type mask 1479: position, acceleration and yaw ignored, yaw rate
given), frame ``MAV_FRAME_LOCAL_NED`` (1). A PX4 differential or Ackermann rover
ignores yaw and yaw rate and steers toward the velocity's direction, so the
driver turns the velocity itself: a reference heading starts at the measured one
and turns at ``-speed * curvature`` (NED), never more than ``max_heading_lead``
(0.6 rad) from the measured heading; ``(vx, vy) = speed * (cos, sin)`` of it,
``vz = 0``, ``yaw_rate = -speed * curvature`` (a Mecanum rover uses it). Moving
needs the heading (ATTITUDE); reverse is not sent (a stop instead). PX4 leaves
OFFBOARD when setpoints come at 2 Hz or less: the bridge's ``rate_hz`` must be
above 2 (checked when the bridge is built). Setpoints stream from the start
(stops until engaged and in OFFBOARD): PX4 requires the stream before the switch.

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
from typing import TYPE_CHECKING, Any, Literal

from damn.geometry import wrap_angle
from damn.messages import DriveCommand, Pose2D, VehicleState

if TYPE_CHECKING:
    from damn.bridge import VehicleDriverContext
    from damn.transport.base import Closeable

log = logging.getLogger("damn.bridge.mavlink")

MAV_FRAME_LOCAL_NED = 1
MAV_FRAME_BODY_NED = 8
TYPE_MASK_VELOCITY_YAW_RATE = 1511
"""ArduPilot: bits set: ignore x, y, z (0-2), vz (5), ax, ay, az (6-8), yaw (10); use vx, vy,
yaw rate."""
PX4_TYPE_MASK_VELOCITY = 1479
"""PX4: bits set: ignore x, y, z (0-2), ax, ay, az (6-8), yaw (10); use vx, vy, vz, yaw rate."""
ROVER_MODE_GUIDED = 15
ROVER_MODE_HOLD = 4
PX4_MAIN_OFFBOARD = 6
MAV_TYPE_GCS = 6
MAV_TYPE_GROUND_ROVER = 10
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_INVALID = 8
MAV_AUTOPILOT_PX4 = 12
MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_CMD_REQUEST_MESSAGE = 512
MAV_STATE_ACTIVE = 4
MSG_ATTITUDE = 30
MSG_LOCAL_POSITION_NED = 32
MSG_GLOBAL_POSITION_INT = 33
MSG_GPS_GLOBAL_ORIGIN = 49
MIN_SPEED_FOR_CURVATURE = 0.05
EARTH_RADIUS_M = 6_378_137.0
PX4_STREAM_BEFORE_SWITCH_S = 1.2
"""PX4 switches to OFFBOARD only after more than a second of setpoints (a margin on it)."""
PX4_MIN_RATE_HZ = 2.0
Autopilot = Literal["ardupilot", "px4"]
Reengage = Literal["command", "guided"]
AUTOPILOT_IDS = {"ardupilot": MAV_AUTOPILOT_ARDUPILOTMEGA, "px4": MAV_AUTOPILOT_PX4}
GUIDED_NAME = {"ardupilot": "GUIDED", "px4": "OFFBOARD"}


def setpoint(curvature: float, speed: float) -> tuple[float, float, float]:
    """``(vx, vy, yaw_rate)`` of a body-NED setpoint for a damn (curvature, speed)."""
    return speed, 0.0, -speed * curvature


def px4_main_mode(custom_mode: int) -> int:
    """PX4's main mode: bits 16-23 of ``custom_mode`` (``px4_custom_mode.h``)."""
    return (int(custom_mode) >> 16) & 0xFF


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
    attitude_mono_ns: int = 0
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
    """ArduPilot Rover (GUIDED) or PX4 (OFFBOARD) over MAVLink; moving setpoints only while
    engaged, guided and armed (see the module doc).

    Parameters: ``connection`` (pymavlink string: ``udpout:HOST:PORT``,
    ``udpin:HOST:PORT``, ``tcp:HOST:PORT``, a serial device ``/dev/ttyACM0``...),
    ``autopilot`` (``"ardupilot"`` or ``"px4"``), ``source_system`` (255, the GCS id
    ArduPilot expects), ``source_component`` (190), ``target_system`` (None: the
    first vehicle heartbeat seen), ``target_component`` (1), ``arm`` (False),
    ``set_guided`` (True), ``engage_on_start`` (True), ``reengage`` (``"command"``:
    after a takeover only ``damn engage`` resumes; ``"guided"``: the pilot's return
    to the guided mode, armed, does too), ``disarm_on_close`` (False),
    ``heartbeat_hz`` (1), ``state_hz`` (10, the telemetry rate requested),
    ``retry_s`` (1, mode/arm/interval request period), ``heartbeat_timeout_s``
    (3), ``origin_timeout_s`` (5), ``max_heading_lead`` (0.6 rad, PX4),
    ``stop_repeats`` (3 zero setpoints on close), ``frame`` (pose frame name,
    ``"odom"``). Setpoints are never sent before a vehicle is known (no broadcast
    motion commands).
    """

    def __init__(
        self,
        *,
        connection: str = "udpout:127.0.0.1:14550",
        autopilot: Autopilot = "ardupilot",
        source_system: int = 255,
        source_component: int = 190,
        target_system: int | None = None,
        target_component: int = 1,
        arm: bool = False,
        set_guided: bool = True,
        engage_on_start: bool = True,
        reengage: Reengage = "command",
        disarm_on_close: bool = False,
        heartbeat_hz: float = 1.0,
        state_hz: float = 10.0,
        retry_s: float = 1.0,
        heartbeat_timeout_s: float = 3.0,
        origin_timeout_s: float = 5.0,
        max_heading_lead: float = 0.6,
        stop_repeats: int = 3,
        frame: str = "odom",
    ) -> None:
        if autopilot not in AUTOPILOT_IDS:
            raise ValueError(f"autopilot must be 'ardupilot' or 'px4', got {autopilot!r}")
        if reengage not in ("command", "guided"):
            raise ValueError(f"reengage must be 'command' or 'guided', got {reengage!r}")
        if not 1 <= source_system <= 255:
            raise ValueError(f"source_system must be in [1, 255], got {source_system}")
        for name, value in (
            ("heartbeat_hz", heartbeat_hz),
            ("state_hz", state_hz),
            ("retry_s", retry_s),
            ("heartbeat_timeout_s", heartbeat_timeout_s),
            ("origin_timeout_s", origin_timeout_s),
        ):
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be > 0, got {value!r}")
        if not (math.isfinite(max_heading_lead) and 0 < max_heading_lead < math.pi / 2):
            raise ValueError(f"max_heading_lead must be in (0, pi/2) rad, got {max_heading_lead!r}")
        self.connection = connection
        self.autopilot: Autopilot = autopilot
        self.source_system = source_system
        self.source_component = source_component
        self.target_system = target_system
        self.target_component = target_component
        self.arm = arm
        self.set_guided = set_guided
        self.reengage: Reengage = reengage
        self.disarm_on_close = disarm_on_close
        self.heartbeat_s = 1.0 / heartbeat_hz
        self.state_hz = state_hz
        self.retry_s = retry_s
        self.heartbeat_timeout_s = heartbeat_timeout_s
        self.origin_timeout_s = origin_timeout_s
        self.max_heading_lead = max_heading_lead
        self.stop_repeats = max(1, stop_repeats)
        self.frame = frame
        px4 = autopilot == "px4"
        self.mav_frame = MAV_FRAME_LOCAL_NED if px4 else MAV_FRAME_BODY_NED
        self.type_mask = PX4_TYPE_MASK_VELOCITY if px4 else TYPE_MASK_VELOCITY_YAW_RATE

        self._ctx: VehicleDriverContext | None = None
        self._conn: Any = None
        self._out: queue.Queue[tuple[Any, ...]] = queue.Queue(maxsize=64)
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._tel = Telemetry()
        self._polled_version = 0
        self._threads: list[threading.Thread] = []
        self._t0 = time.monotonic()
        self._engage_q: Closeable | None = None
        # vehicle status (written by the reader thread; ints/bools are atomic to read)
        self.vehicle_mode: int | None = None
        self.vehicle_armed = False
        self.vehicle_autopilot: int | None = None
        self.vehicle_type: int | None = None
        self.first_heartbeat_mono = 0.0
        self.last_heartbeat_mono = 0.0
        self.last_statustext = ""
        self.ekf_origin: tuple[float, float] | None = None
        self._origin_warned = False
        # engagement (under _ctl)
        self._ctl = threading.RLock()
        self.engaged = bool(engage_on_start)
        self.hold = "" if self.engaged else "not engaged: waiting for `damn engage`"
        self._driven = False  # guided and armed since the last engagement
        self._guided_seen = False  # requests stop once achieved (per engagement)
        self._armed_seen = False
        self._was_active = False
        self.takeovers = 0
        self.engagements = 0
        # setpoint stream (loop side)
        self._allowed_since_ns: int | None = None
        self._psi_ref: float | None = None
        self._last_send_ns: int | None = None
        self._stream_start = 0.0  # tx thread: the current uninterrupted setpoint stream
        self._last_sp_mono = 0.0
        self._mismatch_logged = False
        # counters
        self.setpoints_sent = 0
        self.setpoints_dropped = 0
        self.setpoints_held = 0
        self.heartbeats_sent = 0
        self.messages_in = 0
        self.io_errors = 0

    def check_bridge(self, bridge: Any) -> None:
        """Refuse a bridge this autopilot cannot work with (called when it is built)."""
        rate = getattr(bridge, "rate_hz", None)
        if self.autopilot == "px4" and rate is not None and rate <= PX4_MIN_RATE_HZ:
            raise ValueError(
                f"rate_hz must be > {PX4_MIN_RATE_HZ:g} with autopilot='px4' (PX4 leaves "
                f"OFFBOARD when setpoints come at 2 Hz or less), got {float(rate):g}"
            )

    # ------------------------------------------------------------------ engagement

    @property
    def guided_name(self) -> str:
        return GUIDED_NAME[self.autopilot]

    def in_guided(self, mode: int | None) -> bool:
        """Whether ``mode`` (a heartbeat's custom mode) is the guided mode of this autopilot."""
        if mode is None:
            return False
        if self.autopilot == "px4":
            return px4_main_mode(mode) == PX4_MAIN_OFFBOARD
        return mode == ROVER_MODE_GUIDED

    def engage(self, source: str = "operator") -> None:
        """(Re-)engage: request the guided mode and arming again (as configured) and let motion
        resume once the vehicle is guided and armed. Thread-safe."""
        with self._ctl:
            self.engaged = True
            self.hold = ""
            self._driven = False
            self._guided_seen = False
            self._armed_seen = False
            self.engagements += 1
        log.warning(
            "engaged by %s: moving setpoints once the vehicle is in %s and armed",
            source,
            self.guided_name,
        )

    def motion_allowed(self) -> tuple[bool, str]:
        """Whether a moving setpoint may go out now, and why not."""
        with self._ctl:
            if not self.engaged:
                return False, self.hold or "not engaged"
        if self.last_heartbeat_mono == 0.0:
            return False, "no vehicle heartbeat yet"
        if time.monotonic() - self.last_heartbeat_mono > self.heartbeat_timeout_s:
            return False, f"no vehicle heartbeat for {self.heartbeat_timeout_s:g} s"
        want = AUTOPILOT_IDS[self.autopilot]
        if self.vehicle_autopilot != want:
            return (
                False,
                f"the vehicle's autopilot is {self.vehicle_autopilot}, not {self.autopilot}",
            )
        if not self.in_guided(self.vehicle_mode):
            return False, f"vehicle in mode {self.vehicle_mode}, not {self.guided_name}"
        if not self.vehicle_armed:
            return False, "vehicle disarmed"
        return True, ""

    def _on_status(self, mode: int, armed: bool) -> None:
        """A heartbeat's mode and arming (reader thread): detect takeovers and re-engagements."""
        active = self.in_guided(mode) and armed
        with self._ctl:
            if self.engaged and active:
                self._driven = True
            if self.engaged and self._driven and not active:
                self.engaged = False
                self._driven = False
                self.takeovers += 1
                why = "disarmed" if not armed else f"mode {mode}"
                self.hold = f"pilot took over ({why}): waiting for `damn engage`" + (
                    f" or {self.guided_name} again" if self.reengage == "guided" else ""
                )
                log.warning(
                    "pilot took over (%s): sending stops only until re-engaged%s",
                    why,
                    f" or back in {self.guided_name}" if self.reengage == "guided" else "",
                )
            reengage = (
                not self.engaged and self.reengage == "guided" and active and not self._was_active
            )
            self._was_active = active
        if reengage:
            self.engage(f"the pilot ({self.guided_name} and armed again)")

    # ------------------------------------------------------------------ loop side

    async def open(self, ctx: VehicleDriverContext) -> None:
        self._ctx = ctx
        self.check_bridge(ctx)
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
        self._engage_q = ctx.bus.transport.queryable(self.engage_key(ctx), self._on_engage)
        log.info(
            "MAVLink on %s as system %d (%s, %s)",
            self.connection,
            self.source_system,
            self.autopilot,
            "engaged" if self.engaged else "waiting for `damn engage`",
        )

    @staticmethod
    def engage_key(ctx: VehicleDriverContext) -> str:
        """``damn/<ns>/engage/<role>/<name>``: the bridge's re-engagement queryable."""
        return f"{ctx.topics.prefix}/engage/{ctx.role}/{ctx.name}"

    def _on_engage(self, _key: str, payload: bytes) -> bytes:
        """The queryable (on the loop): engage, answer the bridge's status."""
        from damn.messages import encode

        who = payload.decode(errors="replace").strip() if payload else ""
        self.engage(f"query ({who})" if who else "query")
        assert self._ctx is not None
        return encode(self._ctx.status())

    def send(self, command: DriveCommand, now_ns: int) -> None:
        """One setpoint for ``command``'s curvature (1/m) and speed (m/s), queued for the tx
        thread: a stop unless motion is allowed (engaged, guided, armed), ramped from a
        standstill when motion becomes allowed. Never blocks."""
        if self._conn is None:
            return
        curvature, speed = command.curvature, command.speed
        allowed, _why = self.motion_allowed()
        if allowed and speed < 0 and self.autopilot == "px4":
            allowed = False  # reverse is not sent to PX4 (its rovers steer toward the velocity)
        heading = self._heading() if self.autopilot == "px4" else 0.0
        if heading is None:
            allowed = False  # PX4: the velocity's direction needs the vehicle's heading
        if not allowed or speed == 0.0:
            if not allowed:
                if speed != 0.0:
                    self.setpoints_held += 1
                self._allowed_since_ns = None  # motion resumes from a standstill
            self._psi_ref = None
            self._last_send_ns = now_ns
            self._put(("sp", 0.0, 0.0, 0.0))
            return
        if self._allowed_since_ns is None:
            self._allowed_since_ns = now_ns
        speed = self._ramped(speed, now_ns)
        if self.autopilot == "ardupilot" or heading is None:
            self._put(("sp", *setpoint(curvature, speed)))
        else:  # PX4
            self._put(("sp", *self._px4_velocity(curvature, speed, heading, now_ns)))
        self._last_send_ns = now_ns

    def _ramped(self, speed: float, now_ns: int) -> float:
        """Cap ``|speed|`` at ``max_accel`` times the time since motion became allowed (plus a
        period, the bridge's own first step), so motion resumes from a standstill."""
        ctx = self._ctx
        accel = None if ctx is None else ctx.limits.max_accel
        if ctx is None or accel is None or self._allowed_since_ns is None:
            return speed
        period = 1.0 / ctx.rate_hz
        cap = accel * ((now_ns - self._allowed_since_ns) / 1e9 + period)
        return math.copysign(min(abs(speed), cap), speed)

    def _heading(self) -> float | None:
        """The vehicle's NED yaw from ATTITUDE, None when unknown or older than a second."""
        with self._lock:
            att, at_ns = self._tel.attitude, self._tel.attitude_mono_ns
        if att is None or time.monotonic_ns() - at_ns > 1_000_000_000:
            return None
        return att[0]

    def _px4_velocity(
        self, curvature: float, speed: float, heading: float, now_ns: int
    ) -> tuple[float, float, float]:
        """(vx, vy, yaw_rate) in local NED: the velocity along a reference heading that turns
        at the commanded rate (PX4 rovers steer toward the velocity's direction)."""
        yaw_rate = -speed * curvature  # NED: positive clockwise
        if self._psi_ref is None or self._last_send_ns is None:
            psi = heading
        else:
            dt = min(max(0.0, (now_ns - self._last_send_ns) / 1e9), 0.5)
            psi = self._psi_ref + yaw_rate * dt
        lead = wrap_angle(psi - heading)
        lead = max(-self.max_heading_lead, min(self.max_heading_lead, lead))
        self._psi_ref = wrap_angle(heading + lead)
        return speed * math.cos(self._psi_ref), speed * math.sin(self._psi_ref), yaw_rate

    def poll_state(self) -> VehicleState | None:
        if self._ctx is None:
            return None
        with self._lock:
            if self._tel.version == self._polled_version:
                return None
            self._polled_version = self._tel.version
            age_ns = time.monotonic_ns() - self._tel.rx_mono_ns
            return self._tel.state(self._ctx.clock.now_ns() - max(0, age_ns), self.frame)

    async def close(self) -> None:
        if self._engage_q is not None:
            self._engage_q.close()
            self._engage_q = None
        if self._conn is None:
            return
        tx = [t for t in self._threads if t.name == "mavlink-tx"]
        if self._ctx is None or not self._ctx.handed_over():  # else a replacement drives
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
        allowed, why = self.motion_allowed()
        return {
            "connection": self.connection,
            "autopilot": self.autopilot,
            "target": f"{self.target_system}/{self.target_component}",
            "vehicle_mode": str(self.vehicle_mode),
            "vehicle_armed": "1" if self.vehicle_armed else "0",
            "engaged": "1" if self.engaged else "0",
            "moving_allowed": "1" if allowed else "0",
            "hold": why,
            "reengage": self.reengage,
            "takeovers": str(self.takeovers),
            "engagements": str(self.engagements),
            "ekf_origin": "set" if self.ekf_origin is not None else "unknown",
            "heartbeat_age_s": f"{hb_age:.2f}",
            "setpoints_sent": str(self.setpoints_sent),
            "setpoints_held": str(self.setpoints_held),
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
            want = AUTOPILOT_IDS[self.autopilot]
            if int(m.autopilot) != want and not self._mismatch_logged:
                self._mismatch_logged = True
                log.error(
                    "the vehicle's autopilot is MAV_AUTOPILOT %d, not %s (%d): no moving "
                    "setpoints (set autopilot=)",
                    m.autopilot,
                    self.autopilot,
                    want,
                )
            self.vehicle_type = m.type
            self.vehicle_autopilot = int(m.autopilot)
            self.vehicle_mode = mode
            self.vehicle_armed = armed
            with self._ctl:
                self._guided_seen |= self.in_guided(mode)
                self._armed_seen |= armed
            now = time.monotonic()
            if not self.first_heartbeat_mono:
                self.first_heartbeat_mono = now
            self.last_heartbeat_mono = now
            self._on_status(mode, armed)
            return
        if src != self.target_system:
            return
        now_ns = time.monotonic_ns()
        with self._lock:
            tel = self._tel
            if mtype == "LOCAL_POSITION_NED":
                tel.local = (float(m.x), float(m.y), float(m.vx), float(m.vy))
            elif mtype == "ATTITUDE":
                tel.attitude = (float(m.yaw), float(m.yawspeed))
                tel.attitude_mono_ns = now_ns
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
                elif mtype == "GPS_GLOBAL_ORIGIN":
                    if self.ekf_origin is None:
                        log.info("EKF origin %.7f, %.7f", m.latitude / 1e7, m.longitude / 1e7)
                    self.ekf_origin = (m.latitude / 1e7, m.longitude / 1e7)
                elif mtype == "COMMAND_ACK":
                    log.debug("COMMAND_ACK %s result %s", m.command, m.result)
                return
            tel.rx_mono_ns = now_ns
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
                    interval_requests = self._housekeeping(mav, interval_requests, now)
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

    def _housekeeping(self, mav: Any, interval_requests: int, now: float) -> int:
        # Only until achieved once per engagement: if a pilot or a failsafe later leaves the
        # guided mode or disarms, that decision stands (a takeover), never overridden.
        with self._ctl:
            engaged, guided_seen, armed_seen = self.engaged, self._guided_seen, self._armed_seen
        streaming = (
            self._last_sp_mono > 0
            and now - self._last_sp_mono < 0.5
            and now - self._stream_start >= PX4_STREAM_BEFORE_SWITCH_S
        )
        ready = self.autopilot != "px4" or streaming  # PX4 switches only on a live stream
        if engaged and ready and self.set_guided and not guided_seen:
            if self.autopilot == "px4":
                self._command(
                    mav,
                    MAV_CMD_DO_SET_MODE,
                    MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                    PX4_MAIN_OFFBOARD,
                    0,
                )
            else:
                self._command(
                    mav, MAV_CMD_DO_SET_MODE, MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, ROVER_MODE_GUIDED
                )
        if engaged and ready and self.arm and not armed_seen:
            self._command(mav, MAV_CMD_COMPONENT_ARM_DISARM, 1)
        with self._lock:
            have_state = self._tel.version > 0
        if interval_requests == 0 or (not have_state and interval_requests < 10):
            interval_us = int(1e6 / self.state_hz)
            for msg_id in (MSG_LOCAL_POSITION_NED, MSG_ATTITUDE, MSG_GLOBAL_POSITION_INT):
                self._command(mav, MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, interval_us)
            interval_requests += 1
        if self.autopilot == "ardupilot" and self.ekf_origin is None:
            self._command(mav, MAV_CMD_REQUEST_MESSAGE, MSG_GPS_GLOBAL_ORIGIN)
            waited = now - self.first_heartbeat_mono if self.first_heartbeat_mono else 0.0
            if waited >= self.origin_timeout_s and not self._origin_warned:
                self._origin_warned = True
                log.warning(
                    "the autopilot reports no EKF origin after %.0f s: ArduPilot Rover drops "
                    "SET_POSITION_TARGET_LOCAL_NED without one (it needs a GPS fix or "
                    "SET_GPS_GLOBAL_ORIGIN)",
                    waited,
                )
        return interval_requests

    def _command(self, mav: Any, command: int, *params: float) -> None:
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        self._io(mav.command_long_send, self.target_system, self.target_component, command, 0, *p)

    def _send_setpoint(self, mav: Any, vx: float, vy: float, yaw_rate: float) -> None:
        if self.target_system is None:
            self.setpoints_dropped += 1  # never broadcast motion commands
            return
        now = time.monotonic()
        if now - self._last_sp_mono > 0.5:
            self._stream_start = now
        self._last_sp_mono = now
        self._io(
            mav.set_position_target_local_ned_send,
            self._boot_ms(),
            self.target_system,
            self.target_component,
            self.mav_frame,
            self.type_mask,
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
