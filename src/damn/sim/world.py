"""Simulator world dynamics: obstacles, vehicle model, range sensor, stepping, collisions.

This module holds :class:`World`, its snapshots :class:`SimState` (the vehicle) and
:class:`SimScan` (a range scan), and :func:`obstacle_points`. It is pure numpy: no I/O,
no networking, no asyncio. A simulator process (:mod:`damn.sim.node`) wraps
:class:`World` and publishes what it sees as the wire types
:class:`damn.messages.VehicleState` and :class:`damn.messages.RangeScan`.

The obstacles live in :mod:`damn.sim.obstacles`, the scenario schema in
:mod:`damn.sim.scenario`, scenario files in :mod:`damn.sim.files` and scenario
generation in :mod:`damn.sim.generate`; their public names are re-exported here too.

Frames and units
----------------
* World frame: x east (m), y north (m), heading ``theta`` CCW from +x (rad).
* Vehicle frame: x forward (m), y left (m), origin at the vehicle reference point, which is
  both the centre of the collision circle and the range-sensor origin.
* Curvature ``kappa`` (1/m) is positive for a LEFT turn; turn radius is ``1/|kappa|`` (m).
* Speed in m/s (forward positive), time in s, angles in rad.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar, Final

import numpy as np
from numpy.typing import NDArray

from damn.geometry import beam_angles, scan_points, wrap_angle
from damn.sim.files import ScenarioError, load_scenario, save_scenario, scenario_to_toml
from damn.sim.generate import SCENARIO_KINDS, ScenarioKind, free_path_exists, generate_scenario
from damn.sim.obstacles import CircleObstacle, ObstacleMap, PolygonObstacle
from damn.sim.scenario import (
    Pose,
    Road,
    RoadProjection,
    Scenario,
    SensorParams,
    VehicleParams,
)

__all__ = [
    "SCENARIO_KINDS",
    "CircleObstacle",
    "ObstacleMap",
    "PolygonObstacle",
    "Pose",
    "Road",
    "RoadProjection",
    "Scenario",
    "ScenarioError",
    "ScenarioKind",
    "SensorParams",
    "SimScan",
    "SimState",
    "VehicleParams",
    "World",
    "free_path_exists",
    "generate_scenario",
    "load_scenario",
    "obstacle_points",
    "save_scenario",
    "scenario_to_toml",
]

FloatArray = NDArray[np.float64]


# =============================================================================== state & scan


@dataclass(frozen=True, slots=True)
class SimState:
    """A snapshot of the simulated vehicle, returned by :meth:`World.step`."""

    x: float  # world frame (m)
    y: float  # world frame (m)
    theta: float  # heading, CCW from +x (rad), wrapped to [-pi, pi]
    speed: float  # actual speed (m/s), forward positive
    curvature: float  # actual curvature (1/m), positive = left
    t: float  # simulation time (s)


@dataclass(frozen=True, slots=True, eq=False)
class SimScan:
    """One planar range scan, taken by :meth:`World.scan`.

    Beam ``i`` points at ``angle_min + i * angle_increment`` (rad, vehicle frame, 0 =
    straight ahead, positive = left); ``ranges[i]`` (m, float32) equals ``max_range`` when
    the beam has no return. ``pose`` is the world pose of the sensor at ``stamp`` (s).
    """

    angle_min: float  # (rad), vehicle frame
    angle_increment: float  # (rad)
    ranges: NDArray[np.float32]  # (m), shape (beams,)
    max_range: float  # (m)
    stamp: float  # simulation time (s)
    pose: Pose  # world frame

    def angles(self) -> FloatArray:
        """Beam angles (rad, vehicle frame), shape ``(beams,)``."""
        return beam_angles(self.angle_min, self.angle_increment, self.ranges.size)


def obstacle_points(scan: SimScan) -> FloatArray:
    """Return the hit points of ``scan`` in the vehicle frame (x forward, y left, m),
    shape ``(N, 2)``, for beams with a return (``range < max_range``)."""
    return scan_points(scan.ranges, scan.angle_min, scan.angle_increment, scan.max_range)


# =============================================================================== world


class World:
    """A running simulation of one vehicle in one scenario.

    Create it with a scenario and a seed (all randomness -- sensor noise -- comes from
    ``np.random.default_rng(seed)``, so equal seeds and equal call sequences give
    identical runs), then call :meth:`step` at the control rate and :meth:`scan` whenever
    a range scan is due.

    Collisions: whenever the vehicle circle first touches an obstacle or wall (a contact
    episode starts) ``collisions`` increments, the contact point is recorded and the
    vehicle stops (speed 0). While in contact, motion that would push it deeper is
    refused (speed stays 0); motion that reduces penetration is allowed, and the episode
    ends when clearance becomes positive again. A vehicle starting in contact counts one
    episode.
    """

    #: Longest integration substep (s); longer ``dt`` values are split evenly.
    MAX_SUBSTEP: ClassVar[float] = 0.02

    def __init__(self, scenario: Scenario, seed: int = 0) -> None:
        """Place the vehicle at ``scenario.start`` at rest, time 0."""
        self.scenario: Final[Scenario] = scenario
        self.seed: Final[int] = seed
        self.rng: Final[np.random.Generator] = np.random.default_rng(seed)
        self.obstacles: Final[ObstacleMap] = ObstacleMap.from_scenario(scenario)
        self._vp = scenario.vehicle
        self._sp = scenario.sensor
        self._beam_angles = scenario.sensor.angles()  # vehicle frame (rad)
        self._x = scenario.start.x  # world frame (m)
        self._y = scenario.start.y
        self._theta = wrap_angle(scenario.start.theta)  # (rad)
        self._speed = 0.0  # (m/s)
        self._curv = 0.0  # (1/m)
        self._t = 0.0  # (s)
        self._gx, self._gy = scenario.goal
        self._clear = self.obstacles.signed_distance(self._x, self._y) - self._vp.radius
        #: True while the vehicle circle touches an obstacle or wall.
        self.in_collision: bool = self._clear <= 0.0
        #: Number of contact episodes so far.
        self.collisions: int = 1 if self.in_collision else 0
        #: Smallest clearance (m) seen at any substep so far (negative = penetration).
        self.min_clearance: float = self._clear
        #: Path length driven (m).
        self.distance_travelled: float = 0.0
        #: Latched once the vehicle centre comes within ``goal_tolerance`` of the goal.
        self.goal_reached: bool = self.distance_to_goal() <= scenario.goal_tolerance
        #: Simulation time (s) when the goal was first reached, else None.
        self.goal_time: float | None = 0.0 if self.goal_reached else None
        self._traj: list[tuple[float, float, float]] = [(self._x, self._y, 0.0)]
        self._contacts: list[tuple[float, float, float]] = []
        if self.in_collision:
            self._contacts.append((self._x, self._y, 0.0))

    # ------------------------------------------------------------------ read-only views

    @property
    def state(self) -> SimState:
        """The current vehicle state."""
        return SimState(self._x, self._y, self._theta, self._speed, self._curv, self._t)

    @property
    def pose(self) -> Pose:
        """The current world pose of the vehicle."""
        return Pose.model_construct(x=self._x, y=self._y, theta=self._theta)

    @property
    def t(self) -> float:
        """Simulation time (s)."""
        return self._t

    @property
    def trajectory(self) -> FloatArray:
        """Poses after every :meth:`step` (plus the start): array ``(N, 3)`` of
        ``x, y`` (m, world) and ``t`` (s)."""
        return np.asarray(self._traj, dtype=np.float64).reshape(-1, 3)

    @property
    def collision_points(self) -> FloatArray:
        """Where each contact episode began: array ``(K, 3)`` of ``x, y`` (m) and ``t`` (s)."""
        return np.asarray(self._contacts, dtype=np.float64).reshape(-1, 3)

    @property
    def timed_out(self) -> bool:
        """True once simulation time reaches ``scenario.time_limit``."""
        return self._t >= self.scenario.time_limit

    @property
    def done(self) -> bool:
        """True when the goal was reached or the time limit expired."""
        return self.goal_reached or self.timed_out

    def clearance(self) -> float:
        """Current distance (m) from the vehicle circle to the nearest obstacle or wall
        (negative while penetrating)."""
        return self._clear

    def distance_to_goal(self) -> float:
        """Current distance (m) from the vehicle reference point to the goal."""
        return math.hypot(self._gx - self._x, self._gy - self._y)

    def road_offset(
        self, x: float | None = None, y: float | None = None
    ) -> tuple[float, float] | None:
        """Signed lateral offset (m, left of the road direction positive) from the road
        centerline and the road heading (rad) at the nearest centerline point, for world
        point ``(x, y)`` (default: the vehicle); ``None`` when the scenario has no road."""
        road = self.scenario.road
        if road is None:
            return None
        p = road.project(self._x if x is None else x, self._y if y is None else y)
        return p.offset, p.heading

    def metrics(self) -> dict[str, float]:
        """Run summary: time (s), collisions, min clearance (m), distance travelled (m),
        distance to goal (m), goal reached (0/1) and goal time (s, NaN if not reached)."""
        return {
            "t": self._t,
            "collisions": float(self.collisions),
            "min_clearance": self.min_clearance,
            "distance_travelled": self.distance_travelled,
            "distance_to_goal": self.distance_to_goal(),
            "goal_reached": float(self.goal_reached),
            "goal_time": math.nan if self.goal_time is None else self.goal_time,
        }

    # ------------------------------------------------------------------ stepping

    def step(self, dt: float, cmd_curvature: float, cmd_speed: float) -> SimState:
        """Advance the simulation by ``dt`` (s) under the given commands and return the new state.

        ``cmd_curvature`` (1/m) is clipped to ``+-max_curvature`` and ``cmd_speed`` (m/s) to
        ``[-max_reverse_speed, max_speed]``. Actual curvature and speed follow their
        commands through first-order lags (``steer_time_constant``,
        ``speed_time_constant``) whose rates are limited by ``max_curvature_rate`` and
        ``max_accel``. The kinematic bicycle model is integrated in substeps of at most
        :attr:`MAX_SUBSTEP`; collisions are checked after each substep.
        """
        if not (math.isfinite(dt) and math.isfinite(cmd_curvature) and math.isfinite(cmd_speed)):
            raise ValueError(
                f"non-finite step input: dt={dt}, curvature={cmd_curvature}, speed={cmd_speed}"
            )
        if dt < 0.0:
            raise ValueError(f"dt must be >= 0 s, got {dt}")
        if dt == 0.0:
            return self.state
        vp = self._vp
        k_cmd = min(max(cmd_curvature, -vp.max_curvature), vp.max_curvature)
        v_cmd = min(max(cmd_speed, -vp.max_reverse_speed), vp.max_speed)
        n = max(1, math.ceil(dt / self.MAX_SUBSTEP - 1e-9))
        h = dt / n  # substep (s)
        a_k = math.exp(-h / vp.steer_time_constant) if vp.steer_time_constant > 0.0 else 0.0
        a_v = math.exp(-h / vp.speed_time_constant) if vp.speed_time_constant > 0.0 else 0.0
        dk_max = vp.max_curvature_rate * h  # (1/m per substep)
        dv_max = vp.max_accel * h  # (m/s per substep)
        t_end = self._t + dt
        for i in range(n):
            # Actuators: exact first-order lag toward the command, then rate limits.
            dk = (k_cmd - self._curv) * (1.0 - a_k)
            self._curv += min(max(dk, -dk_max), dk_max)
            dv = (v_cmd - self._speed) * (1.0 - a_v)
            self._speed += min(max(dv, -dv_max), dv_max)
            self._t = t_end if i == n - 1 else self._t + h
            v = self._speed
            if v == 0.0:
                continue
            # Kinematic bicycle, midpoint-heading integration (second order).
            dth = v * self._curv * h
            th_mid = self._theta + 0.5 * dth
            nx = self._x + v * math.cos(th_mid) * h
            ny = self._y + v * math.sin(th_mid) * h
            c_new = self.obstacles.signed_distance(nx, ny) - vp.radius
            if c_new <= 0.0:
                if not self.in_collision:
                    # Contact episode starts: move only up to the contact point, then stop.
                    frac, nx, ny, c_new = self._contact_point(nx, ny, c_new)
                    dth *= frac
                    self.collisions += 1
                    self.in_collision = True
                    self._contacts.append((nx, ny, self._t))
                    self._speed = 0.0
                elif c_new < self._clear:
                    # Still in contact and pushing deeper: refuse the motion.
                    self._speed = 0.0
                    continue
            else:
                self.in_collision = False
            self.distance_travelled += math.hypot(nx - self._x, ny - self._y)
            self._x, self._y = nx, ny
            self._theta = wrap_angle(self._theta + dth)
            self._clear = c_new
            if c_new < self.min_clearance:
                self.min_clearance = c_new
            if not self.goal_reached and self.distance_to_goal() <= self.scenario.goal_tolerance:
                self.goal_reached = True
                self.goal_time = self._t
        self._traj.append((self._x, self._y, self._t))
        return self.state

    def _contact_point(
        self, nx: float, ny: float, c_new: float
    ) -> tuple[float, float, float, float]:
        """Bisect the straight move from the current position to ``(nx, ny)`` for the first
        point in contact; returns ``(fraction, x, y, clearance)`` with clearance <= 0."""
        x0, y0 = self._x, self._y
        lo, hi = 0.0, 1.0
        hx, hy, hc = nx, ny, c_new
        for _ in range(14):
            mid = 0.5 * (lo + hi)
            mx = x0 + mid * (nx - x0)
            my = y0 + mid * (ny - y0)
            mc = self.obstacles.signed_distance(mx, my) - self._vp.radius
            if mc <= 0.0:
                hi, hx, hy, hc = mid, mx, my, mc
            else:
                lo = mid
        return hi, hx, hy, hc

    # ------------------------------------------------------------------ sensing

    def scan(self) -> SimScan:
        """Take a range scan from the current pose.

        Rays are cast analytically against circles and polygon edges (and walls); returns
        get Gaussian noise ``sensor.noise_std`` (m) from the world's rng and are clipped to
        ``[0, max_range]``; beams without a return report exactly ``max_range``.
        """
        sp = self._sp
        ranges = self.obstacles.raycast(
            self._x, self._y, self._beam_angles + self._theta, sp.max_range
        )
        if sp.noise_std > 0.0:
            hit = ranges < sp.max_range
            noise = self.rng.normal(0.0, sp.noise_std, ranges.shape)
            ranges = np.where(hit, np.clip(ranges + noise, 0.0, sp.max_range), ranges)
        return SimScan(
            angle_min=sp.angle_min,
            angle_increment=sp.angle_increment,
            ranges=ranges.astype(np.float32),
            max_range=sp.max_range,
            stamp=self._t,
            pose=self.pose,
        )
