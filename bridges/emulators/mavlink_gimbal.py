"""A MAVLink gimbal manager and gimbal device (Gimbal Protocol v2) on UDP, for tests.

Run::

    python -m bridges.emulators.mavlink_gimbal --udp-port 14600

It binds a UDP socket (127.0.0.1) and treats every address that sends it a
datagram as a peer (as a MAVLink router does). Two components of system
``sysid`` (1):

- the **manager** (component 1, an autopilot: HEARTBEAT type
  MAV_TYPE_GROUND_ROVER, autopilot ArduPilot, 1 Hz): answers every
  COMMAND_LONG addressed to it with COMMAND_ACK (to the sender's ids).
  ``MAV_CMD_REQUEST_MESSAGE`` for GIMBAL_MANAGER_INFORMATION (280) or
  GIMBAL_MANAGER_STATUS (281) is ACCEPTED and answered;
  ``MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE`` (1001) sets the primary and
  secondary control (param1..4: sysid, compid; -1 unchanged, -2 the sender,
  -3 release if the sender holds it, 0 nobody, else those ids) and is
  ACCEPTED (DENIED when ``deny_control``); anything else is UNSUPPORTED.
  ``GIMBAL_MANAGER_SET_PITCHYAW`` is followed only from the primary control
  holder; every one is recorded (:attr:`MavlinkGimbalEmulator.setpoints`,
  with ``accepted``). Flag NEUTRAL (2) sends the gimbal to (0, 0); NaN
  angles leave that axis alone. GIMBAL_MANAGER_STATUS at 5 Hz.
- the **device** (component 154, MAV_TYPE_GIMBAL): moves toward the
  accepted setpoint at ``max_rate`` rad/s within the limits (pitch
  -90..+30 deg, yaw -160..+160 deg) and broadcasts
  GIMBAL_DEVICE_ATTITUDE_STATUS at ``attitude_hz`` (10) with flag
  YAW_IN_VEHICLE_FRAME (32), the attitude quaternion (w, x, y, z; roll 0),
  the angular rates and ``failure_flags``.

Fault knobs (attributes, set them any time): ``mute`` (send nothing),
``garbage`` (bytes sent as a datagram of their own before every attitude),
:meth:`send_garbage` (once), ``nan_attitude`` (NaN quaternion),
``failure_flags`` (GIMBAL_DEVICE_ERROR_FLAGS), ``deny_control``.
MAVLink pitch is positive up, yaw positive right (FRD).
"""

from __future__ import annotations

import argparse
import contextlib
import math
import select
import signal
import threading
import time
from typing import Any, NamedTuple

from bridges.emulators.base import Emulator

MAV_TYPE_GROUND_ROVER = 10
MAV_TYPE_GIMBAL = 26
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_INVALID = 8
MAV_STATE_ACTIVE = 4
MAV_COMP_ID_AUTOPILOT1 = 1
MAV_COMP_ID_GIMBAL = 154
MAV_CMD_REQUEST_MESSAGE = 512
MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE = 1001
MAV_RESULT_ACCEPTED = 0
MAV_RESULT_DENIED = 2
MAV_RESULT_UNSUPPORTED = 3
MSG_GIMBAL_MANAGER_INFORMATION = 280
MSG_GIMBAL_MANAGER_STATUS = 281
FLAG_NEUTRAL = 2
FLAG_YAW_IN_VEHICLE_FRAME = 32
CAP_FLAGS = 32 | 64 | 256 | 512 | 1024 | 2  # pitch axis/follow, yaw axis/follow/lock, neutral
PITCH_MIN, PITCH_MAX = math.radians(-90.0), math.radians(30.0)
YAW_MIN, YAW_MAX = math.radians(-160.0), math.radians(160.0)


class Setpoint(NamedTuple):
    """One GIMBAL_MANAGER_SET_PITCHYAW received (MAVLink units: rad, up, right)."""

    sysid: int
    compid: int
    flags: int
    pitch: float
    yaw: float
    accepted: bool


class MavlinkGimbalEmulator(Emulator):
    """Gimbal manager + device on UDP ``host:udp_port`` (0: a free port); see the module doc.

    Use ``with MavlinkGimbalEmulator() as emu:`` and give the driver
    ``emu.link`` (``udp:127.0.0.1:PORT``).
    """

    def __init__(
        self,
        *,
        udp_port: int = 0,
        host: str = "127.0.0.1",
        sysid: int = 1,
        max_rate: float = 3.0,
        attitude_hz: float = 10.0,
        pitch: float = 0.0,
        yaw: float = 0.0,
    ) -> None:
        self.host = host
        self._udp_port = udp_port
        self.sysid = sysid
        self.max_rate = max_rate
        self.attitude_s = 1.0 / attitude_hz
        # fault knobs
        self.mute = False
        self.garbage: bytes | None = None
        self.nan_attitude = False
        self.failure_flags = 0
        self.deny_control = False
        # state (guarded by _lock)
        self._lock = threading.Lock()
        self._att = [pitch, yaw]
        self._rates = [0.0, 0.0]
        self._goal = [pitch, yaw]
        self._primary = (0, 0)
        self._secondary = (0, 0)
        self._setpoints: list[Setpoint] = []
        self._commands: list[tuple[int, int, int, tuple[float, ...]]] = []
        self._oneoff: list[bytes] = []
        self.attitudes_sent = 0
        # wire
        self._peers: list[tuple[str, int]] = []
        self._mgr: Any = None
        self._dev: Any = None
        self._rx: Any = None
        self._dialect: Any = None
        super().__init__()
        self._t0 = time.monotonic()

    # ------------------------------------------------------------------ lifecycle

    thread_name = "gimbal-emulator"

    def _open(self) -> None:
        from pymavlink.dialects.v20 import common  # type: ignore[import-untyped, unused-ignore]

        self._dialect = common
        self._mgr = common.MAVLink(None, srcSystem=self.sysid, srcComponent=MAV_COMP_ID_AUTOPILOT1)
        self._dev = common.MAVLink(None, srcSystem=self.sysid, srcComponent=MAV_COMP_ID_GIMBAL)
        self._rx = self._parser()
        self._open_udp(self.host, self._udp_port)
        self._t0 = time.monotonic()

    def _close(self) -> None:
        self._close_udp()

    # ------------------------------------------------------------------ observation

    @property
    def link(self) -> str:
        return f"udp:{self.host}:{self.port}"

    @property
    def setpoints(self) -> list[Setpoint]:
        """Every GIMBAL_MANAGER_SET_PITCHYAW received, in order."""
        with self._lock:
            return list(self._setpoints)

    @property
    def commands(self) -> list[tuple[int, int, int, tuple[float, ...]]]:
        """Every COMMAND_LONG to the manager: (sysid, compid, command, params 1..7)."""
        with self._lock:
            return list(self._commands)

    @property
    def primary(self) -> tuple[int, int]:
        """Who holds primary control: (sysid, compid); (0, 0) nobody."""
        with self._lock:
            return self._primary

    @property
    def attitude(self) -> tuple[float, float]:
        """The device's (pitch, yaw), rad, MAVLink signs (up, right)."""
        with self._lock:
            return self._att[0], self._att[1]

    def send_garbage(self, data: bytes) -> None:
        """Send ``data`` once to every peer, as a datagram of its own."""
        with self._lock:
            self._oneoff.append(bytes(data))

    # ------------------------------------------------------------------ wire

    def _parser(self) -> Any:
        p = self._dialect.MAVLink(None, srcSystem=self.sysid)
        p.robust_parsing = True
        return p

    def _raw(self, data: bytes, to: tuple[str, int] | None = None) -> None:
        if self._sock is None:
            return
        for peer in [to] if to is not None else list(self._peers):
            with contextlib.suppress(OSError):
                self._sock.sendto(data, peer)

    def _send(self, mav: Any, msg: Any, to: tuple[str, int] | None = None) -> None:
        if self.mute:
            return
        data = msg.pack(mav)
        mav.seq = (mav.seq + 1) % 256
        self._raw(data, to)

    def _boot_ms(self) -> int:
        return int((time.monotonic() - self._t0) * 1000) & 0xFFFFFFFF

    def _serve(self) -> None:
        assert self._sock is not None
        next_hb = next_att = next_status = last = time.monotonic()
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([self._sock], [], [], 0.005)
            except (OSError, ValueError):
                return
            if ready:
                try:
                    data, peer = self._sock.recvfrom(4096)
                except OSError:
                    continue
                if peer not in self._peers:
                    self._peers.append(peer)
                    next_hb = 0.0  # greet a new peer at once
                self._receive(data, peer)
            now = time.monotonic()
            self._step(now - last)
            last = now
            with self._lock:
                oneoff, self._oneoff = self._oneoff, []
            for data in oneoff:
                self._raw(data)
            if now >= next_hb:
                next_hb = now + 1.0
                self._heartbeats()
            if now >= next_status:
                next_status = now + 0.2
                self._send(self._mgr, self._status())
            if now >= next_att:
                next_att = now + self.attitude_s
                self._attitude()

    def _heartbeats(self) -> None:
        self._send(
            self._mgr,
            self._mgr.heartbeat_encode(
                MAV_TYPE_GROUND_ROVER, MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, MAV_STATE_ACTIVE
            ),
        )
        self._send(
            self._dev,
            self._dev.heartbeat_encode(
                MAV_TYPE_GIMBAL, MAV_AUTOPILOT_INVALID, 0, 0, MAV_STATE_ACTIVE
            ),
        )

    def _status(self) -> Any:
        with self._lock:
            p, s = self._primary, self._secondary
        return self._mgr.gimbal_manager_status_encode(
            self._boot_ms(), FLAG_YAW_IN_VEHICLE_FRAME, MAV_COMP_ID_GIMBAL, *p, *s
        )

    def _attitude(self) -> None:
        if self.garbage and not self.mute:
            self._raw(self.garbage)
        with self._lock:
            pitch, yaw = self._att
            wy, wz = self._rates
        if self.nan_attitude:
            q = [math.nan] * 4
        else:
            cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
            cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
            q = [cy * cp, -sy * sp, cy * sp, sy * cp]  # q_yaw(z) * q_pitch(y), roll 0
        msg = self._dev.gimbal_device_attitude_status_encode(
            0,
            0,
            self._boot_ms(),
            FLAG_YAW_IN_VEHICLE_FRAME,
            q,
            0.0,
            wy,
            wz,
            self.failure_flags,
            0.0,
            0.0,
            0,
        )
        self._send(self._dev, msg)
        self.attitudes_sent += 1

    def _step(self, dt: float) -> None:
        if dt <= 0:
            return
        with self._lock:
            for i in (0, 1):
                d = self._goal[i] - self._att[i]
                step = self.max_rate * dt
                move = d if abs(d) <= step else math.copysign(step, d)
                self._att[i] += move
                self._rates[i] = move / dt

    def _receive(self, data: bytes, peer: tuple[str, int]) -> None:
        try:
            msgs = self._rx.parse_buffer(data) or []
        except Exception:
            msgs = []
            self._rx = self._parser()
        if self._rx.buf_len() > 0:
            self._rx = self._parser()
        for m in msgs:
            if m.get_type() != "BAD_DATA":
                self._handle(m, peer)

    def _handle(self, m: Any, peer: tuple[str, int]) -> None:
        mtype = m.get_type()
        sender = (m.get_srcSystem(), m.get_srcComponent())
        if mtype == "COMMAND_LONG":
            if m.target_system not in (0, self.sysid) or m.target_component not in (
                0,
                MAV_COMP_ID_AUTOPILOT1,
            ):
                return
            params = (m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7)
            with self._lock:
                self._commands.append((*sender, int(m.command), tuple(float(p) for p in params)))
            result = self._command(int(m.command), params, sender, peer)
            ack = self._mgr.command_ack_encode(int(m.command), result, 0, 0, *sender)
            self._send(self._mgr, ack, peer)
            if int(m.command) == MAV_CMD_REQUEST_MESSAGE and result == MAV_RESULT_ACCEPTED:
                if int(m.param1) == MSG_GIMBAL_MANAGER_INFORMATION:
                    info = self._mgr.gimbal_manager_information_encode(
                        self._boot_ms(),
                        CAP_FLAGS,
                        MAV_COMP_ID_GIMBAL,
                        0.0,
                        0.0,
                        PITCH_MIN,
                        PITCH_MAX,
                        YAW_MIN,
                        YAW_MAX,
                    )
                    self._send(self._mgr, info, peer)
                else:
                    self._send(self._mgr, self._status(), peer)
        elif mtype == "GIMBAL_MANAGER_SET_PITCHYAW":
            if m.target_system not in (0, self.sysid):
                return
            with self._lock:
                accepted = sender == self._primary
                self._setpoints.append(
                    Setpoint(*sender, int(m.flags), float(m.pitch), float(m.yaw), accepted)
                )
                if not accepted:
                    return
                if m.flags & FLAG_NEUTRAL:
                    self._goal = [0.0, 0.0]
                    return
                if math.isfinite(m.pitch):
                    self._goal[0] = min(max(float(m.pitch), PITCH_MIN), PITCH_MAX)
                if math.isfinite(m.yaw):
                    self._goal[1] = min(max(float(m.yaw), YAW_MIN), YAW_MAX)

    def _command(
        self, command: int, params: tuple[float, ...], sender: tuple[int, int], peer: Any
    ) -> int:
        if command == MAV_CMD_REQUEST_MESSAGE:
            if int(params[0]) in (MSG_GIMBAL_MANAGER_INFORMATION, MSG_GIMBAL_MANAGER_STATUS):
                return MAV_RESULT_ACCEPTED
            return MAV_RESULT_UNSUPPORTED
        if command == MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE:
            if self.deny_control:
                return MAV_RESULT_DENIED
            with self._lock:
                self._primary = _control(self._primary, params[0], params[1], sender)
                self._secondary = _control(self._secondary, params[2], params[3], sender)
            return MAV_RESULT_ACCEPTED
        return MAV_RESULT_UNSUPPORTED


def _control(
    current: tuple[int, int], p_sys: float, p_comp: float, sender: tuple[int, int]
) -> tuple[int, int]:
    """DO_GIMBAL_MANAGER_CONFIGURE on one control slot (sysid, compid params)."""
    s, c = round(p_sys), round(p_comp)
    if s == -1 and c == -1:
        return current
    if s == -2 or c == -2:
        return sender
    if s == -3 or c == -3:
        return (0, 0) if current == sender else current
    return (max(0, s), max(0, c))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    ap.add_argument("--udp-port", type=int, default=14600, help="UDP port to listen on (14600)")
    ap.add_argument("--host", default="127.0.0.1", help="address to bind (127.0.0.1)")
    ap.add_argument("--sysid", type=int, default=1, help="system id (1)")
    ap.add_argument("--rate", type=float, default=1.0, help="slew rate, rad/s (1.0)")
    args = ap.parse_args(argv)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    emu = MavlinkGimbalEmulator(
        udp_port=args.udp_port, host=args.host, sysid=args.sysid, max_rate=args.rate
    )
    with emu:
        print(
            f"MAVLink gimbal manager {emu.sysid}/1 + device {emu.sysid}/154 "
            f"listening on udp {emu.host}:{emu.port}",
            flush=True,
        )
        while not stop.wait(1.0):
            pass
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
