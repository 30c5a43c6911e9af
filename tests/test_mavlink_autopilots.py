"""The MAVLink driver against autopilots written from their own sources: ArduPilot Rover
(GUIDED, EKF origin, a pilot who takes over) and PX4 (OFFBOARD: setpoints streamed
before the switch and at > 2 Hz after, its type-mask semantics, its failsafe).

The emulators (``bridges/emulators/autopilot.py``) run in this process on UDP
loopback (so those tests are ``integration``); the driver runs in-process with a
stand-in bridge, fed one command per control period as the bridge feeds it,
except in the ``damn engage`` tests, where a real bridge process is re-engaged
with the real command.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import subprocess
import sys
from collections.abc import AsyncIterator, Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from bridges.drivers.mavlink import (
    MAV_FRAME_BODY_NED,
    MAV_FRAME_LOCAL_NED,
    PX4_TYPE_MASK_VELOCITY,
    TYPE_MASK_VELOCITY_YAW_RATE,
    MavlinkDriver,
    px4_main_mode,
)
from bridges.emulators.autopilot import (
    ARDU_GUIDED,
    ARDU_MANUAL,
    PX4_OFFBOARD,
    PX4_POSCTL,
    ArduRoverEmulator,
    Px4RoverEmulator,
    RoverAutopilot,
    Setpoint,
    px4_main,
    px4_mode,
)

from damn.bridge import Limits, VehicleDriverContext
from damn.bus import Bus
from damn.clock import SystemClock
from damn.messages import DriveCommand, NodeStatus, VehicleState
from damn.node import make_node
from damn.topics import Topics
from damn.transport import MemoryNetwork, MemoryTransport

from .conftest import wait_for
from .harness import open_cluster
from .test_bridge import bridge_info, drive_forever

common = pytest.importorskip("pymavlink.dialects.v20.common")

ROOT = Path(__file__).resolve().parent.parent
PERIOD = 0.05


# =========================================================================== unit


def test_type_masks_against_mavlinks_enum() -> None:
    m = common
    pos = m.POSITION_TARGET_TYPEMASK_X_IGNORE | m.POSITION_TARGET_TYPEMASK_Y_IGNORE
    pos |= m.POSITION_TARGET_TYPEMASK_Z_IGNORE
    acc = m.POSITION_TARGET_TYPEMASK_AX_IGNORE | m.POSITION_TARGET_TYPEMASK_AY_IGNORE
    acc |= m.POSITION_TARGET_TYPEMASK_AZ_IGNORE
    # PX4: velocity is "only vx, vy, vz" (all three used); yaw ignored, yaw rate given
    assert pos | acc | m.POSITION_TARGET_TYPEMASK_YAW_IGNORE == PX4_TYPE_MASK_VELOCITY
    # ArduPilot Rover: vz ignored too (Rover reads velocity from vx, vy only)
    assert (
        pos | acc | m.POSITION_TARGET_TYPEMASK_VZ_IGNORE | m.POSITION_TARGET_TYPEMASK_YAW_IGNORE
    ) == TYPE_MASK_VELOCITY_YAW_RATE
    assert px4_main_mode(px4_mode(PX4_OFFBOARD)) == px4_main(px4_mode(6)) == 6
    assert px4_mode(4, 3) == (4 << 16) | (3 << 24)


@pytest.mark.parametrize(
    ("params", "match"),
    [
        ({"autopilot": "inav"}, "autopilot must be"),
        ({"reengage": "always"}, "reengage must be"),
        ({"heartbeat_hz": 0}, "heartbeat_hz must be > 0"),
        ({"origin_timeout_s": -1}, "origin_timeout_s"),
        ({"max_heading_lead": 2.0}, "max_heading_lead"),
    ],
)
def test_bad_configuration_names_the_parameter(params: dict[str, Any], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        MavlinkDriver(**params)


def test_px4_needs_more_than_2_hz_from_the_bridge() -> None:
    params = {"driver": "mavlink", "autopilot": "px4", "rate_hz": 2}
    with pytest.raises(ValueError, match=r"rate_hz must be > 2 with autopilot='px4'"):
        make_node("bridges.vehicle:VehicleBridge", "b", params)
    make_node("bridges.vehicle:VehicleBridge", "b", {**params, "rate_hz": 5})
    make_node("bridges.vehicle:VehicleBridge", "b", {"driver": "mavlink", "rate_hz": 1})


# =========================================================================== in-process rig


def driver_context() -> VehicleDriverContext:
    """What the driver reads of its bridge: a clock, the limits, the rate, the hand-over
    flag, and a bus (in memory) for its re-engagement queryable."""
    return VehicleDriverContext(
        name="bridge",
        log=logging.getLogger("test.mavlink"),
        clock=SystemClock(),
        bus=Bus(MemoryTransport(MemoryNetwork())),
        topics=Topics("t"),
        role="bridge",
        limits=Limits(max_accel=1.0),
        rate_hz=1.0 / PERIOD,
        status=lambda: NodeStatus(name="bridge", role="bridge", host="test", pid=0, started_ns=0),
    )


class Driving:
    """The driver under test, fed ``command`` every period as a bridge would feed it."""

    def __init__(self, emu: RoverAutopilot, **params: Any) -> None:
        self.emu = emu
        params.setdefault("retry_s", 0.5)
        self.drv = MavlinkDriver(connection=emu.connection, heartbeat_hz=5.0, **params)
        self.bridge = driver_context()
        self.command: tuple[float, float] | None = (0.0, 0.0)  # None: the bridge stalls
        self.states: list[VehicleState] = []

    async def cycle(self) -> None:
        while True:
            if self.command is not None:
                k, v = self.command
                now = self.bridge.clock.now_ns()
                cmd = DriveCommand(source="arb", seq=1, stamp_ns=now, curvature=k, speed=v)
                self.drv.send(cmd, now)
            st = self.drv.poll_state()
            if st is not None:
                self.states.append(st)
            await asyncio.sleep(PERIOD)  # the control period (the bridge's cycle)

    def since(self, mark: int) -> list[Setpoint]:
        return self.emu.setpoints[mark:]


@contextlib.asynccontextmanager
async def driving(emu: RoverAutopilot, **params: Any) -> AsyncIterator[Driving]:
    d = Driving(emu, **params)
    await d.drv.open(d.bridge)
    task = asyncio.get_running_loop().create_task(d.cycle())
    try:
        yield d
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        await d.drv.close()


@contextlib.contextmanager
def emulator(emu: RoverAutopilot) -> Iterator[RoverAutopilot]:
    with emu:
        yield emu


async def until(cond: Callable[[], Any], what: str, timeout: float = 15.0) -> Any:
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout
    while True:
        value = cond()
        if value:
            return value
        if loop.time() > end:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.01)


def moving(s: Setpoint) -> bool:
    return s.accepted and not s.why and s.vx > 0.99


def zeros(sps: list[Setpoint]) -> bool:
    return all(s.vx == 0.0 and s.vy == 0.0 and s.yaw_rate == 0.0 for s in sps)


def mode_requests(emu: RoverAutopilot, after: float = 0.0) -> list[dict[str, Any]]:
    return [
        e for e in emu.events if e["msg"] == "command" and e["command"] == 176 and e["t"] > after
    ]


# =========================================================================== ArduPilot


@pytest.mark.integration  # UDP on loopback to the in-process emulator
async def test_ardupilot_pilot_takeover_holds_the_rover_until_engaged() -> None:
    with emulator(ArduRoverEmulator(heartbeat_hz=10.0)) as emu:
        async with driving(emu, arm=True) as d:
            d.command = (0.2, 1.0)
            await until(lambda: any(moving(s) for s in emu.setpoints), "moving setpoints")
            first = next(s for s in emu.setpoints if s.accepted and not s.why and s.vx > 0)
            assert first.vx < 0.2  # from a standstill: capped at max_accel x time allowed
            sp = next(s for s in emu.setpoints if moving(s))
            assert (sp.frame, sp.type_mask) == (MAV_FRAME_BODY_NED, TYPE_MASK_VELOCITY_YAW_RATE)
            assert sp.yaw_rate == pytest.approx(-0.2 * sp.vx)  # NED: a left turn is negative
            assert emu.mode == ARDU_GUIDED
            assert emu.armed
            # nothing moving reached it before it was in GUIDED and armed
            assert zeros([s for s in emu.setpoints if not s.armed or s.mode != ARDU_GUIDED])
            await until(lambda: emu.state()["v"] > 0.5, "the rover driving")

            # The pilot flips to MANUAL: the driver disengages and forces nothing back.
            emu.pilot_mode(ARDU_MANUAL)
            t_takeover = emu.events[-1]["t"]
            await until(lambda: not d.drv.engaged, "the takeover seen")
            assert d.drv.takeovers == 1
            assert "pilot took over" in d.drv.info()["hold"]
            mark = len(emu.setpoints)
            await until(lambda: len(d.since(mark)) >= 10, "setpoints after the takeover")
            assert zeros(d.since(mark))
            assert emu.mode == ARDU_MANUAL
            assert not mode_requests(emu, t_takeover)

            # The pilot goes back to GUIDED: still only stops, the rover stays put.
            emu.pilot_mode(ARDU_GUIDED)
            mark = len(emu.setpoints)
            await until(
                lambda: sum(1 for s in d.since(mark) if s.mode == ARDU_GUIDED) >= 20,
                "setpoints in GUIDED after the pilot's return",
            )
            assert zeros(d.since(mark))
            assert emu.state()["v"] == 0.0
            assert d.drv.info()["moving_allowed"] == "0"

            # An explicit engagement: motion resumes, ramped from a standstill.
            d.drv.engage("test")
            mark = len(emu.setpoints)
            await until(lambda: any(moving(s) for s in d.since(mark)), "moving after engage")
            resumed = next(s for s in d.since(mark) if s.vx > 0)
            assert resumed.vx < 0.2
            assert d.drv.info()["engaged"] == "1"
            assert d.drv.engagements == 1

            # A disarm by the pilot is a takeover too.
            emu.pilot_disarm()
            await until(lambda: not d.drv.engaged, "the disarm seen")
            mark = len(emu.setpoints)
            await until(lambda: len(d.since(mark)) >= 10, "setpoints after the disarm")
            assert zeros(d.since(mark))
            assert d.drv.takeovers == 2
            assert "disarmed" in d.drv.info()["hold"]


@pytest.mark.integration  # UDP on loopback to the in-process emulator
async def test_ardupilot_reengage_on_guided_is_a_deployment_option() -> None:
    with emulator(ArduRoverEmulator(heartbeat_hz=10.0)) as emu:
        async with driving(emu, arm=True, reengage="guided") as d:
            d.command = (0.0, 1.0)
            await until(lambda: any(moving(s) for s in emu.setpoints), "moving setpoints")
            emu.pilot_mode(ARDU_MANUAL)
            await until(lambda: not d.drv.engaged, "the takeover seen")
            mark = len(emu.setpoints)
            await until(lambda: len(d.since(mark)) >= 10, "setpoints after the takeover")
            assert zeros(d.since(mark))
            emu.pilot_mode(ARDU_GUIDED)  # the pilot's own re-engagement
            mark = len(emu.setpoints)
            await until(lambda: any(moving(s) for s in d.since(mark)), "moving again")
            assert d.drv.engaged
            assert d.drv.engagements == 1


@pytest.mark.integration  # UDP on loopback to the in-process emulator
async def test_ardupilot_without_ekf_origin_warns_and_drives_once_it_has_one(
    caplog: pytest.LogCaptureFixture,
) -> None:
    caplog.set_level(logging.INFO, logger="damn.bridge.mavlink")
    with emulator(ArduRoverEmulator(heartbeat_hz=10.0, origin=False)) as emu:
        async with driving(emu, arm=True, origin_timeout_s=0.5) as d:
            d.command = (0.0, 1.0)
            await until(
                lambda: "no EKF origin" in caplog.text, "the driver's warning about the origin"
            )
            sent = [s for s in emu.setpoints if s.vx > 0]
            assert sent
            assert all(not s.accepted and s.why == "no EKF origin" for s in sent)
            assert d.drv.info()["ekf_origin"] == "unknown"
            assert emu.state()["v"] == 0.0
            emu.set_origin()
            await until(lambda: d.drv.ekf_origin is not None, "the origin learnt")
            await until(lambda: emu.state()["v"] > 0.5, "the rover driving")
            assert d.drv.info()["ekf_origin"] == "set"


@pytest.mark.integration  # UDP on loopback to the in-process emulator
async def test_a_mismatched_autopilot_never_gets_moving_setpoints(
    caplog: pytest.LogCaptureFixture,
) -> None:
    with emulator(ArduRoverEmulator(heartbeat_hz=10.0)) as emu:
        async with driving(emu, autopilot="px4", arm=True) as d:
            d.command = (0.0, 1.0)
            await until(lambda: len(emu.setpoints) >= 20, "setpoints")
            assert zeros(emu.setpoints)
            assert "not px4" in caplog.text
            assert d.drv.info()["moving_allowed"] == "0"


# =========================================================================== PX4


@pytest.mark.integration  # UDP on loopback to the in-process emulator
async def test_px4_offboard_streams_first_turns_left_and_respects_the_failsafe() -> None:
    with emulator(Px4RoverEmulator(heartbeat_hz=10.0)) as emu:
        async with driving(emu, autopilot="px4", arm=True) as d:
            d.command = (0.2, 1.0)
            await until(lambda: px4_main(emu.mode) == PX4_OFFBOARD and emu.armed, "OFFBOARD")
            switch = next(e for e in emu.events if e["msg"] == "mode")
            assert switch["how"] == "MAV_CMD_DO_SET_MODE"
            assert not [e for e in emu.events if e["msg"] == "mode_refused"]
            streamed = [s for s in emu.setpoints if s.t < switch["t"]]
            assert len(streamed) >= 1.0 / PERIOD  # more than a second of setpoints first
            assert zeros(streamed)
            assert all(s.accepted for s in streamed)
            assert all(
                (s.frame, s.type_mask) == (MAV_FRAME_LOCAL_NED, PX4_TYPE_MASK_VELOCITY)
                for s in emu.setpoints
            )
            # Driving: PX4 steers toward the velocity; the driver turns it at v * curvature.
            await until(lambda: len(d.states) > 0 and d.states[-1].speed > 0.9, "driving")
            t0 = d.states[-1].pose.theta
            await until(
                lambda: (
                    math.isclose(d.states[-1].curvature, 0.2, abs_tol=0.03)
                    and d.states[-1].pose.theta - t0 > 0.3
                ),
                "a steady left turn at curvature 0.2",
            )
            assert all(s.vz == 0.0 for s in emu.setpoints)
            assert not [e for e in emu.events if e["msg"] == "offboard_lost"]  # > 2 Hz
            # A stop command: zero velocity, the rover stops.
            d.command = (0.2, 0.0)
            await until(lambda: emu.state()["v"] == 0.0, "the rover stopped")
            # The bridge stalls: PX4 fails safe to Hold, and the driver takes that as a
            # takeover: when commands come again it sends stops only, until engaged.
            d.command = None
            await until(
                lambda: any(e["msg"] == "offboard_lost" for e in emu.events), "the failsafe"
            )
            await until(lambda: not d.drv.engaged, "the failsafe seen as a takeover")
            d.command = (0.0, 1.0)
            mark = len(emu.setpoints)
            await until(lambda: len(d.since(mark)) >= 20, "setpoints after the failsafe")
            assert zeros(d.since(mark))
            assert px4_main(emu.mode) != PX4_OFFBOARD
            assert not mode_requests(emu, emu.events[-1]["t"])  # nothing forced back
            emu.pilot_mode(px4_mode(PX4_OFFBOARD))  # someone else selects OFFBOARD again
            mark = len(emu.setpoints)
            await until(
                lambda: sum(1 for s in d.since(mark) if px4_main(s.mode) == PX4_OFFBOARD) >= 20,
                "setpoints in OFFBOARD, not engaged",
            )
            assert zeros(d.since(mark))
            assert emu.state()["v"] == 0.0
            d.drv.engage("test")
            await until(lambda: px4_main(emu.mode) == PX4_OFFBOARD, "OFFBOARD again")
            await until(lambda: emu.state()["v"] > 0.9, "driving again")
            # a pilot in POSCTL: the stream goes on, stops only
            emu.pilot_mode(px4_mode(PX4_POSCTL))
            await until(lambda: not d.drv.engaged, "the pilot's takeover seen")
            mark = len(emu.setpoints)
            await until(lambda: len(d.since(mark)) >= 10, "setpoints after the takeover")
            assert zeros(d.since(mark))


# =========================================================================== integration


@pytest.mark.integration
async def test_damn_engage_resumes_a_bridge_after_a_pilot_takeover(
    port: int, tmp_path: Path
) -> None:
    with emulator(ArduRoverEmulator(heartbeat_hz=10.0)) as emu:
        async with open_cluster(port, tmp_path) as c:
            assert c.bus is not None
            assert c.transport is not None
            bridge = c.node(
                "bridges.vehicle:VehicleBridge",
                "bridge",
                driver="mavlink",
                connection=emu.connection,
                arm=True,
                heartbeat_hz=5.0,
            )

            def alive() -> bool:
                if bridge.proc.poll() is not None:
                    raise AssertionError(f"bridge exited:\n{bridge.output()[-3000:]}")
                return True

            def damn(*args: str) -> subprocess.CompletedProcess[str]:
                return subprocess.run(
                    [sys.executable, "-m", "damn", "--ns", c.ns, *args],
                    capture_output=True,
                    text=True,
                    env=c.env(),
                    cwd=ROOT,
                    timeout=60,
                )

            driver = asyncio.create_task(drive_forever(c.bus, c.topics.cmd("drive"), 0.0, 1.0))
            try:
                await wait_for(
                    lambda: alive() and any(moving(s) for s in emu.setpoints),
                    30,
                    "moving setpoints from the bridge",
                )
                emu.pilot_mode(ARDU_MANUAL)
                for _ in range(200):
                    info = await bridge_info(c.transport)
                    if info.get("driver.engaged") == "0":
                        break
                    await asyncio.sleep(0.05)
                assert info["driver.engaged"] == "0"
                assert info["mode"] == "driving"
                assert "pilot took over" in info["driver.hold"]
                emu.pilot_mode(ARDU_GUIDED)
                mark = len(emu.setpoints)
                await wait_for(
                    lambda: alive() and len(emu.setpoints) >= mark + 20, 20, "setpoints in GUIDED"
                )
                assert zeros(emu.setpoints[mark:])
                r = await asyncio.to_thread(damn, "engage", "bridge", "--reason", "test")
                assert r.returncode == 0, r.stdout + r.stderr
                assert r.stdout.startswith("bridge: engaged")
                mark = len(emu.setpoints)
                await wait_for(
                    lambda: alive() and any(moving(s) for s in emu.setpoints[mark:]),
                    20,
                    "moving setpoints after `damn engage`",
                )
                assert "engaged by query (cli@" in bridge.output()
            finally:
                driver.cancel()
            c.kill(bridge, 15)
            assert await asyncio.to_thread(c.reap, bridge) == 0


@pytest.mark.integration
def test_damn_engage_says_when_no_bridge_answered(port: int) -> None:
    r = subprocess.run(
        [
            *(sys.executable, "-m", "damn", "--connect", f"tcp/127.0.0.1:{port}"),
            *("--no-multicast", "--ns", "nobody", "engage", "nosuch"),
        ],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=60,
    )
    assert r.returncode == 1
    assert r.stderr.strip() == "error: no MAVLink bridge 'nosuch' answered in namespace 'nobody'"
