"""The vehicle bridge: safety logic on the memory transport with a manual clock, then
the sim, MAVLink and ROS 2 drivers against real peers in real processes over Zenoh.

Integration tests use :class:`bridges.drivers.sim.FakeHardware` (a unicycle
"controller" node on ``hw/vehicle/*``) and ``python -m bridges.mavlink_rover``
(a pymavlink rover emulator with a kinematic model).
"""

from __future__ import annotations

import asyncio
import contextlib
import importlib.util
import itertools
import math
from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
import pytest

from damn.bridge import BridgeState, Limits, VehicleBridge, VehicleDriverContext
from damn.bus import Bus
from damn.clock import NS, ManualClock
from damn.messages import Codec, DriveCommand, EStop, NodeStatus, Pose2D, VehicleState
from damn.node import make_node, serve
from damn.testing import wait_all_idle
from damn.topics import Topics
from damn.transport import MemoryNetwork, MemoryTransport

from .conftest import wait_for
from .harness import Collector, free_udp_port, open_cluster, rover_log

RATE = 20.0
PERIOD = 1.0 / RATE
T = Topics("t")


# =========================================================================== unit: pure limits


def test_limits_clip_envelopes() -> None:
    lim = Limits(max_speed=1.5, max_curvature=0.2)
    assert lim.clip(0.5, 3.0) == (0.2, 1.5)
    assert lim.clip(-0.5, -1.0) == (-0.2, 0.0)  # no reverse by default
    assert Limits(max_reverse_speed=0.5).clip(0.0, -2.0) == (0.0, -0.5)


def test_limits_rate_steps() -> None:
    lim = Limits(max_accel=1.0, max_curvature_rate=0.2)
    assert lim.decel == 2.0
    k, v = lim.step((0.0, 0.0), (0.1, 1.0), PERIOD)
    assert k == pytest.approx(0.01)
    assert v == pytest.approx(0.05)
    k, v = lim.step((0.1, 1.0), (0.1, 0.0), PERIOD)  # slowing uses max_decel
    assert v == pytest.approx(0.9)
    _, v = Limits(max_accel=1.0, max_decel=0.5).step((0.0, 1.0), (0.0, 0.0), PERIOD)
    assert v == pytest.approx(0.975)
    # reversing direction passes through zero first
    _, v = Limits(max_reverse_speed=1.0, max_accel=None).step((0.0, 0.5), (0.0, -0.5), PERIOD)
    assert v == 0.0
    assert Limits(max_accel=None, max_curvature_rate=None).step((0, 0), (0.3, 2.0), PERIOD) == (
        0.3,
        2.0,
    )


@pytest.mark.parametrize(
    "bad",
    [
        {"max_speed": -1.0},
        {"max_accel": math.nan},
        {"max_curvature": math.inf},
        {"max_curvature_rate": -0.1},
    ],
)
def test_limits_refuse_bad_values(bad: dict[str, float]) -> None:
    (field,) = bad
    with pytest.raises(ValueError, match=f"^{field} must be a finite number >= 0, got "):
        Limits(**bad)


# =========================================================================== unit: the bridge


@dataclass
class RecordingDriver:
    """Records every send; hands out queued states."""

    sends: list[tuple[int, float, float]] = field(default_factory=list)
    commands: list[DriveCommand] = field(default_factory=list)
    """Every command sent, as the driver got it."""
    states: list[VehicleState] = field(default_factory=list)
    opened: bool = False
    closed: bool = False
    ctx: VehicleDriverContext | None = None

    async def open(self, ctx: VehicleDriverContext) -> None:
        self.opened = True
        self.ctx = ctx

    def send(self, command: DriveCommand, now_ns: int) -> None:
        self.sends.append((now_ns, command.curvature, command.speed))
        self.commands.append(command)

    def poll_state(self) -> VehicleState | None:
        return self.states.pop(0) if self.states else None

    async def close(self) -> None:
        self.closed = True

    @property
    def last(self) -> tuple[float, float]:
        return self.sends[-1][1], self.sends[-1][2]


class Rig:
    """A bridge served on a memory network, a manual clock, and a test-side bus."""

    def __init__(self, **params: Any) -> None:
        self.net = MemoryNetwork()
        self.clock = ManualClock(start_ns=1_000 * NS)
        self.driver = RecordingDriver()
        params.setdefault("max_accel", None)
        params.setdefault("max_curvature_rate", None)
        self.bridge = VehicleBridge("b", ns="t", driver=self.driver, rate_hz=RATE, **params)
        self.seq = 0

    async def start(self) -> None:
        self.bt = MemoryTransport(self.net)
        self.tt = MemoryTransport(self.net)
        self.bus = Bus(self.tt)
        self.drive_pub = self.bus.publisher(T.cmd("drive"), DriveCommand)
        self.estop_pub = self.bus.publisher(T.estop, EStop)
        self.raw_drive = self.tt.publisher(T.cmd("drive"))
        self.task = asyncio.get_running_loop().create_task(
            serve(self.bridge, self.bt, clock=self.clock)
        )
        await self.settle()
        assert self.driver.opened
        assert len(self.driver.sends) == 1  # first cycle at once

    async def settle(self) -> None:
        await wait_all_idle()  # every delivery made, every woken task run

    async def tick(self, n: int = 1) -> None:
        """Advance the clock ``n`` control periods, one cycle each."""
        for _ in range(n):
            self.clock.advance(PERIOD)
            await self.settle()

    async def drive(self, curvature: float, speed: float) -> None:
        self.seq += 1
        self.drive_pub.publish(
            DriveCommand(
                source="arb",
                seq=self.seq,
                stamp_ns=self.clock.now_ns(),
                curvature=curvature,
                speed=speed,
            )
        )
        await self.settle()

    async def estop(self, engaged: bool) -> None:
        self.estop_pub.publish(
            EStop(engaged=engaged, source="op", stamp_ns=self.clock.now_ns(), reason="test")
        )
        await self.settle()

    async def stop(self) -> None:
        self.task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await self.task
        self.bt.close()
        self.tt.close()


@contextlib.asynccontextmanager
async def rig(**params: Any) -> AsyncIterator[Rig]:
    r = Rig(**params)
    await r.start()
    try:
        yield r
    finally:
        await r.stop()


async def test_idle_bridge_commands_stop_every_cycle() -> None:
    async with rig() as r:
        await r.tick(5)
        assert [s[2] for s in r.driver.sends] == [0.0] * 6
        assert r.bridge.state.mode == "idle"


async def test_the_driver_sees_the_bridge_through_its_context() -> None:
    async with rig(max_speed=1.5) as r:
        ctx = r.driver.ctx
        assert isinstance(ctx, VehicleDriverContext)
        b = r.bridge
        assert (ctx.name, ctx.log, ctx.clock, ctx.bus) == (b.name, b.log, r.clock, b.bus)
        assert (ctx.topics, ctx.role, ctx.limits, ctx.rate_hz) == (
            b.topics,
            "bridge",
            b.limits,
            RATE,
        )
        assert ctx.limits.max_speed == 1.5
        assert ctx.status().name == "b"
        assert ctx.status().info["driver"] == "RecordingDriver"
        assert not ctx.handed_over()
        b.handed_over = True  # read when the driver asks, not when it opened
        assert ctx.handed_over()
        b.handed_over = False


async def test_watchdog_stops_after_deadline_keeps_stopping_and_resumes() -> None:
    async with rig(deadline_s=0.5) as r:
        await r.drive(0.1, 1.0)
        await r.tick()
        assert r.driver.last == (0.1, 1.0)
        assert r.bridge.state.mode == "driving"
        # 0.5 s = 10 periods after arrival the command is still fresh ...
        await r.tick(9)
        assert r.driver.last == (0.1, 1.0)
        n = len(r.driver.sends)
        # ... one period later it is stale: stop, curvature held
        await r.tick()
        assert r.bridge.state.mode == "watchdog_stop"
        assert r.driver.last == (0.1, 0.0)
        # and the stop is commanded on every cycle from then on
        await r.tick(40)
        assert len(r.driver.sends) == n + 41
        assert all(s[2] == 0.0 and s[1] == 0.1 for s in r.driver.sends[n:])
        assert r.bridge.counters.stops_by_watchdog == 1
        assert r.bridge.info()["mode"] == "watchdog_stop"
        # fresh commands resume driving
        await r.drive(-0.05, 0.8)
        await r.tick()
        assert r.bridge.state.mode == "driving"
        assert r.driver.last == (-0.05, 0.8)
        await r.tick(20)
        assert r.bridge.counters.stops_by_watchdog == 2


async def test_the_driver_gets_the_arbiters_command_or_the_bridges_own_stop() -> None:
    async with rig(deadline_s=0.5) as r:
        first = r.driver.commands[0]  # the idle stop before any command
        assert (first.source, first.seq, first.stamp_ns, first.speed) == ("b", 0, 0, 0.0)
        await r.drive(0.1, 1.0)
        await r.tick()
        cmd = r.driver.commands[-1]
        assert (cmd.source, cmd.seq, cmd.curvature, cmd.speed) == ("arb", r.seq, 0.1, 1.0)
        await r.tick(11)  # stale: the watchdog's stop comes from the bridge, curvature held
        stop = r.driver.commands[-1]
        assert r.bridge.state.mode == "watchdog_stop"
        assert (stop.source, stop.seq, stop.stamp_ns) == ("b", 0, 0)
        assert (stop.curvature, stop.speed) == (0.1, 0.0)


async def test_steady_commands_never_trip_the_watchdog() -> None:
    async with rig(deadline_s=0.25) as r:
        for _ in range(50):
            await r.drive(0.0, 1.0)
            await r.tick(2)
        assert r.bridge.counters.stops_by_watchdog == 0
        assert all(s[2] == 1.0 for s in r.driver.sends[1:])


async def test_estop_latches_through_drive_commands_until_released() -> None:
    async with rig() as r:
        await r.drive(0.1, 1.0)
        await r.tick()
        assert r.driver.last == (0.1, 1.0)
        n = len(r.driver.sends)
        await r.estop(True)
        # the stop goes out at once, before the next cycle
        assert len(r.driver.sends) == n + 1
        assert r.driver.last == (0.1, 0.0)
        assert r.bridge.state.mode == "estop"
        assert r.bridge.latched
        for _ in range(30):  # fresh drive commands do not release it
            await r.drive(0.1, 1.0)
            await r.tick()
            assert r.driver.last[1] == 0.0
        await r.estop(True)  # a second engage is no new latch
        assert r.bridge.counters.estop_latched == 1
        assert r.bridge.counters.discarded_while_estop == 30
        assert r.bridge.state.estop_source == "op"
        # an explicit release: no motion until a command arrives after it
        await r.estop(False)
        await r.tick(3)
        assert r.bridge.state.mode == "idle"
        assert r.driver.last[1] == 0.0
        await r.drive(0.1, 1.0)
        await r.tick()
        assert r.bridge.state.mode == "driving"
        assert r.driver.last == (0.1, 1.0)
        assert r.bridge.counters.estop_released == 1


async def test_start_estopped_needs_a_release() -> None:
    async with rig(start_estopped=True) as r:
        await r.drive(0.1, 1.0)
        await r.tick(3)
        assert r.bridge.state.mode == "estop"
        assert r.driver.last[1] == 0.0
        await r.estop(False)
        await r.drive(0.1, 1.0)
        await r.tick()
        assert r.driver.last == (0.1, 1.0)


async def test_limits_and_rate_limits_apply_per_cycle() -> None:
    async with rig(
        max_speed=1.0, max_curvature=0.2, max_accel=1.0, max_curvature_rate=0.2, deadline_s=10
    ) as r:
        await r.drive(0.5, 3.0)  # both beyond the envelope
        for _ in range(40):
            await r.tick()
        ks = [s[1] for s in r.driver.sends]
        vs = [s[2] for s in r.driver.sends]
        steps_v = [b - a for a, b in itertools.pairwise(vs)]
        steps_k = [b - a for a, b in itertools.pairwise(ks)]
        assert max(steps_v) == pytest.approx(1.0 * PERIOD)  # max_accel / rate
        assert max(steps_k) == pytest.approx(0.2 * PERIOD)
        assert min(steps_v) >= 0
        assert min(steps_k) >= 0
        assert vs[-1] == pytest.approx(1.0)
        assert ks[-1] == pytest.approx(0.2)
        # slowing down is limited by max_decel (default 2 * max_accel)
        await r.drive(0.2, 0.0)
        await r.tick()
        assert r.driver.last[1] == pytest.approx(1.0 - 2.0 * PERIOD)
        # negative speed without max_reverse_speed never reverses
        await r.drive(0.2, -1.0)
        await r.tick(20)
        assert min(s[2] for s in r.driver.sends) >= 0.0


async def test_on_arrival_sends_each_command_at_once_and_keeps_the_safety_rules() -> None:
    async with rig(on_arrival=True, deadline_s=0.5) as r:
        n = len(r.driver.sends)
        await r.drive(0.1, 1.0)  # no tick: the command goes out as it arrives
        assert len(r.driver.sends) == n + 1
        assert r.driver.last == (0.1, 1.0)
        assert r.bridge.state.mode == "driving"
        assert r.bridge.counters.forwards == 1
        await r.tick()  # the cycle still runs and repeats it
        assert len(r.driver.sends) == n + 2
        assert r.driver.last == (0.1, 1.0)
        # the watchdog still stops a stale stream on the cycle
        await r.tick(10)
        assert r.bridge.state.mode == "watchdog_stop"
        assert r.driver.last == (0.1, 0.0)
        # an e-stop latches; commands while latched are not forwarded
        await r.estop(True)
        sends = len(r.driver.sends)
        await r.drive(0.1, 1.0)
        assert len(r.driver.sends) == sends
        assert r.bridge.counters.forwards == 1
        await r.estop(False)
        await r.drive(-0.1, 0.5)
        assert r.driver.last == (-0.1, 0.5)
        assert r.bridge.counters.forwards == 2
        assert r.bridge.info()["on_arrival"] == "1"


async def test_on_arrival_rate_limits_follow_elapsed_time() -> None:
    async with rig(on_arrival=True, max_accel=1.0, max_curvature_rate=None, deadline_s=10) as r:
        for _ in range(20):  # four commands per period, each forwarded
            for _ in range(4):
                r.clock.advance(PERIOD / 4)
                await r.drive(0.0, 2.0)
            await r.settle()
        vs = [s[2] for s in r.driver.sends]
        steps = [b - a for a, b in itertools.pairwise(vs)]
        # each forward moves by max_accel x the time since the previous send, so
        # per second the limit holds as in fixed-rate mode
        assert max(steps) <= 1.0 * PERIOD / 4 + 1e-12
        assert vs[-1] == pytest.approx(1.0 * 20 * PERIOD, rel=0.05)
        assert r.bridge.counters.forwards == 80


async def test_reverse_only_when_allowed() -> None:
    async with rig(max_reverse_speed=0.5) as r:
        await r.drive(0.0, -2.0)
        await r.tick()
        assert r.driver.last == (0.0, -0.5)


async def test_garbage_and_non_finite_never_move_the_vehicle() -> None:
    async with rig(deadline_s=0.5) as r:
        nan_cmd = msgspec.msgpack.encode(
            {"type": "DriveCommand", "v": 1, "source": "x", "seq": 1, "stamp_ns": 0}
            | {"curvature": 0.0, "speed": math.nan}
        )
        inf_cmd = nan_cmd.replace(
            msgspec.msgpack.encode(math.nan), msgspec.msgpack.encode(math.inf)
        )
        for payload in (b"\xc1\xc1", b"", nan_cmd, inf_cmd, msgspec.msgpack.encode([1, 2])):
            r.raw_drive.put(payload)  # "latest" delivery: one at a time, or only the last counts
            await r.tick()
        assert all(s[2] == 0.0 for s in r.driver.sends)
        assert r.bridge.state.mode == "idle"
        assert r.bridge.counters.commands == 0
        assert r.bridge.stats.decode_errors["nonfinite"] == 2
        # the bridge's own guard: a non-finite command handed in directly is refused
        bad = DriveCommand(source="x", seq=2, stamp_ns=0, curvature=math.nan, speed=1.0)
        assert r.bridge.submit(bad) is False
        assert r.bridge.counters.rejected == 1
        # garbage does not keep the watchdog fed either
        await r.drive(0.0, 1.0)
        await r.tick()
        assert r.driver.last[1] == 1.0
        for _ in range(12):
            r.raw_drive.put(nan_cmd)
            r.bridge.submit(bad)
            await r.tick()
        assert r.bridge.state.mode == "watchdog_stop"
        assert r.driver.last[1] == 0.0


async def test_state_is_republished_and_teardown_stops_and_closes() -> None:
    async with rig() as r:
        states = r.bus.subscribe(T.state("vehicle"), VehicleState)
        st = VehicleState(stamp_ns=5, pose=Pose2D(x=1.0, y=2.0, theta=0.5), speed=0.3, curvature=0)
        r.driver.states.append(st)
        bad = VehicleState(stamp_ns=6, pose=Pose2D(x=math.nan, y=0, theta=0), speed=0, curvature=0)
        r.driver.states.append(bad)
        await r.tick(2)
        _, got = await asyncio.wait_for(states.recv(), 1.0)
        assert got == st
        assert r.bridge.counters.states == 1
        assert r.bridge.counters.bad_states == 1
        await r.drive(0.1, 1.0)
        await r.tick()
        assert r.driver.last == (0.1, 1.0)
    assert r.driver.closed
    assert r.driver.last == (0.1, 0.0)
    assert isinstance(r.bridge.state, BridgeState)


def test_driver_selection_and_parameters() -> None:
    from bridges.drivers.sim import SimDriver
    from bridges.vehicle import VehicleBridge as Stock

    b = make_node("bridges.vehicle:VehicleBridge", "b", {"driver": "sim", "device": "car"})
    assert isinstance(b, Stock)
    assert isinstance(b.driver, SimDriver)
    assert b.driver.device == "car"
    b2 = make_node("damn.bridge:VehicleBridge", "b", {"driver": "bridges.drivers.sim:SimDriver"})
    assert isinstance(b2, VehicleBridge)
    assert isinstance(b2.driver, SimDriver)
    with pytest.raises(ValueError, match="unknown driver"):
        make_node("damn.bridge:VehicleBridge", "b", {"driver": "sim"})
    with pytest.raises(ValueError, match="bad parameters"):
        make_node("bridges.vehicle:VehicleBridge", "b", {"driver": "sim", "no_such": 1})
    with pytest.raises(ValueError, match="deadline_s must be > 0, got 0"):
        VehicleBridge("b", driver=RecordingDriver(), deadline_s=0)


def test_mavlink_mappings() -> None:
    from bridges.drivers.mavlink import Telemetry, ned_to_world, setpoint

    vx, vy, yaw_rate = setpoint(0.2, 1.0)
    assert (vx, vy) == (1.0, 0.0)
    assert yaw_rate == pytest.approx(-0.2)  # left = CCW = -yaw rate
    x, y, th = ned_to_world(3.0, 4.0, 0.0)  # 3 m north, 4 m east, facing north
    assert (x, y) == (4.0, 3.0)
    assert th == pytest.approx(math.pi / 2)
    tel = Telemetry(local=(0.0, 0.0, 0.0, 2.0), attitude=(math.pi / 2, -0.4))  # facing east
    st = tel.state(7, "odom")
    assert st is not None
    assert st.pose.theta == pytest.approx(0.0, abs=1e-12)
    assert st.speed == pytest.approx(2.0)
    assert st.curvature == pytest.approx(0.2)
    # GPS fallback: position relative to the first fix, heading from hdg
    gps = Telemetry(global_pos=(47.0 + 1e-5, 8.0, 0.0, 0.0, 0.0), origin=(47.0, 8.0))
    st = gps.state(7, "odom")
    assert st is not None
    assert st.pose.x == pytest.approx(0.0)
    assert st.pose.y == pytest.approx(1.113, abs=1e-3)
    assert Telemetry(local=(0, 0, 0, 0)).state(7, "odom") is None  # no heading yet


def test_ros2_twist_and_odometry_codec() -> None:
    pytest.importorskip("rosbags")
    from bridges.drivers.ros2 import ODOMETRY, encode_twist, odometry_to_state, typestore

    store = typestore()
    data = encode_twist(store, 1.0, 0.2)
    assert len(data) == 52
    assert data[:4] == b"\x00\x01\x00\x00"
    msg = store.deserialize_cdr(data, "geometry_msgs/msg/Twist")
    assert (msg.linear.x, msg.angular.z) == (1.0, 0.2)
    odom = _odometry(store, x=1.0, y=2.0, yaw=0.5, v=1.0, w=0.1)
    st = odometry_to_state(store.deserialize_cdr(odom, ODOMETRY), 9)
    assert (st.pose.x, st.pose.y) == (1.0, 2.0)
    assert st.pose.theta == pytest.approx(0.5)
    assert st.speed == 1.0
    assert st.curvature == pytest.approx(0.1)


def _odometry(store: Any, *, x: float, y: float, yaw: float, v: float, w: float) -> bytes:
    ty = store.types
    odom = ty["nav_msgs/msg/Odometry"](
        header=ty["std_msgs/msg/Header"](
            stamp=ty["builtin_interfaces/msg/Time"](sec=0, nanosec=0), frame_id="odom"
        ),
        child_frame_id="base_link",
        pose=ty["geometry_msgs/msg/PoseWithCovariance"](
            pose=ty["geometry_msgs/msg/Pose"](
                position=ty["geometry_msgs/msg/Point"](x=x, y=y, z=0.0),
                orientation=ty["geometry_msgs/msg/Quaternion"](
                    x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)
                ),
            ),
            covariance=np.zeros(36),
        ),
        twist=ty["geometry_msgs/msg/TwistWithCovariance"](
            twist=ty["geometry_msgs/msg/Twist"](
                linear=ty["geometry_msgs/msg/Vector3"](x=v, y=0.0, z=0.0),
                angular=ty["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=w),
            ),
            covariance=np.zeros(36),
        ),
    )
    return bytes(store.serialize_cdr(odom, "nav_msgs/msg/Odometry"))


# =========================================================================== integration

STATUS: Codec[NodeStatus] = Codec(NodeStatus)


async def bridge_info(transport: Any, ns: str = "test", name: str = "bridge") -> dict[str, str]:
    replies = await transport.query(Topics(ns).node("bridge", name), timeout=2)
    return STATUS.decode(replies[0][1]).info if replies else {}


async def drive_forever(bus: Bus, key: str, curvature: float, speed: float) -> None:
    pub = bus.publisher(key, DriveCommand)
    seq = 0
    loop = asyncio.get_running_loop()
    while True:
        seq += 1
        pub.publish(
            DriveCommand(
                source="test",
                seq=seq,
                stamp_ns=int(loop.time() * NS),
                curvature=curvature,
                speed=speed,
            )
        )
        await asyncio.sleep(0.05)


def setpoints(path: Path) -> list[dict[str, Any]]:
    return [e for e in rover_log(path) if e["msg"] == "setpoint"]


@pytest.mark.integration
async def test_sim_driver_moves_fake_hardware_and_watchdog_stops_it(
    port: int, tmp_path: Path
) -> None:
    async with open_cluster(port, tmp_path) as c:
        assert c.bus is not None
        assert c.transport is not None
        hw_cmds = Collector(c.bus, c.topics.hw("vehicle", "cmd"), DriveCommand)
        states = Collector(c.bus, c.topics.state("vehicle"), VehicleState)
        c.node("bridges.drivers.sim:FakeHardware", "hw")
        c.node("bridges.vehicle:VehicleBridge", "bridge", driver="sim", max_accel=4.0)
        await states.wait(lambda s: True, what="first vehicle state")
        driver = asyncio.create_task(drive_forever(c.bus, c.topics.cmd("drive"), 0.2, 1.0))
        try:
            await hw_cmds.wait(lambda m: m.speed == pytest.approx(1.0), what="full speed at hw")
            start = states.last().pose
            moved = await states.wait(
                lambda s: math.hypot(s.pose.x - start.x, s.pose.y - start.y) > 0.3,
                what="vehicle moving",
            )
            assert moved.pose.theta > start.theta  # positive curvature turns left
        finally:
            driver.cancel()
        await hw_cmds.wait(lambda m: m.speed == 0.0, what="watchdog stop at the hardware")
        first_stop = len(hw_cmds.items)
        await wait_for(lambda: len(hw_cmds.items) >= first_stop + 10, what="more stop commands")
        assert all(m.speed == 0.0 for m in hw_cmds.messages[first_stop - 1 :])
        assert hw_cmds.messages[-1].curvature == pytest.approx(0.2)  # held
        info = await bridge_info(c.transport)
        assert info["mode"] == "watchdog_stop"
        assert int(info["stops_by_watchdog"]) == 1
        # e-stop over the network latches it even when commands come again
        estop = c.bus.publisher(c.topics.estop, EStop)
        estop.publish(EStop(engaged=True, source="test", stamp_ns=0, reason="integration"))
        driver = asyncio.create_task(drive_forever(c.bus, c.topics.cmd("drive"), 0.2, 1.0))
        try:
            for _ in range(50):
                info = await bridge_info(c.transport)
                if info.get("mode") == "estop" and int(info["discarded_while_estop"]) > 5:
                    break
                await asyncio.sleep(0.05)
            assert info["mode"] == "estop"
            n = len(hw_cmds.items)
            await wait_for(lambda: len(hw_cmds.items) >= n + 5, what="commands while latched")
            assert all(m.speed == 0.0 for m in hw_cmds.messages[n:])
        finally:
            driver.cancel()


async def _mavlink_closed_loop(
    c: Any, bridge_connection: str, log: Path, extra_wait: str = ""
) -> None:
    assert c.bus is not None
    assert c.transport is not None
    states = Collector(c.bus, c.topics.state("vehicle"), VehicleState)
    c.node(
        "bridges.vehicle:VehicleBridge",
        "bridge",
        driver="mavlink",
        connection=bridge_connection,
        arm=True,
        max_accel=None,
        max_curvature_rate=None,
    )
    await states.wait(lambda s: True, timeout=20, what=f"state from the rover{extra_wait}")
    start = states.last().pose
    driver = asyncio.create_task(drive_forever(c.bus, c.topics.cmd("drive"), 0.2, 1.0))
    try:
        await wait_for(
            lambda: any(s["accepted"] and s["vx"] > 0.99 for s in setpoints(log)),
            timeout=20,
            what="accepted setpoints at full speed",
        )
        sp = next(s for s in setpoints(log) if s["accepted"] and s["vx"] > 0.99)
        assert sp["frame"] == 8
        assert sp["type_mask"] == 1511
        assert sp["vx"] == pytest.approx(1.0)
        assert sp["vy"] == 0.0
        assert sp["yaw_rate"] == pytest.approx(-0.2)  # NED: a left (CCW) turn is negative
        moved = await states.wait(
            lambda s: math.hypot(s.pose.x - start.x, s.pose.y - start.y) > 0.5,
            what="rover position advancing",
        )
        assert moved.pose.theta > start.theta  # world frame: turning left
        assert moved.speed == pytest.approx(1.0, abs=0.05)
        assert moved.curvature == pytest.approx(0.2, abs=0.02)
    finally:
        driver.cancel()
    n = len(setpoints(log))
    await wait_for(
        lambda: sum(1 for s in setpoints(log)[n:] if s["vx"] == 0.0) >= 10,
        what="zero-velocity setpoints after the commands stopped",
    )
    tail = setpoints(log)[-5:]
    assert all(s["vx"] == 0.0 and s["accepted"] for s in tail)
    info = await bridge_info(c.transport)
    assert info["driver.vehicle_mode"] == "15"
    assert info["driver.vehicle_armed"] == "1"
    assert info["mode"] == "watchdog_stop"


@pytest.mark.integration
async def test_mavlink_driver_drives_the_rover_emulator(port: int, tmp_path: Path) -> None:
    pytest.importorskip("pymavlink")
    udp = free_udp_port()
    log = tmp_path / "rover.jsonl"
    async with open_cluster(port, tmp_path) as c:
        c.spawn(
            "rover",
            [
                "-m",
                "bridges.mavlink_rover",
                "--listen",
                f"udpin:127.0.0.1:{udp}",
                "--log",
                str(log),
            ],
        )
        await wait_for(lambda: any(e["msg"] == "start" for e in rover_log(log)), what="rover up")
        await _mavlink_closed_loop(c, f"udpout:127.0.0.1:{udp}", log)
        events = rover_log(log)
        assert any(e["msg"] == "mode" and e["custom_mode"] == 15 for e in events)
        assert any(e["msg"] == "arm" and e["armed"] and e["src"] == 255 for e in events)


@pytest.mark.integration
async def test_mavlink_through_mavproxy_router(port: int, tmp_path: Path) -> None:
    if importlib.util.find_spec("MAVProxy") is None:
        pytest.skip(
            "MAVProxy is not installed (pip install --no-deps MAVProxy pymavlink pyserial "
            "fastcrc lxml pynmeagps); the direct MAVLink test still runs"
        )
    rover_port, gcs_port = free_udp_port(), free_udp_port()
    log = tmp_path / "rover.jsonl"
    async with open_cluster(port, tmp_path) as c:
        c.spawn(
            "rover",
            [
                "-m",
                "bridges.mavlink_rover",
                "--listen",
                f"udpin:127.0.0.1:{rover_port}",
                "--log",
                str(log),
            ],
        )
        c.spawn(
            "mavproxy",
            [
                "-m",
                "MAVProxy.mavproxy",
                f"--master=udpout:127.0.0.1:{rover_port}",
                f"--out=udpin:127.0.0.1:{gcs_port}",
                "--daemon",
                "--non-interactive",
                "--nowait",
                "--no-state",
                "--default-modules=",
                f"--state-basedir={tmp_path}",
            ],
        )
        await _mavlink_closed_loop(c, f"udpout:127.0.0.1:{gcs_port}", log, " via MAVProxy")


@pytest.mark.integration
async def test_ros2_driver_publishes_twist_cdr_and_reads_odometry(
    port: int, tmp_path: Path
) -> None:
    pytest.importorskip("rosbags")
    from bridges.drivers.ros2 import typestore

    store = typestore()
    async with open_cluster(port, tmp_path) as c:
        assert c.bus is not None
        assert c.transport is not None
        raw = c.transport.subscribe("cmd_vel", capacity=100_000)
        states = Collector(c.bus, c.topics.state("vehicle"), VehicleState)
        c.node(
            "bridges.vehicle:VehicleBridge",
            "bridge",
            driver="ros2",
            key="cmd_vel",
            odom_key="odom",
            max_accel=None,
            max_curvature_rate=None,
        )
        got: list[bytes] = []

        async def collect() -> None:
            while True:
                got.append((await raw.inbox.recv())[1])

        reader = asyncio.create_task(collect())
        driver = asyncio.create_task(drive_forever(c.bus, c.topics.cmd("drive"), 0.2, 1.0))
        try:

            def moving() -> list[Any]:
                msgs = [store.deserialize_cdr(p, "geometry_msgs/msg/Twist") for p in got]
                return [m for m in msgs if m.linear.x > 0.5]

            await wait_for(lambda: bool(moving()), timeout=20, what="moving Twist on cmd_vel")
            payload = next(
                p for p in got if store.deserialize_cdr(p, "geometry_msgs/msg/Twist").linear.x > 0.5
            )
            assert len(payload) == 52
            assert payload[:4] == bytes([0, 1, 0, 0])
            tw = moving()[-1]
            assert tw.linear.x == pytest.approx(1.0)
            assert tw.angular.z == pytest.approx(0.2)
            assert (tw.linear.y, tw.linear.z, tw.angular.x, tw.angular.y) == (0, 0, 0, 0)
            odom_pub = c.transport.publisher("odom")
            odom_pub.put(_odometry(store, x=3.0, y=-1.0, yaw=1.0, v=1.0, w=0.2))
            st = await states.wait(lambda s: s.pose.x == 3.0, what="state from odometry")
            assert st.pose.y == -1.0
            assert st.pose.theta == pytest.approx(1.0)
            odom_pub.put(b"garbage")
        finally:
            driver.cancel()
        n = len(got)
        await wait_for(lambda: len(got) >= n + 15, what="more Twists after commands stopped")
        last = store.deserialize_cdr(got[-1], "geometry_msgs/msg/Twist")
        assert last.linear.x == 0.0
        assert last.angular.z == 0.0
        info = await bridge_info(c.transport)
        assert info["driver.odom_bad"] == "1"
        reader.cancel()
        raw.close()


async def test_ros2_twist_stamped_on_a_zenoh_key_carries_the_bridge_clock() -> None:
    """``message="TwistStamped"`` on the zenoh-bridge-ros2dds key: header stamp = the bridge
    clock at the send, the configured frame_id; decoded by rosbags and, when installed,
    by ROS 2's own deserializer."""
    pytest.importorskip("rosbags")
    from bridges.drivers.ros2 import TWIST_STAMPED, Ros2Driver, typestore

    store = typestore()
    net = MemoryNetwork()
    clock = ManualClock(start_ns=1_700_000_000 * NS + 250_000_000)
    drv = Ros2Driver(message="TwistStamped", frame_id="base_footprint", key="robot/cmd_vel")
    bridge = VehicleBridge(
        "b", ns="t", driver=drv, rate_hz=RATE, max_accel=None, max_curvature_rate=None
    )
    bt, tt = MemoryTransport(net), MemoryTransport(net)
    raw = tt.subscribe("robot/cmd_vel", capacity=1000)
    pub = Bus(tt).publisher(T.cmd("drive"), DriveCommand)
    task = asyncio.get_running_loop().create_task(serve(bridge, bt, clock=clock))
    try:
        await wait_all_idle()
        pub.publish(DriveCommand(source="a", seq=1, stamp_ns=0, curvature=0.2, speed=1.0))
        await wait_all_idle()
        clock.advance(PERIOD)
        await wait_all_idle()
        sent = [(d, store.deserialize_cdr(d, TWIST_STAMPED)) for _, d in raw.inbox.drain()]
        assert len(sent) >= 2
        first, last = sent[0][1], sent[-1][1]
        assert first.twist.linear.x == 0.0  # the idle bridge's stop, at start
        assert (last.twist.linear.x, last.twist.angular.z) == (1.0, pytest.approx(0.2))
        assert last.header.frame_id == "base_footprint"
        stamp = last.header.stamp.sec * NS + last.header.stamp.nanosec
        assert stamp == clock.now_ns()
        if importlib.util.find_spec("geometry_msgs") is not None:
            import warnings

            from geometry_msgs.msg import TwistStamped  # ROS 2's own CDR, not rosbags'
            from rclpy.serialization import deserialize_message

            with warnings.catch_warnings():  # rosidl's parser imports lark, which warns
                warnings.simplefilter("ignore", DeprecationWarning)
                ros = deserialize_message(sent[-1][0], TwistStamped)
            assert (ros.twist.linear.x, ros.header.frame_id) == (1.0, "base_footprint")
            assert ros.header.stamp.sec * NS + ros.header.stamp.nanosec == stamp
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        final = store.deserialize_cdr(raw.inbox.drain()[-1][1], TWIST_STAMPED)
        assert final.twist.linear.x == 0.0  # the last stop on the way out
        bt.close()
        tt.close()
