"""The FLIR PTU driver: its codec byte for byte, and the driver against the emulator.

The emulator (:mod:`bridges.emulators.flir_ptu`) runs in a thread on a real pty
and on TCP 127.0.0.1. Tests wait on conditions with a deadline, never on a
fixed sleep. The emulator's PTU counts pan positive LEFT and tilt positive UP
(an upright PTU), so with the driver's defaults (``pan_sign=+1``,
``tilt_sign=-1``) a damn target of pan +20 deg (left) and tilt +10 deg (down)
is PTU pan +778 counts and PTU tilt -778 counts.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import re
import subprocess
import sys
from collections.abc import AsyncIterator, Iterator
from pathlib import Path

import pytest
from bridges.drivers.flir_ptu import (
    FlirPtuDriver,
    Reply,
    angle_to_counts,
    counts_to_angle,
    decode_line,
    encode_command,
    reply_number,
)
from bridges.emulators.flir_ptu import FlirPtuEmulator
from hypothesis import given
from hypothesis import strategies as st

from .conftest import free_port
from .heads import States, driver_context, head_command, until

ROOT = Path(__file__).resolve().parent.parent
PAN_RES = 92.5714  # arc-seconds per count (the emulator's default, a D46's 1/14 step)
TILT_RES = 46.2857
BANNER = [
    "Pan-Tilt Controller v3.0.4, (C)1993-2006 FLIR",
    "independent (default) speed control mode",
]


@pytest.fixture
def emu() -> Iterator[FlirPtuEmulator]:
    with FlirPtuEmulator(tcp_port=0) as e:
        yield e


@contextlib.asynccontextmanager
async def opened(link: str, **params: object) -> AsyncIterator[FlirPtuDriver]:
    params.setdefault("timeout_s", 0.5)
    drv = FlirPtuDriver(link=link, **params)  # type: ignore[arg-type]
    await drv.open(driver_context("test.flir_ptu"))
    try:
        yield drv
    finally:
        await drv.close()


def near(a: float, b: float, tol: float = math.radians(0.05)) -> bool:
    return abs(a - b) <= tol


# ---------------------------------------------------------------------- codec


def test_encode_command_is_name_argument_space() -> None:
    assert encode_command("PP", 778) == b"PP778 "
    assert encode_command("TP", -778) == b"TP-778 "
    assert encode_command("PP") == b"PP "  # a query: no argument
    assert encode_command("PR") == b"PR "
    assert encode_command("H") == b"H "
    assert encode_command("PS", 1000) == b"PS1000 "
    with pytest.raises(ValueError, match="command name"):
        encode_command("pp", 1)
    with pytest.raises(ValueError, match="command name"):
        encode_command("PP 1")


@pytest.mark.parametrize(
    ("line", "pending", "expected"),
    [
        (b"*", "PP778", Reply(True, "")),
        (b"* 92.5714", "PR", Reply(True, "92.5714")),
        (b"* -778", "TP", Reply(True, "-778")),
        (b"*  Current Pan position is 12 ", "PP", Reply(True, "Current Pan position is 12")),
        (
            b"! Maximum allowable Pan position is 3090",
            "PP4000",
            Reply(False, "Maximum allowable Pan position is 3090"),
        ),
        (b"ED * Echoing OFF", "ED", Reply(True, "Echoing OFF")),  # echo of the command first
        (b"E * Echoing ON", "EE", Reply(True, "Echoing ON")),
        (b"PP778 *", "PP778", Reply(True, "")),
        (b"Pan-Tilt Controller v3.0.4, (C)1993-2006 FLIR", "ED", None),  # a banner
        (b"independent (default) speed control mode", "ED", None),
        (b"XY * 12", "PP", None),  # text before the mark that is not the echo
        (b"\x8f\xfe#%\x00&", "PP", None),  # not ASCII
        (b"* 1\x002", "PP", None),  # a control byte
        (b"", "PP", None),
    ],
)
def test_decode_line(line: bytes, pending: str, expected: Reply | None) -> None:
    assert decode_line(line, pending) == expected


def test_reply_number_terse_and_verbose() -> None:
    assert reply_number(Reply(True, "92.5714")) == 92.5714
    assert reply_number(Reply(True, "-3090")) == -3090
    assert reply_number(Reply(True, "23.142857 seconds arc per position")) == 23.142857
    assert reply_number(Reply(True, "Minimum Pan position is -3090")) == -3090
    for bad in (Reply(True, ""), Reply(True, "1,2"), Reply(False, "3090"), Reply(True, "#%")):
        with pytest.raises(
            ValueError, match=re.escape(f"expected one number in reply {bad.text!r}")
        ):
            reply_number(bad)


def test_angle_counts() -> None:
    # 20 deg * 3600 / 92.5714 = 777.78 -> 778 counts; PTU pan positive = our left
    assert angle_to_counts(math.radians(20.0), PAN_RES, 1) == 778
    assert angle_to_counts(math.radians(-20.0), PAN_RES, 1) == -778
    # 10 deg down * 3600 / 46.2857 = 777.78; PTU tilt positive = up, so -778
    assert angle_to_counts(math.radians(10.0), TILT_RES, -1) == -778
    assert near(counts_to_angle(778, PAN_RES, 1), math.radians(20.0))
    assert near(counts_to_angle(-778, TILT_RES, -1), math.radians(10.0))
    assert counts_to_angle(3600, 1.0, 1) == pytest.approx(math.radians(1.0))


@given(st.binary(max_size=300), st.text(max_size=10))
def test_decode_line_never_raises(line: bytes, pending: str) -> None:
    r = decode_line(line, pending)
    assert r is None or isinstance(r, Reply)


@given(st.floats(min_value=-3.0, max_value=3.0), st.sampled_from([1, -1]))
def test_counts_round_trip_within_half_a_count(angle: float, sign: int) -> None:
    back = counts_to_angle(angle_to_counts(angle, PAN_RES, sign), PAN_RES, sign)
    assert abs(back - angle) <= math.radians(PAN_RES / 3600.0) / 2 + 1e-12


def test_parameters_are_checked_without_io() -> None:
    with pytest.raises(ValueError, match="tilt_sign"):
        FlirPtuDriver(link="/dev/ttyUSB0", tilt_sign=0)
    with pytest.raises(ValueError, match="pan_speed"):
        FlirPtuDriver(link="/dev/ttyUSB0", pan_speed=math.nan)
    with pytest.raises(ValueError, match="baudrate"):
        FlirPtuDriver(link="/dev/ttyUSB0", baudrate=0)
    with pytest.raises(ValueError, match="link"):
        FlirPtuDriver(link="udp:127.0.0.1:4000")
    with pytest.raises(ValueError, match="link"):
        FlirPtuDriver(link="ttyUSB0")
    FlirPtuDriver(link="/dev/does-not-exist")  # configuration only: nothing opened


# ---------------------------------------------------------------------- the driver on the emulator


@pytest.mark.timeout(30)
@pytest.mark.parametrize("kind", ["pty", pytest.param("tcp", marks=pytest.mark.integration)])
async def test_reaches_target_with_our_signs(emu: FlirPtuEmulator, kind: str) -> None:
    link = emu.pty_path if kind == "pty" else emu.tcp_link
    async with opened(link) as drv:
        info = drv.info()
        assert info["resolution"] == "92.5714,46.2857"
        assert info["limits"] == "-3090,3090,-907,604"
        states = States(drv)
        drv.send(
            head_command(math.radians(20.0), math.radians(10.0)), 0
        )  # 20 deg left, 10 deg down
        await until(lambda: emu.position == (778, -778), "the head to reach its target")
        await until(
            lambda: states.any(
                lambda s: near(s.pan, math.radians(20.0)) and near(s.tilt, math.radians(10.0))
            ),
            "the state to report the target",
        )
        # left positive, down positive
        assert states.last.pan > 0
        assert states.last.tilt > 0
        assert states.last.fault == ""
        assert emu.commands == ["PP778", "TP-778"]
        # a target within the same counts is not written again
        replies = int(drv.info()["replies"])
        drv.send(head_command(math.radians(20.0) + 1e-6, math.radians(10.0)), 0)
        await until(lambda: int(drv.info()["replies"]) >= replies + 6, "three more poll cycles")
        assert emu.commands == ["PP778", "TP-778"]
        assert drv.info()["sent"] == 2
        # right and up
        drv.send(head_command(math.radians(-5.0), math.radians(-3.0)), 0)
        # -5 * 3600 / 92.5714 = -194.4 -> -194; up 3 deg is PTU +3 * 3600 / 46.2857 = 233.3 -> 233
        await until(lambda: emu.position == (-194, 233), "the head to turn right and up")
        await until(
            lambda: states.any(lambda s: s.pan < 0 and s.tilt < 0 and s.pan_rate == 0.0),
            "the state to report right and up",
        )
        assert near(states.last.pan, math.radians(-5.0))
        assert near(states.last.tilt, math.radians(-3.0))
        assert drv.info()["malformed"] == 0
        assert drv.info()["timeouts"] == 0
    assert emu.received[-1] == "H"  # close halts the head
    assert emu.received[:2] == ["ED", "FT"]


@pytest.mark.timeout(30)
async def test_targets_are_clipped_to_the_device_limits(emu: FlirPtuEmulator) -> None:
    async with opened(emu.pty_path) as drv:
        # 170 deg left is beyond PX 3090 (79.5 deg); 60 deg up is PTU +4667, beyond TX 604
        drv.send(head_command(math.radians(170.0), math.radians(-60.0)), 0)
        await until(lambda: emu.position == (3090, 604), "the head at its limits")
        assert emu.commands == ["PP3090", "TP604"]
        assert drv.info()["errors"] == 0


@pytest.mark.timeout(30)
async def test_speeds_are_written_at_start_up(emu: FlirPtuEmulator) -> None:
    # 10 deg/s = 36000 arcsec/s / 92.5714 = 388.9 -> 389 counts/s
    async with opened(emu.pty_path, pan_speed=math.radians(10.0), tilt_speed=math.radians(5.0)):
        assert "PS389" in emu.received
        assert "TS389" in emu.received
        assert emu.pan_speed == 389.0


@pytest.mark.timeout(30)
@pytest.mark.parametrize("kind", ["pty", pytest.param("tcp", marks=pytest.mark.integration)])
async def test_unsolicited_start_up_text_is_skipped(kind: str) -> None:
    with FlirPtuEmulator(tcp_port=0, banner=BANNER) as emu:
        link = emu.pty_path if kind == "pty" else emu.tcp_link
        async with opened(link) as drv:
            assert drv.info()["unsolicited"] == 2
            assert drv.info()["malformed"] == 0
            assert drv.info()["resolution"] == "92.5714,46.2857"
            drv.send(head_command(math.radians(5.0), 0.0), 0)
            await until(lambda: emu.position[0] == 194, "the head to move")


@pytest.mark.timeout(30)
async def test_garbage_is_counted_and_never_moves_the_head(emu: FlirPtuEmulator) -> None:
    async with opened(emu.pty_path) as drv:
        states = States(drv)
        drv.send(head_command(math.radians(10.0), math.radians(5.0)), 0)
        await until(lambda: emu.position == (389, -389), "the head to reach its target")
        commands = emu.commands
        emu.inject(b"\x8f\xfe\x00 noise\r\n#@! ~\r\n")  # unsolicited garbage between replies
        await until(lambda: int(drv.info()["malformed"]) >= 2, "the garbage to be counted")
        emu.garble = 3  # three replies replaced by garbage
        await until(lambda: emu.garble == 0, "the garbled replies to go out")
        await until(lambda: int(drv.info()["malformed"]) >= 5, "the garbled replies counted")
        await until(
            lambda: states.any(lambda s: s.fault == "" and near(s.pan, math.radians(10.0))),
            "the driver to recover",
        )
        assert emu.commands == commands  # nothing written that was not asked for
        assert emu.position == (389, -389)
        assert drv.info()["sent"] == 2


@pytest.mark.integration  # TCP on loopback: network
@pytest.mark.timeout(30)
async def test_open_fails_when_nothing_listens() -> None:
    drv = FlirPtuDriver(link=f"tcp:127.0.0.1:{free_port()}", timeout_s=0.2)
    with pytest.raises(ConnectionError, match="cannot open"):
        await drv.open(driver_context("test.flir_ptu"))
    await drv.close()


@pytest.mark.integration  # TCP on loopback: network
@pytest.mark.timeout(30)
async def test_error_replies_are_counted_and_reported(emu: FlirPtuEmulator) -> None:
    async with opened(emu.tcp_link) as drv:
        states = States(drv)
        emu.error = "Maximum allowable Pan position is 3090"
        drv.send(head_command(math.radians(10.0), math.radians(5.0)), 0)
        await until(lambda: int(drv.info()["errors"]) >= 2, "both refusals counted")
        await until(
            lambda: states.any(lambda s: s.fault.startswith("device error: Maximum allowable")),
            "the refusal in the state's fault",
        )
        replies = int(drv.info()["replies"])
        await until(lambda: int(drv.info()["replies"]) >= replies + 6, "three more poll cycles")
        assert drv.info()["sent"] == 2  # a refused target is not retried in a loop
        assert emu.position == (0, 0)
        emu.error = None
        # a refused target is retried only once it changes (both axes were refused)
        drv.send(head_command(math.radians(11.0), math.radians(6.0)), 0)
        # 11 deg: 427.8 -> 428 counts; 6 deg down: -(466.7) -> -467
        await until(lambda: emu.position == (428, -467), "the head to move once accepted")
        await until(lambda: states.any(lambda s: s.fault == ""), "the fault to clear")


@pytest.mark.integration  # runs the emulator as a child process
@pytest.mark.timeout(30)
async def test_standalone_emulator_prints_where_it_listens() -> None:
    port = free_port()
    proc = subprocess.Popen(  # noqa: ASYNC220  Popen returns once the child is started; the test drives its sync handle (poll, wait, kill)
        [sys.executable, "-m", "bridges.emulators.flir_ptu", "--tcp-port", str(port)],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
    )
    try:
        assert proc.stdout is not None
        line = (await asyncio.to_thread(proc.stdout.readline)).decode()
        assert f"tcp:127.0.0.1:{port}" in line
        async with opened(f"tcp:127.0.0.1:{port}") as drv:
            assert drv.info()["limits"] == "-3090,3090,-907,604"
    finally:
        proc.kill()
        proc.wait(10)
        if proc.stdout is not None:
            proc.stdout.close()
