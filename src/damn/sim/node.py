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
- with ``head`` set: ``damn/<ns>/hw/<head_name>/cmd`` (PanTiltCommand, in) and
  ``.../state`` (HeadState, out) — a rate-limited pan-tilt unit for the
  pan-tilt bridge's ``sim`` driver — and coverage in SimStatus: what the head,
  a fixed forward camera and a fixed sweep have seen (:mod:`damn.sim.head`).
- ``damn/<ns>/clock`` (ClockTick) — the simulated clock. Every other process
  of a simulated deployment follows it (``DAMN_SIM_TIME=1``), so a run at 10x
  behaves like one at 1x. The simulator itself paces on the wall clock.

Simulated time starts at the wall-clock time the simulator started, so stamps
look like ordinary dates in recordings.
"""

from __future__ import annotations

import asyncio
import collections
import math
import statistics
import time
from typing import ClassVar

import msgspec
import numpy as np

from damn.camera import HeadModel
from damn.clock import NS
from damn.messages import (
    ArbiterReport,
    ClockTick,
    DriveCommand,
    HeadState,
    PanTiltCommand,
    Pose2D,
    RangeScan,
    SimStatus,
    VehicleState,
    pack_f32,
)
from damn.node import Node
from damn.sim.head import Coverage, SimHead, sweep_pan, world_footprint
from damn.sim.world import World, load_scenario

MIN_VOTE_GAP_NS = 5_000_000
"""Two votes of a behavior less than this apart (5 ms simulated) are taken as one (a
behavior votes to its turn and speed arbiters in one cycle)."""


class _Stamp(msgspec.Struct):
    stamp_ns: int


class _VoteStamp(msgspec.Struct):
    header: _Stamp


_VOTE_STAMP = msgspec.msgpack.Decoder(_VoteStamp)
"""A vote's header stamp, whatever the vote's type (the rest is not decoded)."""

MAX_LATE_STEPS = 2
"""The simulator catches up at most this many steps when it was itself late."""


def pace(start: float, offset: float, now: float, max_late: float) -> tuple[float, float]:
    """Pacing on the wall clock: the step at ``offset`` (s of wall time after ``start``)
    is due at ``start + offset``. Returns ``(start, delay)``: how long to wait for it, or
    how late it is (negative). When it is later than ``max_late`` (the simulator was
    descheduled), ``start`` moves on so it is just ``max_late`` late: the debt is
    dropped, not caught up in a burst of steps that would run simulated time ahead of
    every other process (the real-time factor shows the loss)."""
    delay = start + offset - now
    if delay < -max_late:
        start += -max_late - delay
        delay = -max_late
    return start, delay


HEAD_DEFAULTS: dict[str, float] = {
    "height": 1.5,
    "mount_x": 0.0,
    "mount_y": 0.0,
    "hfov_deg": 60.0,
    "vfov_deg": 40.0,
    "range_min": 0.5,
    "range_max": 25.0,
    "pan_rate_dps": 90.0,
    "tilt_rate_dps": 60.0,
    "pan_limit_deg": 170.0,
    "tilt_min_deg": -30.0,
    "tilt_max_deg": 90.0,
    "forward_tilt_deg": 20.0,
    "sweep_deg": 60.0,
    "sweep_period_s": 6.0,
    "lead_m": 2.0,
}
"""The simulated head's parameters (``head = {...}`` of the sim process; degrees and m)."""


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
        head: dict[str, float] | None = None,
        head_name: str = "head",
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
        # Newest stamp (simulated ns) heard from the arbiters (their reports), from the
        # bridge (its actuator commands) and from each behavior (its votes' stamps), and
        # the stamp after which waiting timed out.
        self.heard: dict[str, int] = {}
        self._gave_up: dict[str, int] = {}
        # A behavior's newest vote (``behavior:<name>``) may be its own period old: the
        # period is the shortest of its last gaps between votes (lateness only lengthens
        # a gap).
        self._gaps: dict[str, collections.deque[int]] = {}
        # When (wall, monotonic s) each behavior's newest vote came, and its last gaps in
        # wall time: a behavior is waited for only while its votes keep coming.
        self._arrived: dict[str, float] = {}
        self._wall_gaps: dict[str, collections.deque[float]] = {}
        self._pending: DriveCommand | None = None
        self.held_s = 0.0
        self.late_s = 0.0  # wall time (s) the simulator's own lateness was dropped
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
        self.head_name = head_name
        self.head: SimHead | None = None
        if head is not None:
            self._setup_head(head)

    def _setup_head(self, params: dict[str, float]) -> None:
        unknown = sorted(set(params) - set(HEAD_DEFAULTS))
        if unknown:
            raise ValueError(
                f"head: unknown parameter {unknown[0]!r} (known: {sorted(HEAD_DEFAULTS)})"
            )
        p = {**HEAD_DEFAULTS, **{k: float(v) for k, v in params.items()}}
        r = math.radians
        self.head_model = head_model(p)
        self.head = SimHead(
            pan_rate=r(p["pan_rate_dps"]),
            tilt_rate=r(p["tilt_rate_dps"]),
            pan_min=-r(p["pan_limit_deg"]),
            pan_max=r(p["pan_limit_deg"]),
            tilt_min=r(p["tilt_min_deg"]),
            tilt_max=r(p["tilt_max_deg"]),
            tilt=r(p["forward_tilt_deg"]),
        )
        self.head_params = p
        x0, y0, x1, y1 = self.scenario.bounds
        margin = p["range_max"]
        bounds = (x0 - margin, y0 - margin, x1 + margin, y1 + margin)
        self.coverage = {name: Coverage(bounds) for name in ("head", "forward", "sweep")}
        self.look_every = max(1, round(0.1 / self.dt))  # cameras look at 10 Hz
        self._coverage_t: float | None = None
        self._coverage: dict[str, dict[str, float]] = {}

    def info(self) -> dict[str, str]:
        return {
            "scenario": self.scenario.name,
            "t": f"{self.world.t:.2f}",
            "speedup": f"{self.speedup:g}",
            "real_time_factor": f"{self.real_time_factor:.3f}",
            "held_s": f"{self.held_s:.3f}",
            "late_s": f"{self.late_s:.3f}",
        }

    async def setup(self) -> None:
        t = self.topics
        self._cmd = self.bus.subscribe(t.hw(self.vehicle, "cmd"), DriveCommand, delivery="latest")
        self._clock_pub = self.bus.publisher(t.clock, ClockTick, kind="command")
        self._state_pub = self.bus.publisher(t.hw(self.vehicle, "state"), VehicleState)
        self._scan_pub = self.bus.publisher(t.sensor("scan"), RangeScan)
        self._status_pub = self.bus.publisher(t.sim_status, SimStatus)
        if self.head is not None:
            self._head_cmd = self.bus.subscribe(
                t.hw(self.head_name, "cmd"), PanTiltCommand, delivery="latest"
            )
            self._head_pub = self.bus.publisher(t.hw(self.head_name, "state"), HeadState)
        # The arbiters' reports tell how far behind simulated time the processes are, and
        # the votes' stamps (their headers only are read) how far each behavior is.
        self._reports = self.bus.subscribe(f"{t.prefix}/report/*", ArbiterReport, delivery="latest")
        self._votes = self.bus.transport.subscribe(
            f"{t.prefix}/votes/**", delivery="latest", capacity=4096
        )
        self.epoch_ns = time.time_ns()

    def sim_ns(self) -> int:
        """Simulated time in ns (epoch = wall time at start)."""
        return self.epoch_ns + round(self.world.t * NS)

    def tick(self) -> bool:
        """One physics step: take the newest actuator command, step the world, publish
        the clock and whatever is due (state, scan, status). Returns whether the
        status was published. Never waits; :meth:`run` paces it on the wall clock
        (the navigation benchmark calls it in lockstep)."""
        self._take_command()
        if self._pending is not None:
            cmd, self._pending = self._pending, None
            self._curvature, self._speed = cmd.curvature, cmd.speed
            self._last_cmd_t = self.world.t
        if self.world.t - self._last_cmd_t > self.cmd_timeout_s:
            self._speed = 0.0  # the "controller" stops by itself without commands
        self.world.step(self.dt, self._curvature, self._speed)
        self.steps += 1
        if self.head is not None:
            self._step_head()
        self._publish_clock()
        if self.steps % self.state_every == 0:
            self._publish_state()
        if self.steps % self.scan_every == 0:
            self._publish_scan()
        if self.steps % self.status_every == 0:
            self.publish_status()
            return True
        return False

    def _take_command(self) -> None:
        fresh = self._cmd.drain()
        if fresh:
            self._pending = fresh[-1][1]
            self._hear("bridge", self._pending.stamp_ns)

    def _hear(self, source: str, stamp_ns: int) -> None:
        self.heard[source] = max(self.heard.get(source, 0), stamp_ns)

    def _hear_vote(self, behavior: str, stamp_ns: int, wall: float) -> None:
        src = f"behavior:{behavior}"
        last = self.heard.get(src)
        if last is not None and stamp_ns - last < MIN_VOTE_GAP_NS:
            return  # an older vote (reordered), or one of a burst (to another arbiter)
        if last is not None:
            self._gaps.setdefault(src, collections.deque(maxlen=20)).append(stamp_ns - last)
            gaps = self._wall_gaps.setdefault(src, collections.deque(maxlen=20))
            gaps.append(wall - self._arrived[src])
        self.heard[src] = stamp_ns
        self._arrived[src] = wall

    def still_voting(self, src: str, wall: float) -> bool:
        """Whether a behavior's votes keep coming: its newest arrived within 1.5 times
        the median of its last gaps between votes in wall time (at least ``max_lag_s`` of
        simulated time). A behavior starved of CPU votes late but votes; one cut off by
        the network (or dead) is silent, and the world must not wait for it: the vehicle
        host's own traffic goes on, and the arbiters drop its votes as they age. (The
        median, not the longest: the gap of an earlier cut must not make a later one
        look like a slow vote.)"""
        gaps = self._wall_gaps.get(src)
        floor = (self.max_lag_s or 0.0) / self.speedup
        window = max(floor, 1.5 * statistics.median(gaps)) if gaps else floor
        return wall - self._arrived.get(src, -math.inf) <= window

    def period_ns(self, src: str) -> int | None:
        """A behavior's vote period (simulated ns), once two of its votes were seen."""
        gaps = self._gaps.get(src)
        return min(gaps) if gaps else None

    def lagging(self) -> list[str]:
        """Who fell more than ``max_lag_s`` of simulated time behind: ``arbiters`` (their
        newest report is that old), ``bridge`` (its newest actuator command) and
        ``behavior:<name>`` (its newest vote on any ``votes/*/<name>`` is that much
        older than its own period); never before the first message from each (for a
        behavior, before its period is known), nor after waiting for it timed out, nor
        for a behavior whose votes stopped coming (:meth:`still_voting`)."""
        for _, rep in self._reports.drain():
            self._hear("arbiters", rep.stamp_ns)
        wall = time.monotonic()
        for key, data in self._votes.inbox.drain():
            try:
                stamp = _VOTE_STAMP.decode(data).header.stamp_ns
            except msgspec.DecodeError:  # not a vote: the arbiters count and refuse it
                continue
            self._hear_vote(key.rsplit("/", 2)[-1], stamp, wall)
        self._take_command()
        if self.max_lag_s is None:
            return []
        now, lag = self.sim_ns(), self.max_lag_s * NS
        out = []
        for src, ns in self.heard.items():
            if ns == self._gave_up.get(src):
                continue
            if src.startswith("behavior:"):
                period = self.period_ns(src)
                if period is None or now - ns <= lag + period:
                    continue
                if not self.still_voting(src, wall):
                    continue
            elif now - ns <= lag:
                continue
            out.append(src)
        return out

    def behind(self) -> bool:
        """Whether an arbiter or the bridge is behind (see :meth:`lagging`)."""
        return bool(self.lagging())

    async def run(self) -> None:
        """Step the world, paced on the wall clock at ``speedup``; when the other
        processes (the arbiters, the vehicle bridge, the behaviors) fall behind
        simulated time (a loaded machine), hold the clock until they catch up, as Gazebo's real-time
        factor drops. A hold lasts at most
        ``max_hold_s``: when no newer report comes by then (a dead arbiter), the world
        goes on without waiting until one does (the vehicle stops by itself)."""
        loop = asyncio.get_running_loop()
        start = t0 = loop.time()
        self._publish_clock()
        while True:
            self.tick()
            held = 0.0
            while lagging := self.lagging():
                if held >= self.max_hold_s:  # nobody reports any more: go on without them
                    for src in lagging:
                        self._gave_up[src] = self.heard[src]
                    self.log.info(
                        "held the clock %.1f s for %s: going on without them",
                        held,
                        ", ".join(lagging),
                    )
                    break
                await asyncio.sleep(self.dt / self.speedup)
                held += self.dt / self.speedup
            if held:
                self.held_s += held
                start += held  # pace on from here: no burst to catch up
            wall = loop.time() - t0
            self.real_time_factor = self.world.t / wall if wall > 0 else 0.0
            step = self.dt / self.speedup
            new_start, delay = pace(start, self.steps * step, loop.time(), MAX_LATE_STEPS * step)
            self.late_s += new_start - start
            start = new_start
            if delay > 0:
                await asyncio.sleep(delay)
            elif self.steps % 20 == 0:
                await asyncio.sleep(0)  # never starve the loop when running behind

    def _step_head(self) -> None:
        head = self.head
        assert head is not None
        fresh = self._head_cmd.drain()
        if fresh:
            cmd = fresh[-1][1]
            head.command(cmd.pan, cmd.tilt)
        head.step(self.dt)
        if self.steps % self.state_every == 0:
            p, t = head.rates
            self._head_pub.publish(
                HeadState(
                    stamp_ns=self.sim_ns(), pan=head.pan, tilt=head.tilt, pan_rate=p, tilt_rate=t
                )
            )
        if self.steps % self.look_every == 0:
            s, hp = self.world.state, self.head_params
            tilt = math.radians(hp["forward_tilt_deg"])
            sweep = sweep_pan(self.world.t, math.radians(hp["sweep_deg"]), hp["sweep_period_s"])
            for name, (pan, tl) in (
                ("head", (head.pan, head.tilt)),
                ("forward", (0.0, tilt)),
                ("sweep", (sweep, tilt)),
            ):
                fp = world_footprint(self.head_model, pan, tl, s.x, s.y, s.theta)
                self.coverage[name].look(fp, self.world.t)

    def coverage_metrics(self) -> dict[str, dict[str, float]]:
        """Per camera: the fraction of the route seen ``lead_m`` ahead (``route_seen``),
        the mean distance at which the obstacles were first seen (``obstacles_seen_at_m``)
        and the area seen (``area_seen_m2``)."""
        if self.head is None:
            return {}
        traj = self.world.trajectory
        lead = self.head_params["lead_m"]
        outlines = obstacle_outlines(self.scenario)
        out: dict[str, dict[str, float]] = {
            "route_seen": {},
            "obstacles_seen_at_m": {},
            "area_seen_m2": {},
        }
        for name, cov in self.coverage.items():
            out["route_seen"][name] = round(cov.route_seen(traj, lead), 4)
            dists = cov.obstacle_first_seen(traj, outlines)
            out["obstacles_seen_at_m"][name] = round(sum(dists) / len(dists), 3) if dists else 0.0
            out["area_seen_m2"][name] = round(cov.area_seen(), 1)
        return out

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

    def status_message(self, final: bool = False) -> SimStatus:
        w = self.world
        s = w.state
        head: dict[str, object] = {}
        if self.head is not None:
            head = {"head_pan": self.head.pan, "head_tilt": self.head.tilt}
            # Scoring the coverage costs a few ms: once per simulated second is enough.
            if self._coverage_t is None or w.t - self._coverage_t >= 1.0 or final:
                self._coverage_t = w.t
                self._coverage = self.coverage_metrics()
            head.update(self._coverage)
        return SimStatus(
            **head,  # type: ignore[arg-type]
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

    def publish_status(self, final: bool = False) -> None:
        self._status_pub.publish(self.status_message(final))

    async def teardown(self) -> None:
        if hasattr(self, "_status_pub"):
            self.publish_status(final=True)


def head_model(params: dict[str, float]) -> HeadModel:
    """The camera model of a ``head = {...}`` parameter table (ValueError on an unknown key)."""
    unknown = sorted(set(params) - set(HEAD_DEFAULTS))
    if unknown:
        raise ValueError(f"head: unknown parameter {unknown[0]!r} (known: {sorted(HEAD_DEFAULTS)})")
    p = {**HEAD_DEFAULTS, **{k: float(v) for k, v in params.items()}}
    r = math.radians
    return HeadModel(
        height=p["height"],
        mount_x=p["mount_x"],
        mount_y=p["mount_y"],
        hfov=r(p["hfov_deg"]),
        vfov=r(p["vfov_deg"]),
        range_min=p["range_min"],
        range_max=p["range_max"],
    )


def obstacle_outlines(scenario: object) -> list[np.ndarray]:
    """World outlines of a scenario's obstacles (circles sampled at 16 points)."""
    out = []
    for c in getattr(scenario, "circles", []):
        a = np.linspace(0, 2 * math.pi, 16, endpoint=False)
        out.append(np.column_stack([c.x + c.radius * np.cos(a), c.y + c.radius * np.sin(a)]))
    for p in getattr(scenario, "polygons", []):
        out.append(np.asarray(p.points, dtype=np.float64))
    return out
