"""The Pelco-D driver: its codec byte for byte, and the driver against the emulator.

The emulator (:mod:`bridges.emulators.pelco_d`) runs in a thread on a real pty
and on UDP 127.0.0.1; its head counts pan clockwise seen from above
(``pan_cw``) and reports tilt in physical degrees, positive down
(``tilt_down``). damn's pan is positive LEFT, so 30 deg left is 330 deg
clockwise. Tests wait on conditions with a deadline, never on a fixed sleep.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import AsyncIterator, Iterator

import pytest
from bridges.drivers.pelco_d import (
    Ack,
    Frame,
    FrameDecoder,
    PelcoDDriver,
    checksum,
    decode_frame,
    encode_frame,
    encode_query_pan,
    encode_query_tilt,
    encode_set_pan,
    encode_set_tilt,
    encode_stop,
    pan_to_wire,
    tilt_to_wire,
    wire_to_pan,
    wire_to_tilt,
)
from bridges.emulators.pelco_d import PelcoDEmulator
from hypothesis import given
from hypothesis import strategies as st

from .conftest import free_port
from .heads import States, driver_context, head_command, until

PAN_REPLY_90 = bytes.fromhex("FF 01 00 59 23 28 A5")  # 01+00+59+23+28 = 0xA5


@pytest.fixture
def emu() -> Iterator[PelcoDEmulator]:
    with PelcoDEmulator(udp_port=0) as e:
        yield e


@contextlib.asynccontextmanager
async def opened(link: str, **params: object) -> AsyncIterator[PelcoDDriver]:
    params.setdefault("timeout_s", 0.5)
    params.setdefault("resend_s", None)
    drv = PelcoDDriver(link=link, **params)  # type: ignore[arg-type]
    await drv.open(driver_context("test.pelco_d"))
    try:
        yield drv
    finally:
        await drv.close()


def near(a: float, b: float, tol: float = math.radians(0.02)) -> bool:
    return abs(math.remainder(a - b, math.tau)) <= tol


def near_deg(a: float, b: float, tol: float = 0.02) -> bool:
    return abs((a - b + 180.0) % 360.0 - 180.0) <= tol


# ---------------------------------------------------------------------- codec


def test_frames_byte_exact() -> None:
    # pan to 90.00 deg (9000 = 0x2328) at address 1: 01+00+4B+23+28 = 0x97
    assert encode_set_pan(1, 9000) == bytes.fromhex("FF 01 00 4B 23 28 97")
    # tilt to 20.00 deg (2000 = 0x07D0): 01+00+4D+07+D0 = 0x125 -> 0x25
    assert encode_set_tilt(1, 2000) == bytes.fromhex("FF 01 00 4D 07 D0 25")
    # pan to 359.99 deg (35999 = 0x8C9F) at address 0x20: 20+4B+8C+9F = 0x196 -> 0x96
    assert encode_set_pan(0x20, 35999) == bytes.fromhex("FF 20 00 4B 8C 9F 96")
    # queries: 01+51 = 0x52, 01+53 = 0x54
    assert encode_query_pan(1) == bytes.fromhex("FF 01 00 51 00 00 52")
    assert encode_query_tilt(1) == bytes.fromhex("FF 01 00 53 00 00 54")
    # stop: all zero, checksum = the address
    assert encode_stop(1) == bytes.fromhex("FF 01 00 00 00 00 01")
    assert encode_stop(255) == bytes.fromhex("FF FF 00 00 00 00 FF")
    assert checksum(bytes.fromhex("01 00 4B 23 28")) == 0x97
    assert encode_frame(5, 0x12, 0x34, 0x56, 0x78) == bytes.fromhex("FF 05 12 34 56 78 19")
    # 05+12+34+56+78 = 0x119 -> 0x19
    for bad in (-1, 36000):
        with pytest.raises(ValueError, match="value"):
            encode_set_pan(1, bad)
    for bad_address in (0, 256):
        with pytest.raises(ValueError, match="address"):
            encode_query_pan(bad_address)


def test_decode_frame_checks_sync_and_checksum() -> None:
    f = decode_frame(PAN_REPLY_90)
    assert f == Frame(1, 0, 0x59, 0x23, 0x28)
    assert f.value == 9000
    with pytest.raises(ValueError, match="checksum"):
        decode_frame(bytes.fromhex("FF 01 00 59 23 28 A6"))
    with pytest.raises(ValueError, match="sync"):
        decode_frame(bytes.fromhex("FE 01 00 59 23 28 A5"))
    with pytest.raises(ValueError, match="7 bytes"):
        decode_frame(PAN_REPLY_90[:6])


def test_angles_on_the_wire() -> None:
    # clockwise heads: 90 deg right (our -90) is 9000, 30 deg left is 330 deg = 33000
    assert pan_to_wire(math.radians(-90.0)) == 9000
    assert pan_to_wire(math.radians(30.0)) == 33000
    assert pan_to_wire(math.radians(30.0), clockwise=False) == 3000
    assert pan_to_wire(0.0) == 0
    assert near(wire_to_pan(33000), math.radians(30.0))
    assert near(wire_to_pan(9000), math.radians(-90.0))
    assert near(wire_to_pan(3000, clockwise=False), math.radians(30.0))
    # down_positive: 20 deg down = 2000, 10 deg up = 36000 - 1000 = 35000
    assert tilt_to_wire(math.radians(20.0), "down_positive") == 2000
    assert tilt_to_wire(math.radians(-10.0), "down_positive") == 35000
    # up_positive: 20 deg down = 36000 - 2000 = 34000, 10 deg up = 1000
    assert tilt_to_wire(math.radians(20.0), "up_positive") == 34000
    assert tilt_to_wire(math.radians(-10.0), "up_positive") == 1000
    assert near(wire_to_tilt(35000, "down_positive"), math.radians(-10.0))
    assert near(wire_to_tilt(34000, "up_positive"), math.radians(20.0))
    assert near(wire_to_tilt(1000, "up_positive"), math.radians(-10.0))


@given(
    st.floats(min_value=-math.pi, max_value=math.pi),
    st.booleans(),
    st.sampled_from(["down_positive", "up_positive"]),
)
def test_wire_round_trip_within_half_a_hundredth(angle: float, cw: bool, enc: str) -> None:
    tol = math.radians(0.005) + 1e-12
    assert 0 <= pan_to_wire(angle, cw) < 36000
    assert abs(math.remainder(wire_to_pan(pan_to_wire(angle, cw), cw) - angle, math.tau)) <= tol
    t = angle / 2  # tilts within +-90 deg
    assert abs(wire_to_tilt(tilt_to_wire(t, enc), enc) - t) <= tol  # type: ignore[arg-type]


def test_decoder_frames_acks_garbage_and_splits() -> None:
    d = FrameDecoder()
    ack = bytes.fromhex("FF 01 00 01")  # general reply, alarm 0: checksum 01+00
    assert d.feed(b"\x00\x13garbage" + PAN_REPLY_90 + ack) == [
        Frame(1, 0, 0x59, 0x23, 0x28),
        Ack(1, 0),
    ]
    assert d.malformed == 1
    assert d.garbage_bytes == 9
    # a frame split over reads
    assert d.feed(PAN_REPLY_90[:3]) == []
    assert d.feed(PAN_REPLY_90[3:5]) == []
    assert d.feed(PAN_REPLY_90[5:]) == [Frame(1, 0, 0x59, 0x23, 0x28)]
    # a bad checksum is skipped, the next good frame found
    bad = bytes.fromhex("FF 01 00 59 23 28 A6")
    assert d.feed(bad + PAN_REPLY_90) == [Frame(1, 0, 0x59, 0x23, 0x28)]
    assert d.malformed == 2
    # a lone ack is delivered at once (it cannot be the start of an answer)
    assert d.feed(ack) == [Ack(1, 0)]
    assert d.buf == bytearray()


@given(st.binary(max_size=200), st.integers(min_value=0, max_value=7))
def test_decoder_never_raises_and_finds_a_frame_after_garbage(garbage: bytes, cut: int) -> None:
    d = FrameDecoder()
    d.feed(garbage)  # anything at all
    clean = garbage.replace(b"\xff", b"")
    d2 = FrameDecoder()
    items = d2.feed(clean + PAN_REPLY_90[:cut]) + d2.feed(PAN_REPLY_90[cut:])
    assert items[-1:] == [Frame(1, 0, 0x59, 0x23, 0x28)]
    assert d2.malformed == (1 if clean else 0)


def test_parameters_are_checked_without_io() -> None:
    with pytest.raises(ValueError, match="address"):
        PelcoDDriver(link="/dev/ttyUSB0", address=256)
    with pytest.raises(ValueError, match="tilt_encoding"):
        PelcoDDriver(link="/dev/ttyUSB0", tilt_encoding="wrap_36000")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="timeout_s"):
        PelcoDDriver(link="/dev/ttyUSB0", timeout_s=0.0)
    with pytest.raises(ValueError, match="baudrate"):
        PelcoDDriver(link="/dev/ttyUSB0", baudrate=-9600)
    with pytest.raises(ValueError, match="link"):
        PelcoDDriver(link="tcp:127.0.0.1:4000")
    PelcoDDriver(link="/dev/does-not-exist", baudrate=2400)  # configuration only


# ---------------------------------------------------------------------- the driver on the emulator


@pytest.mark.timeout(30)
@pytest.mark.parametrize("encoding", ["down_positive", "up_positive"])
@pytest.mark.parametrize("kind", ["pty", pytest.param("udp", marks=pytest.mark.integration)])
async def test_reaches_target_with_our_signs(kind: str, encoding: str) -> None:
    with PelcoDEmulator(udp_port=0, tilt_encoding=encoding) as emu:
        link = emu.pty_path if kind == "pty" else emu.udp_link
        async with opened(link, tilt_encoding=encoding) as drv:
            states = States(drv)
            drv.send(
                head_command(math.radians(30.0), math.radians(20.0)), 0
            )  # 30 deg left, 20 deg down
            await until(
                lambda: near_deg(emu.pan_cw, 330.0) and near_deg(emu.tilt_down, 20.0),
                "the head to look left and down",
            )
            down20 = 2000 if encoding == "down_positive" else 34000
            assert emu.commands == [("pan", 33000), ("tilt", down20)]
            await until(
                lambda: states.any(
                    lambda s: near(s.pan, math.radians(30.0)) and near(s.tilt, math.radians(20.0))
                ),
                "the state to report the target",
            )
            assert states.last.pan > 0
            assert states.last.tilt > 0
            assert states.last.fault == ""
            drv.send(
                head_command(math.radians(-45.0), math.radians(-10.0)), 0
            )  # 45 deg right, 10 deg up
            await until(
                lambda: near_deg(emu.pan_cw, 45.0) and near_deg(emu.tilt_down, -10.0),
                "the head to look right and up",
            )
            await until(
                lambda: states.any(
                    lambda s: near(s.pan, math.radians(-45.0)) and near(s.tilt, math.radians(-10.0))
                ),
                "the state to report right and up",
            )
            up10 = 35000 if encoding == "down_positive" else 1000
            assert emu.commands[2:] == [("pan", 4500), ("tilt", up10)]
            assert drv.info()["malformed"] == 0
            assert drv.info()["timeouts"] == 0
        stop = bytes.fromhex("FF 01 00 00 00 00 01")
        await until(lambda: emu.frames[-1:] == [stop], "the stop command on close")


@pytest.mark.timeout(30)
async def test_starting_position_is_read_in_our_conventions(emu: PelcoDEmulator) -> None:
    emu.set_position(pan_cw=350.0, tilt_down=-15.0)  # 10 deg left, 15 deg up
    async with opened(emu.pty_path) as drv:
        s = drv.poll_state()
        assert s is not None
        assert near(s.pan, math.radians(10.0))
        assert near(s.tilt, math.radians(-15.0))
        assert emu.commands == []  # opening moves nothing


@pytest.mark.timeout(30)
async def test_unchanged_target_is_not_rewritten_unless_resend_is_set(
    emu: PelcoDEmulator,
) -> None:
    async with opened(emu.pty_path) as drv:
        drv.send(head_command(math.radians(5.0), 0.0), 0)
        await until(lambda: len(emu.commands) == 2, "the target written")
        drv.send(head_command(math.radians(5.0) + 1e-7, 0.0), 0)  # the same hundredth of a degree
        replies = int(drv.info()["replies"])
        await until(lambda: int(drv.info()["replies"]) >= replies + 6, "three more poll cycles")
        assert emu.commands == [("pan", 35500), ("tilt", 0)]
    async with opened(emu.pty_path, resend_s=0.1) as drv:
        drv.send(head_command(math.radians(5.0), 0.0), 0)
        await until(lambda: len(emu.commands) >= 8, "periodic resends")
        assert set(emu.commands) == {("pan", 35500), ("tilt", 0)}  # only the target asked for


@pytest.mark.timeout(30)
async def test_general_replies_are_accepted_and_skipped() -> None:
    with PelcoDEmulator(ack=True) as emu:
        async with opened(emu.pty_path) as drv:
            drv.send(head_command(math.radians(-20.0), math.radians(5.0)), 0)
            await until(lambda: int(drv.info()["acks"]) >= 2, "the acks of the set commands")
            await until(lambda: near_deg(emu.pan_cw, 20.0), "the head to move")
            assert drv.info()["malformed"] == 0
            assert drv.info()["timeouts"] == 0


@pytest.mark.timeout(30)
async def test_garbage_and_bad_checksums_are_counted_and_never_move_the_head(
    emu: PelcoDEmulator,
) -> None:
    async with opened(emu.pty_path) as drv:
        states = States(drv)
        drv.send(head_command(math.radians(10.0), math.radians(5.0)), 0)
        await until(lambda: near_deg(emu.pan_cw, 350.0), "the head to reach its target")
        commands = emu.commands

        def recovered() -> bool:
            return states.any(lambda s: s.fault == "" and near(s.pan, math.radians(10.0)))

        emu.inject(bytes.fromhex("13 37 FF 01 00 59 23") + b"noise")  # a torn frame, noise
        await until(lambda: int(drv.info()["malformed"]) >= 1, "the garbage counted")
        await until(recovered, "the driver to recover from garbage")
        emu.garble = 1  # one answer replaced by garbage
        await until(lambda: int(drv.info()["malformed"]) >= 2, "the garbled answer counted")
        await until(recovered, "the driver to recover from a garbled answer")
        emu.bad_checksum = 1  # one answer with a wrong checksum
        await until(lambda: int(drv.info()["malformed"]) >= 3, "the bad checksum counted")
        await until(recovered, "the driver to recover from a bad checksum")
        emu.inject(bytes.fromhex("FF 02 00 59 23 28 A6"))  # a good frame for address 2
        await until(lambda: int(drv.info()["foreign"]) >= 1, "the other head's frame skipped")
        assert int(drv.info()["timeouts"]) >= 2  # the garbled and the bad answers
        assert emu.commands == commands  # nothing written that was not asked for
        assert near_deg(emu.pan_cw, 350.0)
        assert near_deg(emu.tilt_down, 5.0)
        assert drv.info()["sent"] == 2


@pytest.mark.timeout(30)
async def test_open_fails_when_only_another_address_answers() -> None:
    with PelcoDEmulator(address=2) as emu:
        drv = PelcoDDriver(link=emu.pty_path, address=1, timeout_s=0.2)
        with pytest.raises(ConnectionError, match="no position reply"):
            await drv.open(driver_context("test.pelco_d"))
        assert drv.info()["timeouts"] == 1
        await drv.close()  # safe after a failed open
        assert emu.commands == []


@pytest.mark.timeout(30)
async def test_open_fails_on_a_missing_device() -> None:
    drv = PelcoDDriver(link="/dev/does-not-exist-pelco", timeout_s=0.2)
    with pytest.raises(ConnectionError, match="does-not-exist-pelco"):
        await drv.open(driver_context("test.pelco_d"))
    await drv.close()


@pytest.mark.integration  # UDP on loopback: network
@pytest.mark.timeout(30)
async def test_udp_link_to_nobody_times_out() -> None:
    drv = PelcoDDriver(link=f"udp:127.0.0.1:{free_port()}", timeout_s=0.2)
    with pytest.raises(ConnectionError, match=r"no position reply|cannot open"):
        await drv.open(driver_context("test.pelco_d"))
    await drv.close()
