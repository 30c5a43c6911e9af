"""What every pan-tilt head driver must do, run over every (driver, emulator) pair.

Each :class:`Pair` names a driver, the emulator it talks to (over one transport)
and the few things that differ between protocols: what the emulator records as
position commands, what it shows after a close, how silence reads in the fault.
The contract: opening moves nothing; the head points where commanded (within
``TOL``) and the driver reports it; non-finite targets are ignored; a silent
device is reported as a fault with the last angles held and nothing new
written, and the fault clears when it answers again; close stops or releases
the head, but not after a hand-over; a device that never answers fails
``open`` with a ``ConnectionError`` and ``close`` is safe after it; bad
configuration is refused with a ``ValueError`` naming the parameter, without
I/O. Protocol details (bytes, signs, counts, device errors) stay in
``test_head_<protocol>.py``. A new driver adds one :class:`Pair` here.
"""

from __future__ import annotations

import math
from collections.abc import AsyncIterator, Callable, Hashable, Iterator
from dataclasses import dataclass, field
from typing import Any

import pytest
from bridges.drivers.context import DriverContext
from bridges.drivers.flir_ptu import FlirPtuDriver
from bridges.drivers.mavlink_gimbal import FLAG_NEUTRAL, MavlinkGimbalDriver
from bridges.drivers.pelco_d import PelcoDDriver, encode_stop
from bridges.drivers.visca import ViscaDriver
from bridges.emulators.base import Emulator
from bridges.emulators.flir_ptu import FlirPtuEmulator
from bridges.emulators.mavlink_gimbal import MavlinkGimbalEmulator
from bridges.emulators.pelco_d import PelcoDEmulator
from bridges.emulators.visca import ViscaEmulator

from damn.clock import SystemClock
from damn.pantilt import HeadDriver

from .heads import Rig, driver_context, head_command, until

TOL = 0.003
"""rad: every protocol's resolution is finer (a VISCA count is 1.3 mrad)."""
TARGETS = ((0.3, 0.12), (-0.2, -0.1))
"""(pan, tilt) rad: left and down, then right and up; inside every emulator's limits."""


@dataclass(frozen=True)
class Pair:
    """A driver and the emulator it is tested on."""

    name: str
    emulator: Callable[[], Emulator]
    driver: Callable[..., Any]  # (emulator, **overrides) -> an unopened HeadDriver with info()
    written: Callable[[Any], list[Hashable]]
    """The position commands the emulator got, in order."""
    closed: Callable[[Any], bool]
    """Whether the emulator ever saw a close's stop (halt, stop, home, release)."""
    silence: str
    """How the fault starts when the device is silent."""
    open_error: str
    """What ``open`` says when the device never answers (a regex)."""
    bad: tuple[dict[str, Any], ...]
    """Configurations that must be refused (the first key names the parameter)."""
    link: str
    """A link string for construction-only tests (nothing is opened)."""
    streams: bool = False
    """The protocol repeats its setpoint (MAVLink): check distinct commands only."""
    close_params: dict[str, Any] = field(default_factory=dict)
    marks: tuple[pytest.MarkDecorator, ...] = ()


def _flir(kind: str) -> Pair:
    return Pair(
        name=f"flir-ptu/{kind}",
        emulator=lambda: FlirPtuEmulator(tcp_port=0),
        driver=lambda emu, **kw: FlirPtuDriver(
            **({"link": emu.pty_path if kind == "pty" else emu.tcp_link, "timeout_s": 0.5} | kw)
        ),
        written=lambda emu: list(emu.commands),
        closed=lambda emu: "H" in emu.received,
        silence="no reply for",
        open_error="no reply to ED",
        bad=({"pan_sign": 2}, {"poll_hz": 0.0}, {"timeout_s": -1.0}, {"link": "udp:h:1"}),
        link="/dev/ttyUSB0",
        marks=(pytest.mark.integration,) if kind == "tcp" else (),
    )


STOP = encode_stop(1)


def _pelco(kind: str) -> Pair:
    return Pair(
        name=f"pelco-d/{kind}",
        emulator=lambda: PelcoDEmulator(udp_port=0),
        driver=lambda emu, **kw: PelcoDDriver(
            **(
                {"link": emu.pty_path if kind == "pty" else emu.udp_link}
                | {"timeout_s": 0.5, "resend_s": None}
                | kw
            )
        ),
        written=lambda emu: list(emu.commands),
        closed=lambda emu: STOP in emu.frames,
        silence="no reply for",
        open_error="no position reply",
        bad=({"address": 0}, {"poll_hz": -1.0}, {"resend_s": 0.0}, {"link": "tcp:h:1"}),
        link="/dev/ttyUSB0",
        marks=(pytest.mark.integration,) if kind == "udp" else (),
    )


def _visca(kind: str) -> Pair:
    return Pair(
        name=f"visca/{kind}",
        emulator=lambda: ViscaEmulator(kind, max_counts_per_s=1500.0),
        driver=lambda emu, **kw: ViscaDriver(
            **(
                {"link": emu.link, "rate_hz": 50.0, "reply_timeout_s": 0.3}
                | {"fault_after_s": 1.0, "timeout_s": 1.0}
                | kw
            )
        ),
        written=lambda emu: list(emu.commands),
        closed=lambda emu: emu.homes > 0,
        silence="no valid reply for",
        open_error="VISCA head",
        bad=({"address": 0}, {"rate_hz": 0}, {"retries": -1}, {"link": "ttyUSB0"}),
        link="/dev/ttyUSB0",
        close_params={"on_close": "home"},
        marks=(pytest.mark.integration,) if kind == "udp" else (),
    )


MAVLINK = Pair(
    name="mavlink-gimbal/udp",
    emulator=lambda: MavlinkGimbalEmulator(max_rate=2.0, attitude_hz=20.0),
    driver=lambda emu, **kw: MavlinkGimbalDriver(
        **({"link": emu.link, "rate_hz": 20.0, "fault_after_s": 1.0, "timeout_s": 1.0} | kw)
    ),
    written=lambda emu: [(round(x.pitch, 6), round(x.yaw, 6)) for x in emu.setpoints],
    closed=lambda emu: (  # control released, after a NEUTRAL setpoint
        emu.primary == (0, 0) or any(x.flags == FLAG_NEUTRAL for x in emu.setpoints)
    ),
    silence="no valid attitude for",
    open_error="no gimbal manager heartbeat",
    bad=({"rate_hz": 0.0}, {"source_system": 0}, {"on_close": "park"}, {"link": "/dev/tty0"}),
    link="udp:127.0.0.1:14550",
    streams=True,
    close_params={"on_close": "neutral"},
    marks=(pytest.mark.integration,),
)

PAIRS = (_flir("pty"), _flir("tcp"), _pelco("pty"), _pelco("udp"))
PAIRS += (_visca("pty"), _visca("udp"), MAVLINK)


@pytest.fixture(params=[pytest.param(p, id=p.name, marks=p.marks) for p in PAIRS])
def pair(request: pytest.FixtureRequest) -> Pair:
    found: Pair = request.param
    return found


@pytest.fixture
def emu(pair: Pair) -> Iterator[Any]:
    with pair.emulator() as e:
        yield e


@pytest.fixture
async def rig(pair: Pair, emu: Any) -> AsyncIterator[Rig]:
    driver = pair.driver(emu)
    await driver.open(driver_context(f"test.contract.{pair.name}"))
    try:
        yield Rig(emu, driver)
    finally:
        await driver.close()


def near(a: float, b: float) -> bool:
    return abs(math.remainder(a - b, math.tau)) <= TOL


def unchanged(pair: Pair, before: list[Hashable], after: list[Hashable]) -> bool:
    """Nothing written since ``before`` (a streaming protocol: nothing new)."""
    return set(after) == set(before) if pair.streams else after == before


# --------------------------------------------------------------------------- no I/O


def test_configuration_is_checked_without_io(pair: Pair) -> None:
    for bad in pair.bad:
        name = next(iter(bad))
        with pytest.raises(ValueError, match=name):
            pair.driver(_NoEmulator(pair.link), **bad)
    drv = pair.driver(_NoEmulator(pair.link))  # configuration only: nothing opened
    assert isinstance(drv, HeadDriver)


class _NoEmulator:
    """Stands in for an emulator where a driver is only constructed (its link string)."""

    def __init__(self, link: str) -> None:
        self.link = self.pty_path = self.tcp_link = self.udp_link = link


async def test_close_is_safe_without_open(pair: Pair) -> None:
    drv = pair.driver(_NoEmulator(pair.link))
    await drv.close()
    assert drv.poll_state() is None


def test_context_of_a_bridge_keeps_what_drivers_use() -> None:
    class Bridge:
        name = "head_bridge"
        log = driver_context().log
        clock = SystemClock()
        handed_over = False

    bridge = Bridge()
    ctx = DriverContext.of(bridge)
    assert (ctx.name, ctx.log, ctx.clock) == ("head_bridge", bridge.log, bridge.clock)
    assert not ctx.handed_over()
    bridge.handed_over = True  # read when a driver closes, not when it opened
    assert ctx.handed_over()
    assert DriverContext.of(ctx) is ctx


# --------------------------------------------------------------------------- on the emulator


@pytest.mark.timeout(30)
async def test_points_where_commanded_and_reports_it(pair: Pair, rig: Rig) -> None:
    drv, emu = rig.driver, rig.emu
    first = await rig.state_where(lambda s: True, "a first state")
    assert first.fault == ""
    assert pair.written(emu) == []  # opening moves nothing
    for pan, tilt in TARGETS:
        drv.send(head_command(pan, tilt), 0)
        s = await rig.state_where(
            lambda s, p=pan, t=tilt: near(s.pan, p) and near(s.tilt, t) and s.fault == "",
            f"the head at ({pan}, {tilt})",
        )
        s.check()  # finite, a valid HeadState
        assert s.stamp_ns > 0
    assert all(math.isfinite(s.pan_rate) and math.isfinite(s.tilt_rate) for s in rig.states)
    info = drv.info()
    assert info["timeouts"] == info["errors"] == 0
    assert int(info["sent"]) >= len(TARGETS)


@pytest.mark.timeout(30)
async def test_non_finite_targets_are_ignored(pair: Pair, rig: Rig) -> None:
    drv, emu = rig.driver, rig.emu
    pan, tilt = TARGETS[0]
    drv.send(head_command(pan, tilt), 0)
    drv.send(head_command(math.nan, 0.0), 0)
    drv.send(head_command(0.0, math.inf), 0)
    await rig.state_where(lambda s: near(s.pan, pan) and near(s.tilt, tilt), "the target")
    asked = pair.written(emu)
    drv.send(head_command(-math.inf, math.nan), 0)
    mark = len(rig.states)
    await until(lambda: rig.poll() and len(rig.states) >= mark + 3, "three more states")
    assert unchanged(pair, asked, pair.written(emu))
    assert near(rig.states[-1].pan, pan)


@pytest.mark.timeout(30)
async def test_silence_is_a_fault_with_the_last_angles_held_then_clears(
    pair: Pair, rig: Rig
) -> None:
    drv, emu = rig.driver, rig.emu
    pan, tilt = TARGETS[1]
    drv.send(head_command(pan, tilt), 0)
    await rig.state_where(lambda s: near(s.pan, pan) and near(s.tilt, tilt), "the target")
    asked = pair.written(emu)
    emu.mute = True
    s = await rig.state_where(lambda s: s.fault.startswith(pair.silence), "the silence fault")
    assert near(s.pan, pan)  # the last measured angles, no rates
    assert near(s.tilt, tilt)
    assert (s.pan_rate, s.tilt_rate) == (0.0, 0.0)
    await until(lambda: int(drv.info()["timeouts"]) >= 1, "a timeout counted")
    assert str(drv.info()["fault"]).startswith(pair.silence)
    emu.mute = False
    await rig.state_where(lambda s: s.fault == "" and near(s.pan, pan), "the fault to clear")
    assert unchanged(pair, asked, pair.written(emu))  # silence never writes


@pytest.mark.timeout(30)
async def test_close_stops_the_head_unless_handed_over(pair: Pair, emu: Any) -> None:
    for handed_over, (pan, tilt) in zip((True, False), TARGETS, strict=True):
        drv = pair.driver(emu, **pair.close_params)
        await drv.open(driver_context("test.contract", handed_over=lambda h=handed_over: h))
        rig = Rig(emu, drv)
        await rig.state_where(lambda s: True, "a first state")
        # this open went through after the handed-over close: that close sent nothing
        assert not pair.closed(emu)
        drv.send(head_command(pan, tilt), 0)
        await rig.state_where(lambda s, p=pan: near(s.pan, p), "the target")
        await drv.close()
    await until(lambda: pair.closed(emu), "the stop of the last close")


@pytest.mark.timeout(30)
async def test_open_fails_when_the_device_never_answers(pair: Pair, emu: Any) -> None:
    emu.mute = True
    drv = pair.driver(emu, timeout_s=0.3)
    with pytest.raises(ConnectionError, match=pair.open_error):
        await drv.open(driver_context("test.contract"))
    await drv.close()  # safe after a failed open
    assert pair.written(emu) == []
