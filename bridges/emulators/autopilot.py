"""Rover autopilots on MAVLink/UDP for tests: ArduPilot Rover and PX4, each from its own sources.

Run one standalone (JSON lines of what happens go to stdout)::

    python -m bridges.emulators.autopilot --autopilot px4 --udp-port 14550

or in a test: ``with ArduRoverEmulator() as emu:`` and give the MAVLink driver
``connection=emu.connection`` (``udpout:127.0.0.1:PORT``). Like a MAVLink router,
the emulator binds a UDP socket on 127.0.0.1 and treats every address that sends
it a datagram as a peer. Both share a kinematic unicycle in NED (``yaw`` from
north, clockwise), HEARTBEAT at ``heartbeat_hz``, LOCAL_POSITION_NED, ATTITUDE and
GLOBAL_POSITION_INT at ``telemetry_hz`` (``MAV_CMD_SET_MESSAGE_INTERVAL`` is
honoured), COMMAND_ACK for every COMMAND_LONG, and the pilot's knobs:
:meth:`RoverAutopilot.pilot_mode` (an RC mode switch), :meth:`~RoverAutopilot.pilot_disarm`
and :meth:`~RoverAutopilot.pilot_arm`. The vehicle moves only while armed and in
its guided mode; a pilot's mode, like MANUAL with the sticks centred, keeps it
still. Every SET_POSITION_TARGET_LOCAL_NED is recorded (:attr:`RoverAutopilot.setpoints`,
with ``accepted`` and ``why``), every event too (:attr:`RoverAutopilot.events`).

:class:`ArduRoverEmulator` follows ArduPilot Rover's source
(``Rover/GCS_MAVLink_Rover.cpp`` ``handle_set_position_target_local_ned``,
``Rover/defines.h``, ``Rover/mode.h``): modes MANUAL 0, HOLD 4, AUTO 10, GUIDED
15 (``custom_mode``); a setpoint is ignored outside GUIDED and **without an EKF
origin** (:attr:`ArduRoverEmulator.origin`; ``MAV_CMD_REQUEST_MESSAGE`` for
GPS_GLOBAL_ORIGIN answers it when set); frames LOCAL_NED, LOCAL_OFFSET_NED,
BODY_NED, BODY_OFFSET_NED; type-mask bits as Rover reads them (position ignored
if bit 0 or 1, velocity if bit 3 or 4, acceleration if bit 6 or 7, yaw bit 10,
yaw rate bit 11): acceleration not ignored -> STATUSTEXT and ignored; velocity +
yaw rate -> speed ``sign(vx) * hypot(vx, vy)`` and turn rate ``yaw_rate`` (NED,
positive clockwise); velocity alone -> that heading. GUIDED stops after 3 s
without a setpoint, and entering GUIDED starts stopped.

:class:`Px4RoverEmulator` follows PX4's documentation (Offboard mode, "MAVLink
Offboard Control / Rover" and "Offboard Parameters"; the custom mode layout of
``px4_custom_mode.h``: main mode in bits 16-23, sub mode in 24-31): MANUAL 1,
POSCTL 3, AUTO 4 (LOITER sub mode 3, the rover's Hold), OFFBOARD 6. The offboard
signal is a stream of supported setpoints; switching to OFFBOARD is refused
(COMMAND_ACK TEMPORARILY_REJECTED) unless the stream has lasted more than a
second at more than 2 Hz; in OFFBOARD a stream that stops for 0.5 s plus
``COM_OF_LOSS_T`` (1 s) fails safe to Hold. Supported: velocity setpoints (the
position bits set, all of vx, vy and vz used, as "Velocity setpoint (only vx, vy,
vz)") in LOCAL_NED or BODY_NED (rotated by the heading); a differential rover
ignores yaw and yaw rate and steers its heading toward the velocity's direction
(yaw rate ``2 * error``, at most 1.5 rad/s) at speed ``hypot(vx, vy)``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import select
import signal
import socket
import sys
import threading
import time
from dataclasses import dataclass
from typing import Any, ClassVar

from bridges.emulators.base import Emulator

MAV_TYPE_GROUND_ROVER = 10
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_PX4 = 12
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_MODE_FLAG_GUIDED_ENABLED = 8
MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_STATE_STANDBY = 3
MAV_STATE_ACTIVE = 4
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_CMD_REQUEST_MESSAGE = 512
MAV_RESULT_ACCEPTED = 0
MAV_RESULT_TEMPORARILY_REJECTED = 1
MAV_RESULT_DENIED = 2
MAV_RESULT_UNSUPPORTED = 3
MSG_GPS_GLOBAL_ORIGIN = 49
MSG_ATTITUDE = 30
MSG_LOCAL_POSITION_NED = 32
MSG_GLOBAL_POSITION_INT = 33
MAV_FRAME_LOCAL_NED = 1
MAV_FRAME_LOCAL_OFFSET_NED = 7
MAV_FRAME_BODY_NED = 8
MAV_FRAME_BODY_OFFSET_NED = 9
EARTH_RADIUS_M = 6_378_137.0


def wrap(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


@dataclass(frozen=True, slots=True)
class Setpoint:
    """One SET_POSITION_TARGET_LOCAL_NED received."""

    t: float
    src: int
    frame: int
    type_mask: int
    vx: float
    vy: float
    vz: float
    yaw: float
    yaw_rate: float
    mode: int
    armed: bool
    accepted: bool
    why: str


class RoverAutopilot(Emulator):
    """What both autopilots share (see the module doc); subclasses decide the protocol."""

    autopilot: ClassVar[int] = 0
    thread_name = "autopilot-emulator"

    def __init__(
        self,
        *,
        udp_port: int = 0,
        host: str = "127.0.0.1",
        sysid: int = 1,
        heartbeat_hz: float = 1.0,
        telemetry_hz: float = 10.0,
        physics_hz: float = 50.0,
        max_speed: float = 5.0,
        yaw0: float = 0.0,
        lat0: float = 47.397742,
        lon0: float = 8.545594,
        echo: bool = False,
    ) -> None:
        self.host = host
        self._udp_port = udp_port
        self.sysid = sysid
        self.heartbeat_s = 1.0 / heartbeat_hz
        self.physics_s = 1.0 / physics_hz
        self.max_speed = max_speed
        self.lat0, self.lon0 = lat0, lon0
        self.echo = echo
        self._lock = threading.RLock()
        self.mode = self.initial_mode()
        self.armed = False
        self.north = self.east = 0.0
        self.yaw = yaw0
        self.v = self.w = 0.0
        self._intervals = dict.fromkeys(
            (MSG_LOCAL_POSITION_NED, MSG_ATTITUDE, MSG_GLOBAL_POSITION_INT), 1.0 / telemetry_hz
        )
        self._next_send = dict.fromkeys(self._intervals, 0.0)
        self._setpoints: list[Setpoint] = []
        self._events: list[dict[str, Any]] = []
        self._oneoff: list[Any] = []
        self._peers: list[tuple[str, int]] = []
        self._mav: Any = None
        self._rx: Any = None
        self._dialect: Any = None
        super().__init__()
        self._t0 = time.monotonic()

    # ------------------------------------------------------------------ subclass hooks

    def initial_mode(self) -> int:
        raise NotImplementedError

    def guided(self, mode: int) -> bool:
        """Whether ``mode`` is the one an offboard computer drives in."""
        raise NotImplementedError

    def base_flags(self) -> int:
        return MAV_MODE_FLAG_CUSTOM_MODE_ENABLED

    def on_setpoint(self, m: Any, now: float) -> tuple[bool, str]:
        """Handle one setpoint (lock held): (accepted, why not)."""
        raise NotImplementedError

    def request_mode(self, mode: int, now: float) -> int:
        """A mode change requested over MAVLink (lock held): a MAV_RESULT."""
        self._set_mode(mode, "MAV_CMD_DO_SET_MODE")
        return MAV_RESULT_ACCEPTED

    def mode_of(self, m: Any) -> int:
        """The custom mode a DO_SET_MODE command asks for."""
        return int(m.param2)

    def request_arm(self, arm: bool, now: float) -> int:
        self._set_armed(arm, "MAV_CMD_COMPONENT_ARM_DISARM")
        return MAV_RESULT_ACCEPTED

    def request_message(self, msg_id: int) -> int:
        return MAV_RESULT_UNSUPPORTED

    def control(self, now: float) -> tuple[float, float]:
        """Target (speed, yaw rate) in the guided mode (lock held)."""
        raise NotImplementedError

    def supervise(self, now: float) -> None:
        """Time-based rules (timeouts, failsafes), lock held."""

    # ------------------------------------------------------------------ the pilot

    def pilot_mode(self, mode: int) -> None:
        """The pilot flips the mode switch (RC), e.g. to MANUAL."""
        with self._lock:
            self._set_mode(mode, "pilot")

    def pilot_disarm(self) -> None:
        with self._lock:
            self._set_armed(False, "pilot")

    def pilot_arm(self) -> None:
        with self._lock:
            self._set_armed(True, "pilot")

    # ------------------------------------------------------------------ observation

    @property
    def connection(self) -> str:
        """The pymavlink connection string a driver uses to reach this emulator."""
        return f"udpout:{self.host}:{self.port}"

    @property
    def setpoints(self) -> list[Setpoint]:
        with self._lock:
            return list(self._setpoints)

    @property
    def events(self) -> list[dict[str, Any]]:
        with self._lock:
            return list(self._events)

    def state(self) -> dict[str, float]:
        with self._lock:
            return {
                "north": self.north,
                "east": self.east,
                "yaw": self.yaw,
                "v": self.v,
                "w": self.w,
            }

    # ------------------------------------------------------------------ internals

    def _event(self, msg: str, **fields: Any) -> None:
        e = {"t": round(time.monotonic() - self._t0, 4), "msg": msg, **fields}
        self._events.append(e)
        if self.echo:
            sys.stdout.write(json.dumps(e) + "\n")
            sys.stdout.flush()

    def _set_mode(self, mode: int, how: str) -> None:
        if mode != self.mode:
            self.mode = mode
            self._event("mode", custom_mode=mode, how=how)
            self.on_mode_change()

    def on_mode_change(self) -> None:
        """The mode just changed (lock held)."""

    def _set_armed(self, armed: bool, how: str) -> None:
        if armed != self.armed:
            self.armed = armed
            self._event("arm", armed=armed, how=how)

    def _open(self) -> None:
        from pymavlink.dialects.v20 import ardupilotmega  # type: ignore[import-untyped, unused-ignore]

        self._dialect = ardupilotmega
        self._mav = ardupilotmega.MAVLink(None, srcSystem=self.sysid, srcComponent=1)
        self._rx = self._parser()
        self._open_udp(self.host, self._udp_port)
        self._t0 = time.monotonic()

    def _close(self) -> None:
        self._close_udp()

    def _parser(self) -> Any:
        p = self._dialect.MAVLink(None, srcSystem=self.sysid)
        p.robust_parsing = True
        return p

    def _send(self, msg: Any) -> None:
        if self._sock is None:
            return
        data = msg.pack(self._mav)
        self._mav.seq = (self._mav.seq + 1) % 256
        for peer in list(self._peers):
            with contextlib.suppress(OSError):
                self._sock.sendto(data, peer)

    def _boot_ms(self) -> int:
        return int((time.monotonic() - self._t0) * 1000) & 0xFFFFFFFF

    def _serve(self) -> None:
        assert self._sock is not None
        now = time.monotonic()
        next_hb = next_step = now
        last = now
        while not self._stop.is_set():
            timeout = max(0.0, min(next_hb, next_step) - time.monotonic())
            fds: list[socket.socket | int] = [self._sock, self._wake_r]
            try:
                ready, _, _ = select.select(fds, [], [], timeout)
            except (OSError, ValueError):
                return
            if self._sock in ready:
                try:
                    data, peer = self._sock.recvfrom(65536)
                except OSError:
                    continue
                if peer not in self._peers:
                    self._peers.append(peer)
                    next_hb = 0.0  # greet a new peer at once
                self._receive(data)
            now = time.monotonic()
            with self._lock:
                oneoff, self._oneoff = self._oneoff, []
            for msg in oneoff:
                self._send(msg)
            if now >= next_step:
                next_step = max(next_step + self.physics_s, now)
                self._step(now, now - last)
                last = now
                self._telemetry(now)
            if now >= next_hb:
                next_hb = now + self.heartbeat_s
                self._heartbeat()

    def _heartbeat(self) -> None:
        with self._lock:
            base = self.base_flags() | (MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
            mode, status = self.mode, MAV_STATE_ACTIVE if self.armed else MAV_STATE_STANDBY
        self._send(
            self._mav.heartbeat_encode(MAV_TYPE_GROUND_ROVER, self.autopilot, base, mode, status)
        )

    def _telemetry(self, now: float) -> None:
        t = self._boot_ms()
        with self._lock:
            north, east, yaw, v, w = self.north, self.east, self.yaw, self.v, self.w
            due = [m for m, i in self._intervals.items() if i > 0 and now >= self._next_send[m]]
            for m in due:
                self._next_send[m] = now + self._intervals[m]
        vn, ve = v * math.cos(yaw), v * math.sin(yaw)
        for msg_id in due:
            if msg_id == MSG_LOCAL_POSITION_NED:
                self._send(self._mav.local_position_ned_encode(t, north, east, 0.0, vn, ve, 0.0))
            elif msg_id == MSG_ATTITUDE:
                self._send(self._mav.attitude_encode(t, 0.0, 0.0, yaw, 0.0, 0.0, w))
            elif msg_id == MSG_GLOBAL_POSITION_INT:
                lat = self.lat0 + math.degrees(north / EARTH_RADIUS_M)
                lon = self.lon0 + math.degrees(
                    east / (EARTH_RADIUS_M * math.cos(math.radians(self.lat0)))
                )
                hdg = round(math.degrees(yaw) * 100) % 36000
                self._send(
                    self._mav.global_position_int_encode(
                        t,
                        round(lat * 1e7),
                        round(lon * 1e7),
                        0,
                        0,
                        round(vn * 100),
                        round(ve * 100),
                        0,
                        hdg,
                    )
                )

    def _step(self, now: float, dt: float) -> None:
        with self._lock:
            self.supervise(now)
            if self.armed and self.guided(self.mode):
                self.v, self.w = self.control(now)
            else:
                self.v = self.w = 0.0
            self.yaw = wrap(self.yaw + self.w * dt)
            self.north += self.v * math.cos(self.yaw) * dt
            self.east += self.v * math.sin(self.yaw) * dt

    def _receive(self, data: bytes) -> None:
        try:
            msgs = self._rx.parse_buffer(data) or []
        except Exception:
            msgs = []
            self._rx = self._parser()
        for m in msgs:
            if m.get_type() != "BAD_DATA":
                self._handle(m)

    def _for_me(self, m: Any) -> bool:
        return int(m.target_system) in (0, self.sysid)

    def _handle(self, m: Any) -> None:
        mtype = m.get_type()
        now = time.monotonic()
        if mtype == "SET_POSITION_TARGET_LOCAL_NED":
            if not self._for_me(m):
                return
            with self._lock:
                accepted, why = self.on_setpoint(m, now)
                self._setpoints.append(
                    Setpoint(
                        t=now - self._t0,
                        src=m.get_srcSystem(),
                        frame=int(m.coordinate_frame),
                        type_mask=int(m.type_mask),
                        vx=float(m.vx),
                        vy=float(m.vy),
                        vz=float(m.vz),
                        yaw=float(m.yaw),
                        yaw_rate=float(m.yaw_rate),
                        mode=self.mode,
                        armed=self.armed,
                        accepted=accepted,
                        why=why,
                    )
                )
                if self.echo:
                    self._event("setpoint", vx=m.vx, vy=m.vy, yaw_rate=m.yaw_rate, why=why)
        elif mtype == "COMMAND_LONG":
            if not self._for_me(m):
                return
            cmd = int(m.command)
            with self._lock:
                self._event("command", command=cmd, src=m.get_srcSystem(), p1=m.param1, p2=m.param2)
                if cmd == MAV_CMD_DO_SET_MODE:
                    result = self.request_mode(self.mode_of(m), now)
                elif cmd == MAV_CMD_COMPONENT_ARM_DISARM:
                    result = self.request_arm(m.param1 >= 0.5, now)
                elif cmd == MAV_CMD_SET_MESSAGE_INTERVAL:
                    result = self._interval(int(m.param1), float(m.param2))
                elif cmd == MAV_CMD_REQUEST_MESSAGE:
                    result = self.request_message(int(m.param1))
                else:
                    result = MAV_RESULT_UNSUPPORTED
            self._send(self._mav.command_ack_encode(cmd, result))
        elif mtype == "SET_MODE" and int(m.target_system) == self.sysid:
            with self._lock:
                self._set_mode(int(m.custom_mode), "SET_MODE")

    def _interval(self, msg_id: int, interval_us: float) -> int:
        if msg_id not in self._intervals:
            return MAV_RESULT_DENIED
        if interval_us < 0:
            self._intervals[msg_id] = 0.0
        elif interval_us > 0:
            self._intervals[msg_id] = interval_us / 1e6
        return MAV_RESULT_ACCEPTED


# =========================================================================== ArduPilot Rover


ARDU_MANUAL, ARDU_HOLD, ARDU_AUTO, ARDU_GUIDED = 0, 4, 10, 15
# Rover/defines.h
ROVER_POS_IGNORE = (1 << 0) | (1 << 1)
ROVER_VEL_IGNORE = (1 << 3) | (1 << 4)
ROVER_ACC_IGNORE = (1 << 6) | (1 << 7)
ROVER_YAW_IGNORE = 1 << 10
ROVER_YAW_RATE_IGNORE = 1 << 11
GUIDED_TIMEOUT_S = 3.0
HEADING_GAIN = 2.0
MAX_TURN_RATE = 1.5


class ArduRoverEmulator(RoverAutopilot):
    """ArduPilot Rover (see the module doc). ``origin`` (lat, lon) is the EKF origin; None:
    not set yet (setpoints are then dropped, as ArduPilot drops them)."""

    autopilot = MAV_AUTOPILOT_ARDUPILOTMEGA

    def __init__(self, *, origin: bool = True, **kw: Any) -> None:
        super().__init__(**kw)
        self.origin: tuple[float, float] | None = (self.lat0, self.lon0) if origin else None
        self._speed = 0.0
        self._turn_rate: float | None = 0.0
        self._heading: float | None = None
        self._last_target = -math.inf

    def initial_mode(self) -> int:
        return ARDU_HOLD

    def guided(self, mode: int) -> bool:
        return mode == ARDU_GUIDED

    def base_flags(self) -> int:
        guided = MAV_MODE_FLAG_GUIDED_ENABLED if self.mode == ARDU_GUIDED else 0
        return MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | guided

    def set_origin(self, lat: float | None = None, lon: float | None = None) -> None:
        """The EKF gets its origin (a GPS fix, SET_GPS_GLOBAL_ORIGIN); announced at once."""
        with self._lock:
            self.origin = (self.lat0 if lat is None else lat, self.lon0 if lon is None else lon)
            self._oneoff.append(self._origin_msg())
            self._event("origin", lat=self.origin[0], lon=self.origin[1])

    def _origin_msg(self) -> Any:
        assert self.origin is not None
        lat, lon = self.origin
        return self._mav.gps_global_origin_encode(round(lat * 1e7), round(lon * 1e7), 0, 0)

    def request_message(self, msg_id: int) -> int:
        if msg_id != MSG_GPS_GLOBAL_ORIGIN:
            return MAV_RESULT_UNSUPPORTED
        if self.origin is not None:  # without an origin ArduPilot sends nothing
            self._oneoff.append(self._origin_msg())
        return MAV_RESULT_ACCEPTED

    def on_mode_change(self) -> None:
        # ModeGuided::_enter: start stopped, wait for a new target
        self._speed, self._turn_rate, self._heading = 0.0, 0.0, None
        self._last_target = -math.inf

    def on_setpoint(self, m: Any, now: float) -> tuple[bool, str]:
        if not self.guided(self.mode):
            return False, "not in GUIDED"
        if self.origin is None:
            return False, "no EKF origin"
        frame = int(m.coordinate_frame)
        if frame not in (
            MAV_FRAME_LOCAL_NED,
            MAV_FRAME_LOCAL_OFFSET_NED,
            MAV_FRAME_BODY_NED,
            MAV_FRAME_BODY_OFFSET_NED,
        ):
            return False, f"frame {frame} not supported"
        mask = int(m.type_mask)
        pos_ignore = bool(mask & ROVER_POS_IGNORE)
        vel_ignore = bool(mask & ROVER_VEL_IGNORE)
        acc_ignore = bool(mask & ROVER_ACC_IGNORE)
        yaw_ignore = bool(mask & ROVER_YAW_IGNORE)
        yaw_rate_ignore = bool(mask & ROVER_YAW_RATE_IGNORE)
        values = (m.vx, m.vy, m.yaw, m.yaw_rate)
        if not all(math.isfinite(x) for x in values):
            return False, "non-finite"
        body = frame in (MAV_FRAME_BODY_NED, MAV_FRAME_BODY_OFFSET_NED)
        speed = 0.0
        target_yaw = 0.0
        if not vel_ignore:
            speed = min(math.hypot(m.vx, m.vy), self.max_speed)
            target_yaw = math.atan2(m.vy, m.vx) + (self.yaw if body else 0.0)
        if not yaw_ignore:
            target_yaw = m.yaw + (self.yaw if body else 0.0)
        speed_dir = (
            -1.0
            if (not vel_ignore and (not yaw_ignore or not yaw_rate_ignore) and m.vx < 0)
            else 1.0
        )
        if not acc_ignore:
            self._event(
                "statustext", text="Ignoring SET_POSITION_TARGET_LOCAL_NED; set ACC_IGNORE in mask"
            )
            return False, "acceleration not ignored"
        if not pos_ignore:
            return False, "position targets not emulated"
        if not vel_ignore and yaw_ignore and not yaw_rate_ignore:
            self._speed, self._turn_rate, self._heading = speed_dir * speed, float(m.yaw_rate), None
        elif not vel_ignore:  # velocity alone, or velocity and heading
            self._speed, self._turn_rate, self._heading = speed_dir * speed, None, wrap(target_yaw)
        elif yaw_ignore and not yaw_rate_ignore:
            self._speed, self._turn_rate, self._heading = 0.0, float(m.yaw_rate), None
        elif not yaw_ignore:
            self._speed, self._turn_rate, self._heading = 0.0, None, wrap(target_yaw)
        else:
            return False, "nothing to do in the type mask"
        self._last_target = now
        return True, ""

    def supervise(self, now: float) -> None:
        if self.guided(self.mode) and now - self._last_target > GUIDED_TIMEOUT_S:
            if self._speed or self._turn_rate:
                self._event("timeout", after_s=GUIDED_TIMEOUT_S)
            self._speed, self._turn_rate, self._heading = 0.0, 0.0, None

    def control(self, now: float) -> tuple[float, float]:
        if self._heading is not None:
            w = max(
                -MAX_TURN_RATE, min(MAX_TURN_RATE, HEADING_GAIN * wrap(self._heading - self.yaw))
            )
            return self._speed, w
        return self._speed, float(self._turn_rate or 0.0)


# =========================================================================== PX4


PX4_MANUAL, PX4_POSCTL, PX4_AUTO, PX4_OFFBOARD = 1, 3, 4, 6
PX4_AUTO_LOITER = 3
SIGNAL_MIN_HZ = 2.0
COM_OF_LOSS_T = 1.0


def px4_mode(main: int, sub: int = 0) -> int:
    """PX4's custom_mode: main mode in bits 16-23, sub mode in bits 24-31."""
    return (main << 16) | (sub << 24)


def px4_main(custom_mode: int) -> int:
    return (int(custom_mode) >> 16) & 0xFF


PX4_HOLD = px4_mode(PX4_AUTO, PX4_AUTO_LOITER)


class Px4RoverEmulator(RoverAutopilot):
    """A PX4 differential rover (see the module doc)."""

    autopilot = MAV_AUTOPILOT_PX4

    def __init__(self, **kw: Any) -> None:
        super().__init__(**kw)
        self._stream_start: float | None = None
        self._last_signal = -math.inf
        self._velocity: tuple[float, float] = (0.0, 0.0)  # NED

    def initial_mode(self) -> int:
        return px4_mode(PX4_MANUAL)

    def guided(self, mode: int) -> bool:
        return px4_main(mode) == PX4_OFFBOARD

    def mode_of(self, m: Any) -> int:
        # MAV_CMD_DO_SET_MODE: param1 base mode (custom enabled), param2 main, param3 sub
        return px4_mode(int(m.param2), int(m.param3))

    def signal_ok(self, now: float) -> bool:
        """The offboard signal is there: a setpoint within 1 / 2 Hz, for more than a second."""
        return (
            self._stream_start is not None
            and now - self._last_signal <= 1.0 / SIGNAL_MIN_HZ
            and now - self._stream_start > 1.0
        )

    def request_mode(self, mode: int, now: float) -> int:
        if px4_main(mode) == PX4_OFFBOARD and not self.signal_ok(now):
            self._event("mode_refused", custom_mode=mode, why="no offboard signal")
            return MAV_RESULT_TEMPORARILY_REJECTED
        self._set_mode(mode, "MAV_CMD_DO_SET_MODE")
        return MAV_RESULT_ACCEPTED

    def request_arm(self, arm: bool, now: float) -> int:
        if arm and self.guided(self.mode) and not self.signal_ok(now):
            return MAV_RESULT_DENIED
        self._set_armed(arm, "MAV_CMD_COMPONENT_ARM_DISARM")
        return MAV_RESULT_ACCEPTED

    def on_setpoint(self, m: Any, now: float) -> tuple[bool, str]:
        frame = int(m.coordinate_frame)
        if frame not in (MAV_FRAME_LOCAL_NED, MAV_FRAME_BODY_NED):
            return False, f"frame {frame} not supported"
        mask = int(m.type_mask)
        if mask & 0b111 != 0b111:
            return False, "position setpoints not emulated"
        if mask & 0b111000:
            return False, "a velocity setpoint uses vx, vy and vz"
        if not all(math.isfinite(x) for x in (m.vx, m.vy, m.vz)):
            return False, "non-finite"
        # a supported setpoint: the offboard signal (proof of life)
        if self._stream_start is None or now - self._last_signal > 1.0 / SIGNAL_MIN_HZ:
            self._stream_start = now
        self._last_signal = now
        vx, vy = float(m.vx), float(m.vy)
        if frame == MAV_FRAME_BODY_NED:  # rotated from body to local by the heading
            c, s = math.cos(self.yaw), math.sin(self.yaw)
            vx, vy = c * vx - s * vy, s * vx + c * vy
        self._velocity = (vx, vy)
        if not self.guided(self.mode):
            return True, "not in OFFBOARD (counts as the offboard signal)"
        return True, ""

    def supervise(self, now: float) -> None:
        if self.guided(self.mode) and now - self._last_signal > 1.0 / SIGNAL_MIN_HZ + COM_OF_LOSS_T:
            self._event("offboard_lost")
            self._set_mode(PX4_HOLD, "failsafe")
            self._velocity = (0.0, 0.0)

    def control(self, now: float) -> tuple[float, float]:
        vx, vy = self._velocity
        speed = min(math.hypot(vx, vy), self.max_speed)
        if speed < 1e-6:
            return 0.0, 0.0
        err = wrap(math.atan2(vy, vx) - self.yaw)
        w = max(-MAX_TURN_RATE, min(MAX_TURN_RATE, HEADING_GAIN * err))
        return (speed if abs(err) < math.pi / 2 else 0.0), w


# =========================================================================== standalone


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bridges.emulators.autopilot", description=__doc__)
    ap.add_argument("--autopilot", choices=("ardupilot", "px4"), default="ardupilot")
    ap.add_argument("--udp-port", type=int, default=14550)
    ap.add_argument("--no-origin", action="store_true", help="ArduPilot: no EKF origin")
    ap.add_argument("--heartbeat-hz", type=float, default=1.0)
    args = ap.parse_args(argv)
    kw: dict[str, Any] = {
        "udp_port": args.udp_port,
        "heartbeat_hz": args.heartbeat_hz,
        "echo": True,
    }
    emu: RoverAutopilot = (
        ArduRoverEmulator(origin=not args.no_origin, **kw)
        if args.autopilot == "ardupilot"
        else Px4RoverEmulator(**kw)
    )
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    signal.signal(signal.SIGINT, lambda *_: done.set())
    with emu:
        emu._event("start", autopilot=args.autopilot, port=emu.port)
        done.wait()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
