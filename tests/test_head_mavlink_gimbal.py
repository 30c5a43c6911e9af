"""The MAVLink gimbal (v2) driver: its conversions and frames, then against the
gimbal-manager emulator on UDP loopback, including the device's faults."""

from __future__ import annotations

import math
import socket
import struct
from collections.abc import AsyncIterator, Iterator
from typing import Any

import pytest
from bridges.drivers.mavlink_gimbal import (
    FLAG_NEUTRAL,
    FLAG_YAW_IN_EARTH_FRAME,
    FLAG_YAW_IN_VEHICLE_FRAME,
    FLAG_YAW_LOCK,
    MavlinkGimbalDriver,
    attitude_to_head,
    encode_pitchyaw,
    pitch_yaw_to_quaternion,
    quaternion_to_pitch_yaw,
    setpoint,
)
from bridges.emulators.mavlink_gimbal import MavlinkGimbalEmulator

from .heads import Rig, driver_context, head_command, until

common = pytest.importorskip("pymavlink.dialects.v20.common")

# --------------------------------------------------------------------------- conversions


def test_setpoint_signs() -> None:
    # damn: pan positive LEFT, tilt positive DOWN; MAVLink: yaw positive RIGHT, pitch UP
    assert setpoint(0.3, 0.2) == (-0.2, -0.3)  # (pitch, yaw): left -> negative yaw
    assert setpoint(-0.5, -0.1) == (0.1, 0.5)  # right and up
    assert math.copysign(1.0, setpoint(0.0, 0.0)[0]) == 1.0


@pytest.mark.parametrize("pitch", [-1.2, -0.4, 0.0, 0.3])
@pytest.mark.parametrize("yaw", [-2.5, -0.7, 0.0, 0.9, 3.0])
def test_quaternion_round_trip(pitch: float, yaw: float) -> None:
    q = pitch_yaw_to_quaternion(pitch, yaw)
    assert math.fsum(c * c for c in q) == pytest.approx(1.0)
    p, y = quaternion_to_pitch_yaw(q)
    assert p == pytest.approx(pitch, abs=1e-9)
    assert y == pytest.approx(yaw, abs=1e-9)


def test_quaternion_axes_are_frd() -> None:
    # yaw right 90 deg: the camera's forward axis (x) turns to the right (y of FRD)
    w, x, y, z = pitch_yaw_to_quaternion(0.0, math.pi / 2)
    assert (w, x, y, z) == pytest.approx((math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5)))
    # pitch up: rotation about +y (right) by a positive angle
    w, x, y, z = pitch_yaw_to_quaternion(0.5, 0.0)
    assert y > 0
    assert x == 0
    assert z == 0


def test_attitude_status_maps_to_our_conventions() -> None:
    q = pitch_yaw_to_quaternion(0.2, 0.5)  # up 0.2, right 0.5
    pan, tilt, pan_rate, tilt_rate = attitude_to_head(
        q, FLAG_YAW_IN_VEHICLE_FRAME, math.nan, 0.1, -0.3
    ) or (0, 0, 0, 0)
    assert pan == pytest.approx(-0.5)
    assert tilt == pytest.approx(-0.2)
    assert pan_rate == pytest.approx(0.3)
    assert tilt_rate == pytest.approx(-0.1)
    # earth frame: turned back by delta_yaw (q_earth = q_delta_yaw * q_vehicle)
    qe = pitch_yaw_to_quaternion(0.2, 0.5 + 1.0)
    head = attitude_to_head(qe, FLAG_YAW_IN_EARTH_FRAME, 1.0)
    assert head is not None
    assert head[0] == pytest.approx(-0.5)
    assert head[1] == pytest.approx(-0.2)
    # legacy flags: YAW_LOCK means earth frame, which needs delta_yaw
    assert attitude_to_head(qe, FLAG_YAW_LOCK) is None
    assert attitude_to_head(q, 0) is not None  # follow: vehicle frame
    # unknown rates are 0, not NaN
    head = attitude_to_head(q, FLAG_YAW_IN_VEHICLE_FRAME)
    assert head is not None
    assert head[2:] == (0.0, 0.0)


@pytest.mark.parametrize(
    "q",
    [
        (math.nan, 0.0, 0.0, 0.0),
        (math.nan,) * 4,
        (1.0, math.inf, 0.0, 0.0),
        (0.0, 0.0, 0.0, 0.0),
        (2.0, 0.0, 0.0, 0.0),
    ],
)
def test_unusable_quaternions_are_refused(q: tuple[float, float, float, float]) -> None:
    assert attitude_to_head(q, FLAG_YAW_IN_VEHICLE_FRAME) is None


def test_set_pitchyaw_frame_is_byte_exact() -> None:
    mav = common.MAVLink(None, srcSystem=255, srcComponent=191)
    data = encode_pitchyaw(mav, (1, 1), -0.2, -0.3, gimbal_device_id=154)
    # MAVLink 2 header: magic, len, incompat, compat, seq, sysid, compid, msgid (3 bytes LE)
    payload = struct.pack("<IffffBBB", 32, -0.2, -0.3, math.nan, math.nan, 1, 1, 154)
    assert data[:10] == bytes((0xFD, len(payload), 0, 0, 0, 255, 191)) + (287).to_bytes(3, "little")
    assert data[10:-2] == payload
    assert mav.seq == 1
    # the CRC (with CRC_EXTRA 1 for message 287) checks out in pymavlink's own parser
    rx = common.MAVLink(None)
    (m,) = rx.parse_buffer(data)
    assert m.get_type() == "GIMBAL_MANAGER_SET_PITCHYAW"
    assert (m.target_system, m.target_component, m.flags, m.gimbal_device_id) == (1, 1, 32, 154)
    assert m.pitch == pytest.approx(-0.2)
    assert m.yaw == pytest.approx(-0.3)
    assert math.isnan(m.pitch_rate)
    assert math.isnan(m.yaw_rate)
    # MAVLink 2 drops trailing zero bytes: device id 0 makes the payload one byte shorter
    assert len(encode_pitchyaw(mav, (1, 1), 0.0, 0.0)) == len(data) - 1


@pytest.mark.parametrize(
    "kwargs",
    [
        {"link": "/dev/ttyACM0"},
        {"link": "tcp:127.0.0.1:5760"},
        {"source_system": 0},
        {"source_component": 256},
        {"target_system": 0},
        {"target_component": 300},
        {"gimbal_device_id": -1},
        {"rate_hz": 0.0},
        {"heartbeat_hz": math.nan},
        {"timeout_s": -1.0},
        {"fault_after_s": math.inf},
        {"on_close": "retract"},
        {"local_port": 70000},
    ],
)
def test_driver_parameters_are_checked(kwargs: dict[str, Any]) -> None:
    args: dict[str, Any] = {"link": "udp:127.0.0.1:14550"} | kwargs
    with pytest.raises(ValueError, match=next(iter(kwargs))):
        MavlinkGimbalDriver(**args)


# --------------------------------------------------------------------------- rigs


@pytest.fixture
def emulator() -> Iterator[MavlinkGimbalEmulator]:
    with MavlinkGimbalEmulator(max_rate=2.0, attitude_hz=20.0) as emu:
        yield emu


def make_driver(emu: MavlinkGimbalEmulator, **kw: Any) -> MavlinkGimbalDriver:
    params: dict[str, Any] = {"link": emu.link, "rate_hz": 20.0, "fault_after_s": 1.0} | kw
    return MavlinkGimbalDriver(**params)


@pytest.fixture
async def rig(emulator: MavlinkGimbalEmulator) -> AsyncIterator[Rig]:
    driver = make_driver(emulator)
    await driver.open(driver_context("test.gimbal"))
    try:
        yield Rig(emulator, driver)
    finally:
        await driver.close()


# --------------------------------------------------------------------------- closed loop


@pytest.mark.integration  # UDP to the emulator on loopback: network
@pytest.mark.timeout(30)
async def test_gimbal_reaches_the_target_with_our_signs(rig: Rig) -> None:
    emu, d = rig.emu, rig.driver
    assert emu.primary == (255, 191)  # primary control taken at open, as ourselves
    info = d.info()
    # the autopilot, not the device
    assert info["manager"] == "1/1"
    assert info["in_control"] == 1
    assert info["pitch_min"] == "-1.5708"
    assert d.limits["yaw_max"] == pytest.approx(math.radians(160.0), abs=1e-6)
    await rig.state_where(lambda s: s.fault == "", "a first attitude")
    assert emu.setpoints == []  # nothing streamed before the bridge asks

    pan, tilt = 0.4, 0.25  # left and down
    d.send(head_command(pan, tilt), 0)
    s = await rig.state_where(
        lambda s: abs(s.pan - pan) < 1e-3 and abs(s.tilt - tilt) < 1e-3, "the target"
    )
    assert s.fault == ""
    pitch, yaw = emu.attitude
    assert yaw == pytest.approx(-0.4, abs=1e-3)  # left is negative MAVLink yaw
    assert pitch == pytest.approx(-0.25, abs=1e-3)  # down is negative MAVLink pitch
    sp = emu.setpoints
    assert sp
    assert all(x.accepted and x.flags == FLAG_YAW_IN_VEHICLE_FRAME for x in sp)
    assert {(round(x.pitch, 6), round(x.yaw, 6)) for x in sp} == {(-0.25, -0.4)}
    assert int(d.info()["sent"]) >= len(sp)
    # while it turned left, the measured pan rate was positive
    turning = [s for s in rig.states if 0.05 < s.pan < pan - 0.05]
    assert turning
    assert all(s.pan_rate > 0 for s in turning)
    info = d.info()
    assert info["malformed"] == info["timeouts"] == info["errors"] == 0

    await d.close()
    assert emu.primary == (0, 0)  # control released
    assert emu.commands[-1][2:] == (1001, (-3.0, -3.0, -1.0, -1.0, 0.0, 0.0, 0.0))
    assert emu.attitude == pytest.approx((-0.25, -0.4), abs=1e-3)  # holding


@pytest.mark.integration  # UDP to the emulator on loopback: network
@pytest.mark.timeout(30)
async def test_setpoints_from_another_client_are_ignored_and_reported(rig: Rig) -> None:
    emu, d = rig.emu, rig.driver
    d.send(head_command(0.2, 0.0), 0)
    await rig.state_where(lambda s: abs(s.pan - 0.2) < 1e-3, "our target")
    other = make_driver(emu, source_component=192, require_control=False)
    # another client takes primary control: what we stream is then ignored
    await other.open(driver_context("test.gimbal"))
    try:
        assert other.info()["in_control"] == 1
        await until(lambda: emu.primary == (255, 192), "control moved to 255/192")
        s = await rig.state_where(lambda s: "255/192" in s.fault, "the control fault")
        assert s.fault == "primary control held by 255/192"
        other.send(head_command(-0.3, 0.0), 0)
        await rig.state_where(lambda s: abs(s.pan + 0.3) < 1e-3, "the other client's target")
        ours = [x for x in emu.setpoints if x.compid == 191]
        assert ours
        assert not any(x.accepted for x in ours[-3:])
    finally:
        await other.close()
    assert emu.primary == (0, 0)


# --------------------------------------------------------------------------- faults


@pytest.mark.integration  # UDP to the emulator on loopback: network
@pytest.mark.timeout(30)
async def test_garbage_is_counted_and_never_changes_the_setpoint(rig: Rig) -> None:
    emu, d = rig.emu, rig.driver
    d.send(head_command(-0.1, 0.1), 0)
    await rig.state_where(lambda s: abs(s.pan + 0.1) < 1e-3, "the target")
    # plain garbage, a truncated MAVLink 2 frame, and a frame with a bad CRC
    good = pitch_yaw_to_quaternion(1.0, 1.0)
    mav = common.MAVLink(None, srcSystem=1, srcComponent=154)
    bad_crc = bytearray(
        mav.gimbal_device_attitude_status_encode(0, 0, 0, 32, good, 0, 0, 0, 0).pack(mav)
    )
    bad_crc[-1] ^= 0xFF
    emu.garbage = b"\x00garbage\xfd\x09\x00\x00"
    emu.send_garbage(bytes(bad_crc))
    await until(lambda: int(d.info()["malformed"]) >= 5, "malformed counted")
    emu.garbage = None
    s = await rig.state_where(lambda s: True, "a state")
    assert abs(s.pan + 0.1) < 1e-3
    assert s.fault == ""
    assert {(round(x.pitch, 6), round(x.yaw, 6)) for x in emu.setpoints} == {(-0.1, 0.1)}
    assert all(abs(st.pan - 1.0) > 0.5 for st in rig.states)  # the bad frame never published


@pytest.mark.integration  # UDP to the emulator on loopback: network
@pytest.mark.timeout(30)
async def test_nan_attitude_is_counted_not_published(rig: Rig) -> None:
    emu, d = rig.emu, rig.driver
    await rig.state_where(lambda s: s.fault == "", "a good state")
    emu.nan_attitude = True
    before = int(d.info()["malformed"])
    await until(lambda: int(d.info()["malformed"]) >= before + 3, "NaN attitudes counted")
    s = await rig.state_where(lambda s: s.fault.startswith("no valid attitude"), "the fault")
    assert (s.pan, s.tilt) == (0.0, 0.0)  # the last valid measurement
    for st in rig.states:
        st.check()  # every published state is finite
    emu.nan_attitude = False
    await rig.state_where(lambda s: s.fault == "", "recovery")


@pytest.mark.integration  # UDP to the emulator on loopback: network
@pytest.mark.timeout(30)
async def test_device_failure_flags_are_reported(rig: Rig) -> None:
    rig.emu.failure_flags = 32 | 2  # motor error, and at the pitch limit (not a fault)
    s = await rig.state_where(lambda s: s.fault != "", "the failure")
    assert s.fault == "device failure: motor"
    rig.emu.failure_flags = 2
    await rig.state_where(lambda s: s.fault == "", "recovery")


@pytest.mark.integration  # UDP to the emulator on loopback: network
@pytest.mark.timeout(30)
async def test_open_fails_without_a_manager_heartbeat(emulator: MavlinkGimbalEmulator) -> None:
    emulator.mute = True
    d = make_driver(emulator, timeout_s=0.3)
    with pytest.raises(ConnectionError, match="no gimbal manager heartbeat"):
        await d.open(driver_context("test.gimbal"))
    await d.close()  # safe after a failed open
    await make_driver(emulator).close()  # and without one
    assert emulator.setpoints == []
    assert emulator.commands == []
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        d = MavlinkGimbalDriver(link=f"udp:127.0.0.1:{s.getsockname()[1]}", timeout_s=0.3)
        with pytest.raises(ConnectionError):
            await d.open(driver_context("test.gimbal"))
        await d.close()


@pytest.mark.integration  # UDP to the emulator on loopback: network
@pytest.mark.timeout(30)
async def test_refused_control_fails_open_or_is_counted(emulator: MavlinkGimbalEmulator) -> None:
    emulator.deny_control = True
    d = make_driver(emulator)
    with pytest.raises(ConnectionError, match="denied"):
        await d.open(driver_context("test.gimbal"))
    assert d.info()["errors"] == 1
    await d.close()
    d = make_driver(emulator, require_control=False)
    await d.open(driver_context("test.gimbal"))
    try:
        assert d.info()["in_control"] == 0
        assert d.info()["errors"] == 1
        assert emulator.primary == (0, 0)
    finally:
        await d.close()
    # never in control: nothing to release
    assert [c[2] for c in emulator.commands].count(1001) == 2


@pytest.mark.integration  # UDP to the emulator on loopback: network
@pytest.mark.timeout(30)
async def test_close_goes_neutral_when_asked(emulator: MavlinkGimbalEmulator) -> None:
    d = make_driver(emulator, on_close="neutral")
    await d.open(driver_context("test.gimbal"))
    d.send(head_command(0.3, 0.0), 0)
    await until(lambda: emulator.attitude[1] < -0.29, "the target")
    await d.close()
    assert emulator.setpoints[-1].flags == FLAG_NEUTRAL
    assert emulator.primary == (0, 0)
    await until(lambda: emulator.attitude == (0.0, 0.0), "neutral")
    # handed over, close neither parks nor releases: test_head_contract
