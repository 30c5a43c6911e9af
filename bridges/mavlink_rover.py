"""A small MAVLink "rover" (ArduPilot Rover-like) with a kinematic model, for closed-loop tests.

Run::

    python -m bridges.mavlink_rover --listen udpin:127.0.0.1:14550 --log rover.jsonl

``--listen`` is any pymavlink connection string (``udpin:``, ``udpout:``,
``tcpin:``, ...). The rover:

- sends HEARTBEAT at 1 Hz as MAV_TYPE_GROUND_ROVER / MAV_AUTOPILOT_ARDUPILOTMEGA
  (custom mode: HOLD 4 at start, GUIDED 15 once set; armed flag in base_mode);
- accepts mode changes (``MAV_CMD_DO_SET_MODE`` and ``SET_MODE``), arming and
  disarming (``MAV_CMD_COMPONENT_ARM_DISARM``), ``MAV_CMD_SET_MESSAGE_INTERVAL``
  (honoured per message), acknowledging each COMMAND_LONG;
- decodes SET_POSITION_TARGET_LOCAL_NED and accepts it only in GUIDED, with
  frame MAV_FRAME_BODY_NED (8) and type mask 1511 (velocity + yaw rate); the
  target speed is ``sign(vx) * hypot(vx, vy)`` and the turn rate ``yaw_rate``
  (NED: positive is clockwise), as ArduPilot Rover does;
- moves only while armed; stops (speed and turn rate 0) ``--timeout`` s
  (3 s) after the last accepted setpoint;
- integrates ``yaw += yaw_rate dt; north += v cos(yaw) dt; east += v sin(yaw) dt``
  at ``--physics-hz`` and streams LOCAL_POSITION_NED, ATTITUDE and
  GLOBAL_POSITION_INT at ``--rate`` Hz (10);
- logs one JSON object per line (to ``--log`` or stdout): every decoded
  setpoint (``"msg": "setpoint"`` with frame, type_mask, vx, vy, vz, yaw_rate,
  accepted, why), mode/arm/command events, the timeout stop, and a state
  line per second.

SIGTERM or SIGINT ends it cleanly.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
import time
from typing import IO, Any

MAV_FRAME_BODY_NED = 8
TYPE_MASK_VELOCITY_YAW_RATE = 1511
MODE_HOLD = 4
MODE_GUIDED = 15
MAV_TYPE_GROUND_ROVER = 10
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_MODE_FLAG_GUIDED_ENABLED = 8
MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_STATE_STANDBY = 3
MAV_STATE_ACTIVE = 4
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_RESULT_ACCEPTED = 0
MAV_RESULT_DENIED = 2
MAV_RESULT_UNSUPPORTED = 3
MSG_ATTITUDE = 30
MSG_LOCAL_POSITION_NED = 32
MSG_GLOBAL_POSITION_INT = 33
EARTH_RADIUS_M = 6_378_137.0


class Rover:
    """The vehicle: mode, arming, the last setpoint, and a kinematic unicycle in NED."""

    def __init__(
        self,
        conn: Any,
        out: IO[str],
        *,
        sysid: int,
        rate_hz: float,
        timeout_s: float,
        max_speed: float,
        lat0: float,
        lon0: float,
        yaw0: float,
    ) -> None:
        self.conn = conn
        self.out = out
        self.sysid = sysid
        self.timeout_s = timeout_s
        self.max_speed = max_speed
        self.lat0, self.lon0 = lat0, lon0
        self.t0 = time.monotonic()
        self.mode = MODE_HOLD
        self.armed = False
        self.north = 0.0
        self.east = 0.0
        self.yaw = yaw0
        self.v = 0.0
        self.w = 0.0
        self.target_v = 0.0
        self.target_w = 0.0
        self.last_setpoint: float | None = None
        self.timed_out = True
        self.intervals = {
            MSG_LOCAL_POSITION_NED: 1.0 / rate_hz,
            MSG_ATTITUDE: 1.0 / rate_hz,
            MSG_GLOBAL_POSITION_INT: 1.0 / rate_hz,
        }
        self.next_send = dict.fromkeys(self.intervals, 0.0)
        self.setpoints = 0
        self.accepted = 0

    # ------------------------------------------------------------------ output

    def elapsed(self) -> float:
        return time.monotonic() - self.t0

    def boot_ms(self) -> int:
        return int(self.elapsed() * 1000) & 0xFFFFFFFF

    def log(self, msg: str, **fields: Any) -> None:
        self.out.write(json.dumps({"t": round(self.elapsed(), 4), "msg": msg, **fields}) + "\n")
        self.out.flush()

    def heartbeat(self) -> None:
        base = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.mode == MODE_GUIDED:
            base |= MAV_MODE_FLAG_GUIDED_ENABLED
        if self.armed:
            base |= MAV_MODE_FLAG_SAFETY_ARMED
        status = MAV_STATE_ACTIVE if self.armed else MAV_STATE_STANDBY
        self.conn.mav.heartbeat_send(
            MAV_TYPE_GROUND_ROVER, MAV_AUTOPILOT_ARDUPILOTMEGA, base, self.mode, status
        )

    def telemetry(self, now: float) -> None:
        t = self.boot_ms()
        vn = self.v * math.cos(self.yaw)
        ve = self.v * math.sin(self.yaw)
        for msg_id, interval in self.intervals.items():
            if interval <= 0 or now < self.next_send[msg_id]:
                continue
            self.next_send[msg_id] = now + interval
            if msg_id == MSG_LOCAL_POSITION_NED:
                self.conn.mav.local_position_ned_send(t, self.north, self.east, 0.0, vn, ve, 0.0)
            elif msg_id == MSG_ATTITUDE:
                self.conn.mav.attitude_send(t, 0.0, 0.0, self.yaw, 0.0, 0.0, self.w)
            elif msg_id == MSG_GLOBAL_POSITION_INT:
                lat = self.lat0 + math.degrees(self.north / EARTH_RADIUS_M)
                lon = self.lon0 + math.degrees(
                    self.east / (EARTH_RADIUS_M * math.cos(math.radians(self.lat0)))
                )
                hdg = round(math.degrees(self.yaw) * 100) % 36000
                self.conn.mav.global_position_int_send(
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

    # ------------------------------------------------------------------ input

    def handle(self, m: Any) -> None:
        mtype = m.get_type()
        if mtype == "SET_POSITION_TARGET_LOCAL_NED":
            self.on_setpoint(m)
        elif mtype == "COMMAND_LONG":
            self.on_command(m)
        elif mtype == "SET_MODE" and m.target_system == self.sysid:
            self.set_mode(int(m.custom_mode), "SET_MODE")

    def for_me(self, m: Any) -> bool:
        return int(m.target_system) in (0, self.sysid)

    def set_mode(self, mode: int, how: str) -> None:
        if mode != self.mode:
            self.mode = mode
            self.log("mode", custom_mode=mode, how=how)
            if mode != MODE_GUIDED:
                self.target_v = self.target_w = 0.0

    def on_command(self, m: Any) -> None:
        if not self.for_me(m):
            return
        cmd = int(m.command)
        result = MAV_RESULT_ACCEPTED
        if cmd == MAV_CMD_DO_SET_MODE:
            self.set_mode(int(m.param2), "MAV_CMD_DO_SET_MODE")
        elif cmd == MAV_CMD_COMPONENT_ARM_DISARM:
            armed = m.param1 >= 0.5
            if armed != self.armed:
                self.armed = armed
                self.log("arm", armed=armed, src=m.get_srcSystem())
        elif cmd == MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id, interval_us = int(m.param1), float(m.param2)
            if msg_id in self.intervals:
                # -1 disables, 0 means the default rate (kept), > 0 is the interval
                if interval_us < 0:
                    self.intervals[msg_id] = 0.0
                elif interval_us > 0:
                    self.intervals[msg_id] = interval_us / 1e6
                self.log("interval", msg_id=msg_id, interval_s=self.intervals[msg_id])
            else:
                result = MAV_RESULT_DENIED
        else:
            result = MAV_RESULT_UNSUPPORTED
        self.conn.mav.command_ack_send(cmd, result)

    def on_setpoint(self, m: Any) -> None:
        if not self.for_me(m):
            return
        self.setpoints += 1
        why = ""
        if self.mode != MODE_GUIDED:
            why = "not in GUIDED"
        elif int(m.coordinate_frame) != MAV_FRAME_BODY_NED:
            why = f"frame {m.coordinate_frame} (want {MAV_FRAME_BODY_NED})"
        elif int(m.type_mask) != TYPE_MASK_VELOCITY_YAW_RATE:
            why = f"type_mask {m.type_mask} (want {TYPE_MASK_VELOCITY_YAW_RATE})"
        elif not all(math.isfinite(x) for x in (m.vx, m.vy, m.yaw_rate)):
            why = "non-finite"
        accepted = not why
        self.log(
            "setpoint",
            src=m.get_srcSystem(),
            frame=int(m.coordinate_frame),
            type_mask=int(m.type_mask),
            vx=m.vx,
            vy=m.vy,
            vz=m.vz,
            yaw_rate=m.yaw_rate,
            accepted=accepted,
            why=why,
        )
        if not accepted:
            return
        self.accepted += 1
        speed = min(math.hypot(m.vx, m.vy), self.max_speed)
        self.target_v = -speed if m.vx < 0 else speed
        self.target_w = float(m.yaw_rate)
        self.last_setpoint = time.monotonic()
        self.timed_out = False

    # ------------------------------------------------------------------ model

    def step(self, now: float, dt: float) -> None:
        if (
            not self.timed_out
            and self.last_setpoint is not None
            and now - self.last_setpoint > self.timeout_s
        ):
            self.timed_out = True
            self.target_v = self.target_w = 0.0
            self.log("timeout", after_s=self.timeout_s)
        if self.armed and self.mode == MODE_GUIDED:
            self.v, self.w = self.target_v, self.target_w
        else:
            self.v = self.w = 0.0
        self.yaw = math.atan2(math.sin(self.yaw + self.w * dt), math.cos(self.yaw + self.w * dt))
        self.north += self.v * math.cos(self.yaw) * dt
        self.east += self.v * math.sin(self.yaw) * dt

    def state_line(self) -> None:
        self.log(
            "state",
            north=round(self.north, 4),
            east=round(self.east, 4),
            yaw=round(self.yaw, 4),
            v=self.v,
            w=self.w,
            mode=self.mode,
            armed=self.armed,
            setpoints=self.setpoints,
            accepted=self.accepted,
        )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bridges.mavlink_rover", description=__doc__)
    ap.add_argument("--listen", default="udpin:127.0.0.1:14550", help="pymavlink connection")
    ap.add_argument("--log", default="-", help="JSON-lines log file ('-' = stdout)")
    ap.add_argument("--sysid", type=int, default=1)
    ap.add_argument("--compid", type=int, default=1)
    ap.add_argument("--rate", type=float, default=10.0, help="telemetry rate (Hz)")
    ap.add_argument("--physics-hz", type=float, default=50.0)
    ap.add_argument("--timeout", type=float, default=3.0, help="stop after s without setpoint")
    ap.add_argument("--max-speed", type=float, default=5.0, help="speed clamp (m/s)")
    ap.add_argument("--lat", type=float, default=47.397742)
    ap.add_argument("--lon", type=float, default=8.545594)
    ap.add_argument("--yaw", type=float, default=0.0, help="initial yaw, deg (NED, from north)")
    args = ap.parse_args(argv)

    os.environ["MAVLINK20"] = "1"
    from pymavlink import mavutil  # type: ignore[import-untyped]

    out: IO[str] = sys.stdout if args.log == "-" else open(args.log, "a", encoding="utf-8")  # noqa: SIM115  open for the whole run, closed at the end of main (unless stdout)
    conn = mavutil.mavlink_connection(
        args.listen,
        source_system=args.sysid,
        source_component=args.compid,
        dialect="ardupilotmega",
    )
    rover = Rover(
        conn,
        out,
        sysid=args.sysid,
        rate_hz=args.rate,
        timeout_s=args.timeout,
        max_speed=args.max_speed,
        lat0=args.lat,
        lon0=args.lon,
        yaw0=math.radians(args.yaw),
    )
    running = True

    def stop(_sig: int, _frame: Any) -> None:
        nonlocal running
        running = False

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    rover.log("start", listen=args.listen, sysid=args.sysid)
    period = 1.0 / args.physics_hz
    last = time.monotonic()
    next_tick = last
    next_hb = last
    next_state = last
    while running:
        now = time.monotonic()
        wait = max(0.0, next_tick - now)
        m = conn.recv_match(blocking=True, timeout=wait) if wait > 0 else None
        while m is not None:
            if m.get_type() != "BAD_DATA":
                rover.handle(m)
            m = conn.recv_match(blocking=False)
        now = time.monotonic()
        if now < next_tick:
            continue
        next_tick = max(next_tick + period, now)
        rover.step(now, now - last)
        last = now
        if now >= next_hb:
            next_hb = now + 1.0
            rover.heartbeat()
        rover.telemetry(now)
        if now >= next_state:
            next_state = now + 1.0
            rover.state_line()
    rover.log("exit")
    conn.close()
    if out is not sys.stdout:
        out.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
