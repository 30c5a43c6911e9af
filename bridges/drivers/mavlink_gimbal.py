"""The MAVLink gimbal driver: a gimbal-manager client (MAVLink Gimbal Protocol v2), over UDP.

Roles. A gimbal *device* (the stabiliser) is driven by one gimbal *manager*
(the autopilot, or the gimbal itself); this driver is a manager *client*
with its own MAVLink ids (``source_system`` 255, ``source_component`` 191 =
``MAV_COMP_ID_ONBOARD_COMPUTER``). Messages (pymavlink's ``common`` dialect,
MAVLink 2, field order checked against pymavlink 2.4.50):

- out, at 1 Hz: ``HEARTBEAT`` (MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID);
- at open: ``COMMAND_LONG MAV_CMD_REQUEST_MESSAGE`` (512, param1 = 280
  ``GIMBAL_MANAGER_INFORMATION``: its pitch/yaw limits are read into
  :meth:`~MavlinkGimbalDriver.info` when answered), then
  ``MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE`` (1001: param1/param2 = primary
  control sysid/compid, -2 "myself"; param3/param4 = secondary, -1
  unchanged; param7 = ``gimbal_device_id``) until ``COMMAND_ACK``;
- every cycle at ``rate_hz`` (10): ``GIMBAL_MANAGER_SET_PITCHYAW`` (287:
  target system/component, flags ``GIMBAL_MANAGER_FLAGS_YAW_IN_VEHICLE_FRAME``
  (32), gimbal_device_id, pitch, yaw in **radians**, pitch_rate = yaw_rate =
  NaN "ignore") with the newest target, once :meth:`send` gave one;
- in: ``GIMBAL_DEVICE_ATTITUDE_STATUS`` (285: quaternion w, x, y, z in the
  vehicle frame when flag YAW_IN_VEHICLE_FRAME (32) is set; in the earth
  frame with YAW_IN_EARTH_FRAME (64), turned back with ``delta_yaw``; legacy
  devices: earth frame iff YAW_LOCK (16)), ``GIMBAL_MANAGER_STATUS`` (281:
  who holds primary control), ``COMMAND_ACK``, ``HEARTBEAT``;
- at close: ``DO_GIMBAL_MANAGER_CONFIGURE`` with -3 ("release if I am in
  control"), after one ``SET_PITCHYAW`` with flag NEUTRAL (2) when
  ``on_close="neutral"``; nothing when the bridge handed over to a
  replacement (it holds control with the same ids).

Signs. MAVLink pitch is positive UP and yaw positive RIGHT (clockwise seen
from above, FRD); damn's tilt is positive DOWN and pan positive LEFT, so::

    pitch = -tilt, yaw = -pan                       (setpoint)
    pan = -yaw, tilt = -pitch, pan_rate = -w_z, tilt_rate = -w_y   (state)

with (ZYX Euler angles of the attitude quaternion)
``pitch = asin(2 (w y - z x))`` and ``yaw = atan2(2 (w z + x y), 1 - 2 (y^2 + z^2))``.

Link: ``udp:HOST:PORT`` (datagrams to that peer, from ``local_port``, 0 any:
the autopilot, mavlink-router or MAVProxy answers to where we send from).
Start-up: no manager heartbeat within ``timeout_s`` -> ``ConnectionError``;
a configure command that is refused, or not acknowledged, also raises when
``require_control`` (the default: streaming setpoints nobody follows is
worse than failing). The manager is the component named by
``target_system``/``target_component``, else the first heartbeat of an
autopilot (autopilot field not MAV_AUTOPILOT_INVALID).

Faults: bad datagrams (pymavlink reports bad data / CRC) and attitudes that
are not a finite unit quaternion are counted in ``malformed`` and never
published; refused commands in ``errors``; ``fault_after_s`` without a valid
attitude counts a timeout and reads "no valid attitude for 1.2 s" (the last
measured angles, or 0, 0 before any, are republished with it); a device
failure flag or another client holding primary control are reported too.
Everything runs in one asyncio task (pymavlink only encodes and parses here;
no blocking I/O).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from typing import Any, Literal

from bridges.drivers.head_base import HeadDriverBase
from bridges.drivers.links import DatagramLink, Link, open_datagram, parse_link
from damn.messages import PanTiltCommand

log = logging.getLogger("damn.bridge.mavlink_gimbal")

MAV_TYPE_GCS = 6
MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_AUTOPILOT_INVALID = 8
MAV_STATE_ACTIVE = 4
MAV_COMP_ID_ONBOARD_COMPUTER = 191
MAV_CMD_REQUEST_MESSAGE = 512
MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE = 1001
MSG_GIMBAL_MANAGER_INFORMATION = 280
MAV_RESULT_ACCEPTED = 0
MAV_RESULT_IN_PROGRESS = 5
RESULTS = {
    1: "temporarily rejected",
    2: "denied",
    3: "unsupported",
    4: "failed",
}
CONTROL_SELF = -2.0
CONTROL_RELEASE = -3.0
CONTROL_UNCHANGED = -1.0

FLAG_NEUTRAL = 2
FLAG_YAW_LOCK = 16
FLAG_YAW_IN_VEHICLE_FRAME = 32
FLAG_YAW_IN_EARTH_FRAME = 64
FAILURES = {
    8: "encoder",
    16: "power",
    32: "motor",
    64: "software",
    128: "comms",
    256: "calibrating",
    512: "no manager",
}
"""GIMBAL_DEVICE_ERROR_FLAGS that are faults (the AT_*_LIMIT bits 1, 2, 4 are not)."""

COMMAND_RETRY_S = 0.25
INFO_WAIT_S = 0.3


# --------------------------------------------------------------------------- codec


def setpoint(pan: float, tilt: float) -> tuple[float, float]:
    """``(pitch, yaw)`` (rad, MAVLink: up, right) for a damn ``(pan, tilt)`` (left, down)."""
    return -tilt + 0.0, -pan + 0.0


def encode_pitchyaw(
    mav: Any,
    target: tuple[int, int],
    pitch: float,
    yaw: float,
    *,
    flags: int = FLAG_YAW_IN_VEHICLE_FRAME,
    gimbal_device_id: int = 0,
) -> bytes:
    """One GIMBAL_MANAGER_SET_PITCHYAW frame (MAVLink 2, from ``mav``'s ids and
    sequence, which it advances): ``(pitch, yaw)`` rad, MAVLink signs, NaN rates."""
    msg = mav.gimbal_manager_set_pitchyaw_encode(
        *target, flags, gimbal_device_id, pitch, yaw, math.nan, math.nan
    )
    data = bytes(msg.pack(mav))
    mav.seq = (mav.seq + 1) % 256
    return data


def quaternion_to_pitch_yaw(q: tuple[float, float, float, float]) -> tuple[float, float]:
    """``(pitch, yaw)`` (rad, ZYX Euler) of a unit quaternion ``(w, x, y, z)``."""
    w, x, y, z = q
    s = max(-1.0, min(1.0, 2.0 * (w * y - z * x)))
    return math.asin(s), math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def pitch_yaw_to_quaternion(pitch: float, yaw: float) -> tuple[float, float, float, float]:
    """The unit quaternion ``(w, x, y, z)`` of roll 0, ``pitch``, ``yaw`` (ZYX)."""
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return cy * cp, -sy * sp, cy * sp, sy * cp


def attitude_to_head(
    q: tuple[float, float, float, float],
    flags: int,
    delta_yaw: float = math.nan,
    w_y: float = math.nan,
    w_z: float = math.nan,
) -> tuple[float, float, float, float] | None:
    """``(pan, tilt, pan_rate, tilt_rate)`` (damn, vehicle frame) of a
    GIMBAL_DEVICE_ATTITUDE_STATUS, or None when unusable (not a finite unit
    quaternion, or an earth-frame yaw with no ``delta_yaw``)."""
    if not all(math.isfinite(c) for c in q):
        return None
    norm = math.sqrt(sum(c * c for c in q))
    if not 0.9 <= norm <= 1.1:
        return None
    pitch, yaw = quaternion_to_pitch_yaw((q[0] / norm, q[1] / norm, q[2] / norm, q[3] / norm))
    if flags & FLAG_YAW_IN_VEHICLE_FRAME:
        earth = False
    elif flags & FLAG_YAW_IN_EARTH_FRAME:
        earth = True
    else:
        earth = bool(flags & FLAG_YAW_LOCK)  # legacy devices
    if earth:
        if not math.isfinite(delta_yaw):
            return None
        yaw = math.remainder(yaw - delta_yaw, math.tau)  # q_earth = q_delta_yaw * q_vehicle
    pan_rate = -w_z if math.isfinite(w_z) and not earth else 0.0
    tilt_rate = -w_y if math.isfinite(w_y) else 0.0
    return -yaw + 0.0, -pitch + 0.0, pan_rate + 0.0, tilt_rate + 0.0


# --------------------------------------------------------------------------- driver


class MavlinkGimbalDriver(HeadDriverBase):
    """A MAVLink gimbal (Gimbal Protocol v2) through its gimbal manager.

    Parameters (all keyword): ``link`` (``udp:HOST:PORT``), ``local_port``
    (0), ``source_system`` (255), ``source_component`` (191),
    ``target_system`` / ``target_component`` (None: the first autopilot
    heartbeat), ``gimbal_device_id`` (0: all gimbals of the manager),
    ``rate_hz`` (setpoint rate, 10), ``heartbeat_hz`` (1), ``timeout_s``
    (start-up, 3.0: heartbeats come at 1 Hz), ``fault_after_s`` (1.0), ``require_control`` (True),
    ``on_close`` (``"hold"`` or ``"neutral"``).
    """

    def __init__(
        self,
        *,
        link: str,
        local_port: int = 0,
        source_system: int = 255,
        source_component: int = MAV_COMP_ID_ONBOARD_COMPUTER,
        target_system: int | None = None,
        target_component: int | None = None,
        gimbal_device_id: int = 0,
        rate_hz: float = 10.0,
        heartbeat_hz: float = 1.0,
        timeout_s: float = 3.0,
        fault_after_s: float = 1.0,
        require_control: bool = True,
        on_close: Literal["hold", "neutral"] = "hold",
    ) -> None:
        self.link: Link = parse_link(link)
        if self.link.kind != "udp":
            raise ValueError(f"link must be 'udp:HOST:PORT', got {link!r}")
        for name, v in (("source_system", source_system), ("source_component", source_component)):
            if not (isinstance(v, int) and 1 <= v <= 255):
                raise ValueError(f"{name} must be in 1..255, got {v!r}")
        for name, t in (("target_system", target_system), ("target_component", target_component)):
            if t is not None and not (isinstance(t, int) and 1 <= t <= 255):
                raise ValueError(f"{name} must be in 1..255 or None, got {t!r}")
        if not (isinstance(gimbal_device_id, int) and 0 <= gimbal_device_id <= 255):
            raise ValueError(f"gimbal_device_id must be in 0..255, got {gimbal_device_id!r}")
        for name, f in (
            ("rate_hz", rate_hz),
            ("heartbeat_hz", heartbeat_hz),
            ("timeout_s", timeout_s),
            ("fault_after_s", fault_after_s),
        ):
            if not (isinstance(f, int | float) and math.isfinite(f) and f > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {f!r}")
        if on_close not in ("hold", "neutral"):
            raise ValueError(f"on_close must be 'hold' or 'neutral', got {on_close!r}")
        if not (isinstance(local_port, int) and 0 <= local_port < 65536):
            raise ValueError(f"local_port must be in 0..65535, got {local_port!r}")
        self.local_port = local_port
        self.source_system = source_system
        self.source_component = source_component
        self.target_system = target_system
        self.target_component = target_component
        self.gimbal_device_id = gimbal_device_id
        self.period_s = 1.0 / rate_hz
        self.heartbeat_s = 1.0 / heartbeat_hz
        self.timeout_s = float(timeout_s)
        self.fault_after_s = float(fault_after_s)
        self.require_control = bool(require_control)
        self.on_close = on_close

        super().__init__()
        self._dg: DatagramLink | None = None
        self._dialect: Any = None
        self._tx: Any = None
        self._rx: Any = None
        self._manager: tuple[int, int] | None = None
        self._acks: dict[int, int] = {}
        self._target: tuple[float, float] | None = None  # (pitch, yaw), MAVLink
        self._in_control = False
        self._last_att = 0.0  # monotonic time of the last valid attitude
        self._last_timeout = 0.0
        self._angles: tuple[float, float] = (0.0, 0.0)  # the last valid (pan, tilt), rad
        self._failure = ""
        self._control_fault = ""
        self.limits: dict[str, float] = {}
        # counters
        self.replies = 0
        self.malformed = 0
        self.timeouts = 0
        self.errors = 0
        self.sent = 0
        self.heartbeats = 0

    # ------------------------------------------------------------------ HeadDriver

    async def open(self, bridge: Any) -> None:
        """Find the manager, take primary control, start the task (``timeout_s`` bound)."""
        self._bind(bridge)
        from pymavlink.dialects.v20 import common  # type: ignore[import-untyped, unused-ignore]

        self._dialect = common
        self._tx = common.MAVLink(
            None, srcSystem=self.source_system, srcComponent=self.source_component
        )
        self._rx = self._parser()
        self._dg = await open_datagram(self.link, local_port=self.local_port)
        deadline = time.monotonic() + self.timeout_s
        try:
            await self._handshake(deadline)
        except BaseException:
            await self._dg.close()
            self._dg = None
            raise
        self._last_att = time.monotonic()
        self._start(self._run(), "mavlink-gimbal")
        assert self._manager is not None
        bridge.log.info(
            "MAVLink gimbal manager %d/%d on %s (as %d/%d)",
            *self._manager,
            self.link,
            self.source_system,
            self.source_component,
        )

    async def _handshake(self, deadline: float) -> None:
        next_hb = 0.0
        while self._manager is None:
            now = time.monotonic()
            if now >= deadline:
                raise ConnectionError(
                    f"no gimbal manager heartbeat on {self.link} within {self.timeout_s:g} s"
                )
            if now >= next_hb:
                self._heartbeat()
                next_hb = now + COMMAND_RETRY_S
            await self._pump(min(next_hb, deadline) - now)
        self._command(MAV_CMD_REQUEST_MESSAGE, MSG_GIMBAL_MANAGER_INFORMATION)
        result = await self._command_wait(
            deadline,
            MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE,
            CONTROL_SELF,
            CONTROL_SELF,
            CONTROL_UNCHANGED,
            CONTROL_UNCHANGED,
            0.0,
            0.0,
            float(self.gimbal_device_id),
        )
        if result == MAV_RESULT_ACCEPTED:
            self._in_control = True
        elif self.require_control:
            why = "no COMMAND_ACK" if result is None else RESULTS.get(result, f"result {result}")
            raise ConnectionError(
                f"gimbal manager {self._manager[0]}/{self._manager[1]} did not give primary "
                f"control (DO_GIMBAL_MANAGER_CONFIGURE: {why})"
            )
        else:
            log.warning("gimbal manager did not confirm primary control (result %s)", result)
        info_until = min(deadline, time.monotonic() + INFO_WAIT_S)
        while not self.limits and (remaining := info_until - time.monotonic()) > 0:
            await self._pump(remaining)

    def send(self, command: PanTiltCommand, now_ns: int) -> None:
        """Keep ``command``'s angles (rad, damn conventions) as the newest target; the task
        streams it. Never blocks."""
        pan, tilt = command.pan, command.tilt
        if math.isfinite(pan) and math.isfinite(tilt):
            self._target = setpoint(pan, tilt)

    async def close(self) -> None:
        await self._stop()
        if self._dg is None:
            return
        handed_over = self._handed_over
        if self._manager is not None and not handed_over:
            with contextlib.suppress(Exception):
                if self.on_close == "neutral":
                    self._setpoint(math.nan, math.nan, FLAG_NEUTRAL)
                if self._in_control:
                    await self._command_wait(
                        time.monotonic() + 3 * COMMAND_RETRY_S,
                        MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE,
                        CONTROL_RELEASE,
                        CONTROL_RELEASE,
                        CONTROL_UNCHANGED,
                        CONTROL_UNCHANGED,
                        0.0,
                        0.0,
                        float(self.gimbal_device_id),
                    )
                    self._in_control = False
        await self._dg.close()
        self._dg = None

    def info(self) -> dict[str, int | str]:
        out: dict[str, int | str] = {
            "link": str(self.link),
            "manager": "" if self._manager is None else f"{self._manager[0]}/{self._manager[1]}",
            "in_control": int(self._in_control),
            "replies": self.replies,
            "malformed": self.malformed,
            "timeouts": self.timeouts,
            "errors": self.errors,
            "sent": self.sent,
            "heartbeats": self.heartbeats,
            "fault": self.fault(),
        }
        for k, v in self.limits.items():
            out[k] = f"{v:.6g}"
        return out

    def fault(self) -> str:
        """ "" while valid attitudes arrive, else why not."""
        silent = time.monotonic() - self._last_att
        if self._last_att and silent > self.fault_after_s:
            return f"no valid attitude for {silent:.1f} s"
        return self._failure or self._control_fault

    # ------------------------------------------------------------------ wire

    def _parser(self) -> Any:
        p = self._dialect.MAVLink(None, srcSystem=self.source_system)
        p.robust_parsing = True
        return p

    def _write(self, msg: Any) -> None:
        assert self._dg is not None
        data = msg.pack(self._tx)
        self._tx.seq = (self._tx.seq + 1) % 256
        self._dg.send(data)

    def _heartbeat(self) -> None:
        self._write(
            self._tx.heartbeat_encode(
                MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID, 0, 0, MAV_STATE_ACTIVE
            )
        )
        self.heartbeats += 1

    def _command(self, command: int, *params: float, confirmation: int = 0) -> None:
        assert self._manager is not None
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        self._write(self._tx.command_long_encode(*self._manager, command, confirmation, *p))

    async def _command_wait(self, deadline: float, command: int, *params: float) -> int | None:
        """Send a COMMAND_LONG until its COMMAND_ACK (its result) or ``deadline`` (None)."""
        self._acks.pop(command, None)
        confirmation = 0
        while (now := time.monotonic()) < deadline:
            self._command(command, *params, confirmation=confirmation)
            confirmation = min(confirmation + 1, 255)
            until = min(deadline, now + COMMAND_RETRY_S)
            while (remaining := until - time.monotonic()) > 0:
                if command in self._acks:
                    break
                await self._pump(remaining)
            result = self._acks.get(command)
            if result is not None and result != MAV_RESULT_IN_PROGRESS:
                if result != MAV_RESULT_ACCEPTED:
                    self.errors += 1
                return result
        return None

    def _setpoint(self, pitch: float, yaw: float, flags: int = FLAG_YAW_IN_VEHICLE_FRAME) -> None:
        assert self._manager is not None
        assert self._dg is not None
        self._dg.send(
            encode_pitchyaw(
                self._tx,
                self._manager,
                pitch,
                yaw,
                flags=flags,
                gimbal_device_id=self.gimbal_device_id,
            )
        )
        self.sent += 1

    async def _pump(self, timeout: float) -> bool:
        """Receive one datagram (or time out: False) and handle what it carries."""
        assert self._dg is not None
        data = await self._dg.read(max(0.0, timeout))
        if data is None:
            return False
        try:
            msgs = self._rx.parse_buffer(data) or []
        except Exception:  # pymavlink raises on what robust parsing does not cover
            msgs = []
            self.malformed += 1
            self._rx = self._parser()
        if self._rx.buf_len() > 0:  # a datagram holds whole messages: a tail is garbage
            self.malformed += 1
            self._rx = self._parser()
        for m in msgs:
            self._handle(m)
        return True

    def _handle(self, m: Any) -> None:
        mtype = m.get_type()
        if mtype == "BAD_DATA":
            self.malformed += 1
            return
        src = (m.get_srcSystem(), m.get_srcComponent())
        if mtype == "HEARTBEAT":
            if self._manager is None and self._is_manager(m, src):
                self._manager = src
                self.target_system, self.target_component = src
            if src == self._manager:
                self.replies += 1
            return
        if self._manager is None or src[0] != self._manager[0]:
            return
        if mtype == "COMMAND_ACK":
            if m.target_system in (0, self.source_system) and m.target_component in (
                0,
                self.source_component,
            ):
                self.replies += 1
                self._acks[int(m.command)] = int(m.result)
        elif mtype == "GIMBAL_DEVICE_ATTITUDE_STATUS":
            self._attitude(m, src)
        elif mtype == "GIMBAL_MANAGER_STATUS":
            if self.gimbal_device_id and m.gimbal_device_id not in (0, self.gimbal_device_id):
                return
            self.replies += 1
            holder = (int(m.primary_control_sysid), int(m.primary_control_compid))
            if holder == (self.source_system, self.source_component):
                self._control_fault = ""
            elif self._in_control:
                who = "nobody" if holder == (0, 0) else f"{holder[0]}/{holder[1]}"
                self._control_fault = f"primary control held by {who}"
        elif mtype == "GIMBAL_MANAGER_INFORMATION":
            self.replies += 1
            self.limits = {
                "pitch_min": float(m.pitch_min),
                "pitch_max": float(m.pitch_max),
                "yaw_min": float(m.yaw_min),
                "yaw_max": float(m.yaw_max),
            }

    def _is_manager(self, m: Any, src: tuple[int, int]) -> bool:
        if src == (self.source_system, self.source_component):
            return False
        if self.target_system is not None and src[0] != self.target_system:
            return False
        if self.target_component is not None:
            return src[1] == self.target_component
        return int(m.autopilot) != MAV_AUTOPILOT_INVALID and int(m.type) != MAV_TYPE_GCS

    def _attitude(self, m: Any, src: tuple[int, int]) -> None:
        if self.gimbal_device_id and self.gimbal_device_id not in (
            src[1],
            int(getattr(m, "gimbal_device_id", 0)),
        ):
            return
        head = attitude_to_head(
            tuple(float(c) for c in m.q),  # type: ignore[arg-type]
            int(m.flags),
            float(m.delta_yaw),
            float(m.angular_velocity_y),
            float(m.angular_velocity_z),
        )
        if head is None:
            self.malformed += 1
            return
        self.replies += 1
        failures = [name for bit, name in FAILURES.items() if int(m.failure_flags) & bit]
        self._failure = f"device failure: {', '.join(failures)}" if failures else ""
        self._last_att = time.monotonic()
        pan, tilt, pan_rate, tilt_rate = head
        self._angles = (pan, tilt)
        self._publish(pan, tilt, pan_rate, tilt_rate)

    def _publish(self, pan: float, tilt: float, pan_rate: float, tilt_rate: float) -> None:
        self._report(pan, tilt, pan_rate, tilt_rate, self.fault())

    # ------------------------------------------------------------------ the task

    async def _run(self) -> None:
        now = time.monotonic()
        next_sp = now
        next_hb = now + self.heartbeat_s
        while True:
            now = time.monotonic()
            if now >= next_hb:
                self._heartbeat()
                next_hb = max(next_hb + self.heartbeat_s, now)
            if now >= next_sp:
                next_sp = max(next_sp + self.period_s, now)
                if self._target is not None:
                    self._setpoint(*self._target)
                silent = now - self._last_att
                if silent > self.fault_after_s and now - self._last_timeout > self.fault_after_s:
                    self.timeouts += 1
                    self._last_timeout = now
                if silent > self.fault_after_s:
                    self._publish(*self._angles, 0.0, 0.0)
            try:
                await self._pump(max(0.0, min(next_sp, next_hb) - time.monotonic()))
            except OSError as e:
                log.warning("MAVLink gimbal link %s: %s", self.link, e)
                await asyncio.sleep(self.period_s)
