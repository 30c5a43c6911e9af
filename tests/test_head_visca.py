"""The VISCA head driver: its codec byte for byte, then against the emulator on a
real pty and on UDP loopback (VISCA over IP), including the device's faults."""

from __future__ import annotations

import math
import socket
from collections.abc import AsyncIterator, Iterator
from typing import Any

import pytest
from bridges.drivers.visca import ViscaDriver
from bridges.drivers.visca_codec import (
    EVI_D70_PAN_COUNTS_PER_DEG,
    EVI_D70_TILT_COUNTS_PER_DEG,
    SEQUENCE_RESET,
    Framer,
    Reply,
    angle_to_counts,
    counts_to_angle,
    decode_ip,
    decode_reply,
    encode_absolute,
    encode_home,
    encode_inquiry,
    encode_ip,
)
from bridges.emulators.visca import ViscaEmulator

from .heads import Rig, driver_context, head_command, until

H = bytes.fromhex


# --------------------------------------------------------------------------- codec


def test_absolute_pan_tilt_is_byte_exact() -> None:
    assert encode_absolute(1, 0x0123, -1, 0x10, 0x10) == H(
        "81 01 06 02 10 10 00 01 02 03 0F 0F 0F 0F FF"
    )
    assert encode_absolute(3, -0x08DB, 0x04B0, 0x18, 0x14) == H(
        "83 01 06 02 18 14 0F 07 02 05 00 04 0B 00 FF"
    )
    assert encode_absolute(7, 0x7FFF, -0x8000, 1, 1) == H(
        "87 01 06 02 01 01 07 0F 0F 0F 08 00 00 00 FF"
    )


def test_home_and_inquiry_are_byte_exact() -> None:
    assert encode_home(1) == H("81 01 06 04 FF")
    assert encode_inquiry(1) == H("81 09 06 12 FF")
    assert encode_inquiry(2) == H("82 09 06 12 FF")


@pytest.mark.parametrize(
    "kwargs",
    [
        {"address": 0},
        {"address": 8},
        {"pan_speed": 0},
        {"pan_speed": 0x19},
        {"tilt_speed": 0x18},
        {"pan": 0x8000},
        {"tilt": -0x8001},
    ],
)
def test_encoder_refuses_out_of_range_fields(kwargs: dict[str, int]) -> None:
    args = {"address": 1, "pan": 0, "tilt": 0, "pan_speed": 1, "tilt_speed": 1} | kwargs
    ((field, value),) = kwargs.items()
    with pytest.raises(ValueError, match=f"^{field} must be .*, got {value}$"):
        encode_absolute(**args)


def test_replies_decode() -> None:
    assert decode_reply(H("90 41 FF")) == Reply("ack", 1, 1)
    assert decode_reply(H("90 52 FF")) == Reply("done", 1, 2)
    assert decode_reply(H("A0 41 FF")) == Reply("ack", 2, 1)
    assert decode_reply(H("90 50 00 01 02 03 0F 0F 0F 0F FF")) == Reply(
        "position", 1, pan=0x0123, tilt=-1
    )
    assert decode_reply(H("90 50 0F 07 02 05 00 04 0B 00 FF")) == Reply(
        "position", 1, pan=-0x08DB, tilt=0x04B0
    )
    for code, name in [
        (0x01, "message length"),
        (0x02, "syntax"),
        (0x03, "buffer full"),
        (0x04, "cancelled"),
        (0x05, "no socket"),
        (0x41, "not executable"),
    ]:
        r = decode_reply(bytes((0x90, 0x61, code, 0xFF)))
        assert r == Reply("error", 1, 1, code=code)
        assert r.error == name


@pytest.mark.parametrize(
    "frame",
    [
        b"",
        H("FF"),
        H("90 FF"),
        H("90 41"),  # no terminator
        H("81 41 FF"),  # a command header, not a reply
        H("91 41 FF"),  # low nibble set: not a reply header
        H("90 50 00 01 02 03 0F 0F 0F FF"),  # one nibble short
        H("90 50 00 01 02 03 0F 0F 0F 0F 00 FF"),  # one too many
        H("90 50 10 01 02 03 0F 0F 0F 0F FF"),  # not a nibble
        H("90 41 00 FF"),  # an ACK with a body
        H("90 61 FF"),  # an error with no code
        H("90 77 FF"),
    ],
)
def test_malformed_replies_decode_to_none(frame: bytes) -> None:
    assert decode_reply(frame) is None


def test_framer_resynchronises_and_counts_garbage() -> None:
    f = Framer()
    assert f.feed(H("90 41")) == []
    assert f.feed(H("FF 90 51 FF")) == [H("90 41 FF"), H("90 51 FF")]
    assert f.garbage == 0
    # garbage with a terminator, then garbage glued in front of a reply
    assert f.feed(H("12 34 FF 56 78 90 41 FF")) == [H("90 41 FF")]
    assert f.garbage == 2
    # a run longer than any VISCA message without a terminator is dropped
    assert f.feed(bytes(20)) == []
    assert f.garbage == 3
    assert f.feed(H("90 50 00 00 00 00 00 00 00 00 FF")) == [H("90 50 00 00 00 00 00 00 00 00 FF")]


def test_ip_header_is_byte_exact() -> None:
    assert H("02 00 00 01 00 00 00 01 01") == SEQUENCE_RESET
    assert encode_ip(0x0100, 0x01020304, H("81 01 06 04 FF")) == H(
        "01 00 00 05 01 02 03 04 81 01 06 04 FF"
    )
    assert encode_ip(0x0110, 7, encode_inquiry(1)) == H("01 10 00 05 00 00 00 07 81 09 06 12 FF")
    assert decode_ip(H("01 11 00 03 00 00 00 07 90 41 FF")) == (0x0111, 7, H("90 41 FF"))
    assert decode_ip(H("01 11 00 04 00 00 00 07 90 41 FF")) is None  # length mismatch
    assert decode_ip(H("01 11 00")) is None
    assert decode_ip(H("01 11 00 00 00 00 00 07")) is None  # empty payload


def test_angles_map_to_sony_counts_with_our_signs() -> None:
    # our pan +10 deg is LEFT; a Sony head counts right positive
    left = angle_to_counts(math.radians(10.0), EVI_D70_PAN_COUNTS_PER_DEG, -1)
    assert left == -round(10.0 * 0x08DB / 170.0) == -133
    # our tilt +30 deg is DOWN; Sony tilt counts up positive (EVI-D70: -30 deg = 0xFE70)
    down = angle_to_counts(math.radians(30.0), EVI_D70_TILT_COUNTS_PER_DEG, -1)
    assert down == -0x0190
    assert angle_to_counts(math.radians(170.0), EVI_D70_PAN_COUNTS_PER_DEG, 1) == 0x08DB
    assert angle_to_counts(1e9, 13.3, 1) == 0x7FFF  # clamped to 16 bits
    assert counts_to_angle(-133, EVI_D70_PAN_COUNTS_PER_DEG, -1) == pytest.approx(
        math.radians(10.0), abs=1e-3
    )
    assert counts_to_angle(0, 13.3, -1) == 0.0
    assert math.copysign(1.0, counts_to_angle(0, 13.3, -1)) == 1.0


@pytest.mark.parametrize(
    "kwargs",
    [
        {"link": "ttyUSB0"},
        {"address": 0},
        {"pan_speed": 0x19},
        {"tilt_speed": 0},
        {"pan_counts_per_deg": 0.0},
        {"tilt_counts_per_deg": math.nan},
        {"pan_sign": 2},
        {"tilt_sign": 0},
        {"rate_hz": 0},
        {"timeout_s": -1.0},
        {"reply_timeout_s": math.inf},
        {"retries": -1},
        {"on_close": "park"},
    ],
)
def test_driver_parameters_are_checked(kwargs: dict[str, Any]) -> None:
    args: dict[str, Any] = {"link": "/dev/ttyUSB0"} | kwargs
    name = next(iter(kwargs))
    with pytest.raises(ValueError, match=name):
        ViscaDriver(**args)


# --------------------------------------------------------------------------- rigs


@pytest.fixture(params=["pty", pytest.param("udp", marks=pytest.mark.integration)])
def emulator(request: pytest.FixtureRequest) -> Iterator[ViscaEmulator]:
    with ViscaEmulator(request.param, max_counts_per_s=1500.0) as emu:
        yield emu


@pytest.fixture
async def rig(emulator: ViscaEmulator) -> AsyncIterator[Rig]:
    driver = ViscaDriver(
        link=emulator.link, rate_hz=50.0, reply_timeout_s=0.3, fault_after_s=1.0, timeout_s=2.0
    )
    await driver.open(driver_context("test.visca"))
    try:
        yield Rig(emulator, driver)
    finally:
        await driver.close()


# --------------------------------------------------------------------------- closed loop


@pytest.mark.timeout(30)
async def test_head_reaches_the_target_with_our_signs(rig: Rig) -> None:
    emu, d = rig.emu, rig.driver
    first = rig.poll()
    assert first is not None  # the start-up inquiry's answer
    assert first.fault == ""
    await until(lambda: emu.inquiries >= 5, "a few inquiries")
    assert emu.commands == []  # nothing moves before the bridge asks
    if emu.transport == "udp":
        assert emu.resets == 1

    pan, tilt = math.radians(20.0), math.radians(10.0)  # left and down
    d.send(head_command(pan, tilt), 0)
    # the device gets one command: left is negative Sony pan, down negative Sony tilt
    p_counts = round(-20.0 * EVI_D70_PAN_COUNTS_PER_DEG)
    t_counts = round(-10.0 * EVI_D70_TILT_COUNTS_PER_DEG)
    await until(lambda: emu.position == (p_counts, t_counts), "the head at the target")
    s = await rig.state_where(
        lambda s: abs(s.pan - pan) < 0.001 and abs(s.tilt - tilt) < 0.001, "the target"
    )
    assert s.fault == ""
    assert emu.commands == [(p_counts, t_counts)]
    info = d.info()
    assert info["sent"] == 1
    assert info["malformed"] == info["timeouts"] == info["errors"] == 0
    assert int(info["replies"]) > 5

    # the same target again is not written again; a new one is
    d.send(head_command(pan, tilt), 0)
    d.send(head_command(-pan, -tilt), 0)
    mark = len(rig.states)
    await rig.state_where(lambda s: s.pan < -0.3 and s.tilt < -0.15, "the mirrored target")
    assert emu.commands == [(p_counts, t_counts), (-p_counts, -t_counts)]
    # rates come from successive positions: moving right (negative pan) while it turns
    assert all(math.isfinite(s.pan_rate) and math.isfinite(s.tilt_rate) for s in rig.states)
    turning = [s for s in rig.states[mark:] if -pan + 0.01 < s.pan < pan - 0.01]
    assert turning
    assert all(s.pan_rate < 0 for s in turning)


@pytest.mark.timeout(30)
async def test_newest_target_wins_and_non_finite_is_ignored(rig: Rig) -> None:
    d, emu = rig.driver, rig.emu
    for k in range(1, 6):
        d.send(
            head_command(math.radians(k), 0.0), 0
        )  # all before the task runs: only the last counts
    d.send(head_command(math.nan, 0.0), 0)
    d.send(head_command(0.0, math.inf), 0)
    await rig.state_where(lambda s: abs(s.pan - math.radians(5)) < 0.005, "the newest target")
    assert emu.commands == [(round(-5 * EVI_D70_PAN_COUNTS_PER_DEG), 0)]


# --------------------------------------------------------------------------- faults


@pytest.mark.timeout(30)
async def test_garbage_is_counted_and_never_moves_the_head(rig: Rig) -> None:
    d, emu = rig.driver, rig.emu
    d.send(head_command(math.radians(5.0), 0.0), 0)
    await rig.state_where(lambda s: abs(s.pan - math.radians(5.0)) < 0.005, "the target")
    asked = emu.commands
    assert len(asked) == 1
    # garbage before every reply, and unsolicited bytes that look like replies
    emu.garbage = H("12 34 FF 56")
    emu.send_garbage(H("90 50 07 0F 0F 0F 00 00 FF"))  # a wrong-length "position"
    emu.send_garbage(H("90 50 01 02 03 04 05 06 07 08 09 FF"))
    await until(lambda: int(d.info()["malformed"]) >= 10, "malformed replies counted")
    s = await rig.state_where(lambda s: True, "a state")
    assert abs(s.pan - math.radians(5.0)) < 0.005
    assert s.fault == ""
    emu.garbage = None
    assert emu.commands == asked  # no position command the bridge did not ask for
    assert emu.position == asked[0]


@pytest.mark.timeout(30)
async def test_wrong_length_replies_are_counted_not_published(rig: Rig) -> None:
    d, emu = rig.driver, rig.emu
    await rig.state_where(lambda s: s.fault == "", "a good state")
    emu.wrong_length = True
    before = d.info()["malformed"]
    await until(lambda: int(d.info()["malformed"]) >= int(before) + 3, "malformed counted")
    s = await rig.state_where(lambda s: s.fault.startswith("no valid reply"), "the fault")
    # the last good measurement, not the garbage
    assert s.pan == 0.0
    assert s.tilt == 0.0
    assert int(d.info()["timeouts"]) >= 1
    emu.wrong_length = False
    await rig.state_where(lambda s: s.fault == "", "recovery")
    assert emu.commands == []


@pytest.mark.timeout(30)
async def test_device_error_replies_are_counted_and_reported(rig: Rig) -> None:
    d, emu = rig.driver, rig.emu
    emu.error_on, emu.error_code = "command", 0x41
    d.send(head_command(0.2, 0.1), 0)
    s = await rig.state_where(lambda s: s.fault == "device error: not executable", "the error")
    assert s.pan == 0.0  # it did not move
    assert int(d.info()["errors"]) >= 1
    target = (
        angle_to_counts(0.2, EVI_D70_PAN_COUNTS_PER_DEG, -1),
        angle_to_counts(0.1, EVI_D70_TILT_COUNTS_PER_DEG, -1),
    )
    assert set(emu.commands) == {target}  # retried, but only what was asked
    emu.error_code = None
    await rig.state_where(lambda s: abs(s.pan - 0.2) < 0.005 and s.fault == "", "the retry")

    emu.error_on, emu.error_code = "inquiry", 0x02
    errors = int(d.info()["errors"])
    await rig.state_where(lambda s: s.fault == "device error: syntax", "the inquiry error")
    assert int(d.info()["errors"]) > errors
    emu.error_code = None
    await rig.state_where(lambda s: s.fault == "", "recovery")


@pytest.mark.integration  # UDP on loopback: network
@pytest.mark.timeout(30)
async def test_open_fails_on_a_silent_udp_port_and_a_missing_serial_device() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))  # nothing answers here
        port = s.getsockname()[1]
        d = ViscaDriver(link=f"udp:127.0.0.1:{port}", timeout_s=0.3)
        with pytest.raises(ConnectionError, match="sequence reset"):
            await d.open(driver_context("test.visca"))
        await d.close()
    d = ViscaDriver(link="/dev/nonexistent-visca-tty", timeout_s=0.3)
    with pytest.raises(ConnectionError):
        await d.open(driver_context("test.visca"))
    await d.close()


@pytest.mark.timeout(30)
async def test_close_holds_by_default_and_homes_when_asked(emulator: ViscaEmulator) -> None:
    d = ViscaDriver(link=emulator.link, rate_hz=50.0)
    await d.open(driver_context("test.visca"))
    d.send(head_command(0.1, 0.05), 0)
    await until(lambda: emulator.position != (0, 0) and len(emulator.commands) == 1, "move")
    await d.close()
    assert emulator.homes == 0
    d = ViscaDriver(link=emulator.link, rate_hz=50.0, on_close="home")
    await d.open(driver_context("test.visca"))
    await d.close()
    assert emulator.homes == 1
    await until(lambda: emulator.position == (0, 0), "home")
    assert len(emulator.commands) == 1
