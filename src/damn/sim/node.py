"""The simulator process (layer 5): a :class:`~damn.sim.world.World` on the bus.

It plays the vehicle's hardware and the world around it:

- ``damn/<ns>/hw/<vehicle>/cmd`` (DriveCommand, in) — the actuator interface a
  vehicle bridge's ``sim`` driver writes to, as it would write to a real
  controller. Like a real controller it holds the last command for
  ``cmd_timeout_s`` and then stops by itself.
- ``damn/<ns>/hw/<vehicle>/state`` (VehicleState, out) — odometry, what the
  bridge reads back and republishes as ``state/<vehicle>``.
- ``damn/<ns>/sensor/scan`` (RangeScan) and ``damn/<ns>/sim/status``
  (SimStatus: ground truth for progress display and scoring).
- ``damn/<ns>/clock`` (ClockTick) — the simulated clock. Every other process
  of a simulated deployment follows it (``DAMN_SIM_TIME=1``), so a run at 10x
  behaves like one at 1x. The simulator itself paces on the wall clock.

Simulated time starts at the wall-clock time the simulator started, so stamps
look like ordinary dates in recordings.
"""

from __future__ import annotations

import asyncio
import math
import time
from typing import ClassVar

from damn.clock import NS
from damn.messages import (
    ArbiterReport,
    ClockTick,
    DriveCommand,
    Pose2D,
    RangeScan,
    SimStatus,
    VehicleState,
    pack_f32,
)
from damn.node import Node
from damn.sim.world import World, load_scenario


class SimNode(Node):
    """Simulates one vehicle in one scenario and publishes the simulated clock."""

    role: ClassVar[str] = "sim"
    clock_source: ClassVar[bool] = True

    def __init__(
        self,
        name: str = "sim",
        *,
        ns: str | None = None,
        scenario: str = "default",
        seed: int = 0,
        speedup: float = 1.0,
        dt: float = 0.02,
        scan_hz: float = 10.0,
        state_hz: float = 50.0,
        status_hz: float = 5.0,
        vehicle: str = "vehicle",
        cmd_timeout_s: float = 1.0,
        odom_noise: float = 0.0,
        max_lag_s: float | None = 0.3,
        max_hold_s: float = 1.0,
    ) -> None:
        super().__init__(name, ns=ns)
        if not speedup > 0:
            raise ValueError(f"speedup must be > 0, got {speedup}")
        if not 0 < dt <= 0.1:
            raise ValueError(f"dt must be in (0, 0.1] s, got {dt}")
        if max_lag_s is not None and not max_lag_s > 0:
            raise ValueError(f"max_lag_s must be > 0 s (or None), got {max_lag_s}")
        if not max_hold_s > 0:
            raise ValueError(f"max_hold_s must be > 0 s, got {max_hold_s}")
        self.max_lag_s = max_lag_s
        self.max_hold_s = max_hold_s
        self.heard_ns = 0  # the newest arbiter report's stamp (simulated ns; 0: none yet)
        self._gave_up_on = -1  # the report after which waiting timed out (no new one since)
        self.held_s = 0.0
        self.real_time_factor = 0.0
        self.scenario = load_scenario(scenario)  # name, TOML path or gen:KIND:SEED
        self.seed = seed
        self.speedup = speedup
        self.dt = dt
        self.scan_every = max(1, round(1.0 / (scan_hz * dt)))
        self.state_every = max(1, round(1.0 / (state_hz * dt)))
        self.status_every = max(1, round(1.0 / (status_hz * dt)))
        self.vehicle = vehicle
        self.cmd_timeout_s = cmd_timeout_s
        self.odom_noise = odom_noise
        self.world = World(self.scenario, seed)
        self.steps = 0
        self._curvature = self._speed = 0.0  # the actuator command being held
        self._last_cmd_t = -math.inf  # simulated time of the last actuator command (s)

    def info(self) -> dict[str, str]:
        return {
            "scenario": self.scenario.name,
            "t": f"{self.world.t:.2f}",
            "speedup": f"{self.speedup:g}",
        }

    async def setup(self) -> None:
        t = self.topics
        self._cmd = self.bus.subscribe(t.hw(self.vehicle, "cmd"), DriveCommand, delivery="latest")
        self._clock_pub = self.bus.publisher(t.clock, ClockTick, kind="command")
        self._state_pub = self.bus.publisher(t.hw(self.vehicle, "state"), VehicleState)
        self._scan_pub = self.bus.publisher(t.sensor("scan"), RangeScan)
        self._status_pub = self.bus.publisher(t.sim_status, SimStatus)
        # The arbiters' reports tell how far behind simulated time the processes are.
        self._reports = self.bus.subscribe(f"{t.prefix}/report/*", ArbiterReport, delivery="latest")
        self.epoch_ns = time.time_ns()

    def sim_ns(self) -> int:
        """Simulated time in ns (epoch = wall time at start)."""
        return self.epoch_ns + round(self.world.t * NS)

    def tick(self) -> bool:
        """One physics step: take the newest actuator command, step the world, publish
        the clock and whatever is due (state, scan, status). Returns whether the
        status was published. Never waits; :meth:`run` paces it on the wall clock
        (the navigation benchmark calls it in lockstep)."""
        fresh = self._cmd.drain()
        if fresh:
            cmd = fresh[-1][1]
            self._curvature, self._speed = cmd.curvature, cmd.speed
            self._last_cmd_t = self.world.t
        if self.world.t - self._last_cmd_t > self.cmd_timeout_s:
            self._speed = 0.0  # the "controller" stops by itself without commands
        self.world.step(self.dt, self._curvature, self._speed)
        self.steps += 1
        self._publish_clock()
        if self.steps % self.state_every == 0:
            self._publish_state()
        if self.steps % self.scan_every == 0:
            self._publish_scan()
        if self.steps % self.status_every == 0:
            self.publish_status()
            return True
        return False

    def behind(self) -> bool:
        """Whether the arbiters fell more than ``max_lag_s`` of simulated time behind
        (their newest report is that old); never before the first report."""
        for _, rep in self._reports.drain():
            self.heard_ns = max(self.heard_ns, rep.stamp_ns)
        if self.max_lag_s is None or not self.heard_ns or self.heard_ns == self._gave_up_on:
            return False
        return self.sim_ns() - self.heard_ns > self.max_lag_s * NS

    async def run(self) -> None:
        """Step the world, paced on the wall clock at ``speedup``; when the other
        processes fall behind simulated time (a loaded machine), hold the clock until
        they catch up, as Gazebo's real-time factor drops. A hold lasts at most
        ``max_hold_s``: when no newer report comes by then (a dead arbiter), the world
        goes on without waiting until one does (the vehicle stops by itself)."""
        loop = asyncio.get_running_loop()
        start = t0 = loop.time()
        self._publish_clock()
        while True:
            self.tick()
            held = 0.0
            while self.behind():
                if held >= self.max_hold_s:  # nobody reports any more: go on without them
                    self._gave_up_on = self.heard_ns
                    break
                await asyncio.sleep(self.dt / self.speedup)
                held += self.dt / self.speedup
            if held:
                self.held_s += held
                start += held  # pace on from here: no burst to catch up
            wall = loop.time() - t0
            self.real_time_factor = self.world.t / wall if wall > 0 else 0.0
            # Pace on the wall clock: step k is due at start + k * dt / speedup.
            due = start + self.steps * self.dt / self.speedup
            delay = due - loop.time()
            if delay > 0:
                await asyncio.sleep(delay)
            elif self.steps % 20 == 0:
                await asyncio.sleep(0)  # never starve the loop when running behind

    def _publish_clock(self) -> None:
        self._clock_pub.publish(ClockTick(stamp_ns=self.sim_ns(), speedup=self.speedup))

    def _pose(self) -> Pose2D:
        s = self.world.state
        if self.odom_noise > 0:
            n = self.world.rng.normal(0.0, self.odom_noise, 3)
            return Pose2D(x=s.x + n[0], y=s.y + n[1], theta=s.theta + 0.1 * n[2])
        return Pose2D(x=s.x, y=s.y, theta=s.theta)

    def _publish_state(self) -> None:
        s = self.world.state
        self._state_pub.publish(
            VehicleState(
                stamp_ns=self.sim_ns(), pose=self._pose(), speed=s.speed, curvature=s.curvature
            )
        )

    def _publish_scan(self) -> None:
        scan = self.world.scan()
        self._scan_pub.publish(
            RangeScan(
                stamp_ns=self.sim_ns(),
                pose=Pose2D(x=scan.pose.x, y=scan.pose.y, theta=scan.pose.theta),
                angle_min=scan.angle_min,
                angle_increment=scan.angle_increment,
                max_range=scan.max_range,
                ranges=pack_f32(scan.ranges),
            )
        )

    def status_message(self) -> SimStatus:
        w = self.world
        s = w.state
        return SimStatus(
            stamp_ns=self.sim_ns(),
            scenario=self.scenario.name,
            pose=Pose2D(x=s.x, y=s.y, theta=s.theta),
            speed=s.speed,
            distance_to_goal=w.distance_to_goal(),
            goal_reached=w.goal_reached,
            collisions=w.collisions,
            in_collision=w.in_collision,
            min_clearance=w.min_clearance,
            clearance=w.clearance(),
            distance_travelled=w.distance_travelled,
            timed_out=w.timed_out,
            real_time_factor=round(self.real_time_factor, 3),
            held_s=round(self.held_s, 3),
        )

    def publish_status(self) -> None:
        self._status_pub.publish(self.status_message())

    async def teardown(self) -> None:
        if hasattr(self, "_status_pub"):
            self.publish_status()
