"""Simulator scenario schema: the map, start, goal, vehicle and sensor of a run.

The pydantic models (:class:`Scenario` and its parts; the obstacle shapes are those of
:mod:`damn.sim.obstacles`). Pure numpy + pydantic, no I/O: scenario files are read and
written by :mod:`damn.sim.files`, generated scenarios come from :mod:`damn.sim.generate`.
Frames and units are those of :mod:`damn.sim.world`.
"""

from __future__ import annotations

import math
from typing import Final, NamedTuple

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from damn.geometry import beam_angles
from damn.sim.obstacles import CircleObstacle, ObstacleMap, PolygonObstacle

__all__ = [
    "CircleObstacle",
    "PolygonObstacle",
    "Pose",
    "Road",
    "RoadProjection",
    "Scenario",
    "SensorParams",
    "VehicleParams",
]

FloatArray = NDArray[np.float64]

_TWO_PI: Final[float] = 2.0 * math.pi


class RoadProjection(NamedTuple):
    """Where a point projects onto a road centerline (see :meth:`Road.project`)."""

    offset: float  # signed lateral offset from the centerline (m), LEFT of travel positive
    heading: float  # centerline heading at the nearest point (rad, CCW from +x)
    station: float  # arc length along the centerline to the nearest point (m)


class Road(BaseModel):
    """A road: a centerline polyline (world frame, m, in direction of travel) and a width.

    Roads are not obstacles; they are drawn by the renderer and used by road-following
    behaviors through :meth:`project` / :meth:`World.road_offset`.
    """

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    points: list[tuple[float, float]] = Field(min_length=2)
    width: float = Field(gt=0.0)  # full width (m)

    @field_validator("points")
    @classmethod
    def _check_segments(cls, v: list[tuple[float, float]]) -> list[tuple[float, float]]:
        for i in range(len(v) - 1):
            if math.hypot(v[i + 1][0] - v[i][0], v[i + 1][1] - v[i][1]) < 1e-9:
                raise ValueError(f"road points {i} and {i + 1} coincide (zero-length segment)")
        return v

    @property
    def length(self) -> float:
        """Total centerline length (m)."""
        pts = np.asarray(self.points, dtype=np.float64)
        return float(np.sum(np.hypot(*np.diff(pts, axis=0).T)))

    def project(self, x: float, y: float) -> RoadProjection:
        """Project world point ``(x, y)`` (m) onto the centerline.

        Returns the signed lateral offset (m, left of the direction of travel positive),
        the segment heading at the nearest point (rad) and the station (m along the road).
        """
        pts = np.asarray(self.points, dtype=np.float64)
        a = pts[:-1]
        e = pts[1:] - a
        len2 = np.sum(e * e, axis=1)
        px = x - a[:, 0]
        py = y - a[:, 1]
        t = np.clip((px * e[:, 0] + py * e[:, 1]) / len2, 0.0, 1.0)
        dx = px - t * e[:, 0]
        dy = py - t * e[:, 1]
        i = int(np.argmin(dx * dx + dy * dy))
        seg_len = math.sqrt(float(len2[i]))
        ex, ey = float(e[i, 0]) / seg_len, float(e[i, 1]) / seg_len
        # Signed offset: cross(direction, point - nearest) > 0 when the point is to the left.
        offset = ex * float(dy[i]) - ey * float(dx[i])
        station = float(np.sum(np.sqrt(len2[:i]))) + float(t[i]) * seg_len
        return RoadProjection(offset=offset, heading=math.atan2(ey, ex), station=station)


class VehicleParams(BaseModel):
    """Kinematic limits and actuator dynamics of the simulated Ackermann vehicle."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    wheelbase: float = Field(default=0.5, gt=0.0)  # (m); steering angle = atan(wheelbase*kappa)
    radius: float = Field(default=0.35, gt=0.0)  # collision circle radius (m)
    max_curvature: float = Field(default=0.5, gt=0.0)  # |kappa| limit (1/m)
    max_speed: float = Field(default=1.5, gt=0.0)  # forward speed limit (m/s)
    max_reverse_speed: float = Field(default=0.6, ge=0.0)  # reverse limit (m/s); 0 = no reverse
    max_accel: float = Field(default=1.0, gt=0.0)  # |dv/dt| limit (m/s^2)
    max_curvature_rate: float = Field(default=1.0, gt=0.0)  # |dkappa/dt| limit (1/m/s)
    steer_time_constant: float = Field(default=0.15, ge=0.0)  # first-order curvature lag (s)
    speed_time_constant: float = Field(default=0.3, ge=0.0)  # first-order speed lag (s)

    def steering_angle(self, curvature: float) -> float:
        """Front-wheel steering angle (rad) that produces ``curvature`` (1/m)."""
        return math.atan(self.wheelbase * curvature)


class SensorParams(BaseModel):
    """A planar range sensor (lidar-like) at the vehicle reference point.

    Beams are evenly spread over ``fov`` (rad), centred on the vehicle heading; beam ``i``
    is at ``-fov/2 + i * fov/(beams-1)`` in the vehicle frame (for a full 2*pi ``fov`` the
    increment is ``2*pi/beams`` so the first and last beams do not coincide).
    """

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    beams: int = Field(default=61, ge=1)
    fov: float = Field(default=math.pi, gt=0.0, le=_TWO_PI)  # field of view (rad)
    max_range: float = Field(default=8.0, gt=0.0)  # (m); beams without a return report this
    noise_std: float = Field(default=0.0, ge=0.0)  # Gaussian range noise on returns (m)

    @property
    def angle_min(self) -> float:
        """Angle of beam 0 in the vehicle frame (rad)."""
        return -0.5 * self.fov

    @property
    def angle_increment(self) -> float:
        """Angle between consecutive beams (rad); 0 for a single beam."""
        if self.beams == 1:
            return 0.0
        if self.fov >= _TWO_PI - 1e-9:
            return self.fov / self.beams
        return self.fov / (self.beams - 1)

    def angles(self) -> FloatArray:
        """Beam angles in the vehicle frame (rad), shape ``(beams,)``."""
        return beam_angles(self.angle_min, self.angle_increment, self.beams)


class Pose(BaseModel):
    """A planar pose: position (m) and heading ``theta`` (rad, CCW from +x), world frame."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    x: float
    y: float
    theta: float = 0.0


class Scenario(BaseModel):
    """Everything a simulation run needs: map, start, goal, vehicle and sensor.

    Load one with :func:`load_scenario`, or create one with :func:`generate_scenario`.
    ``bounds = (xmin, ymin, xmax, ymax)`` (m, world frame) is the arena; when
    ``bounds_are_walls`` it is a solid wall: the sensor sees it and touching it counts as
    a collision. Validation checks that start and goal lie inside the bounds and not
    inside any obstacle (a point test; see :meth:`point_clearance` for the vehicle body).
    """

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    name: str = Field(min_length=1)
    description: str = ""
    bounds: tuple[float, float, float, float]  # (xmin, ymin, xmax, ymax) (m)
    start: Pose
    goal: tuple[float, float]  # world frame (m)
    goal_tolerance: float = Field(default=0.7, gt=0.0)  # goal reached within this (m)
    time_limit: float = Field(default=120.0, gt=0.0)  # run budget (s)
    bounds_are_walls: bool = True
    circles: list[CircleObstacle] = Field(default_factory=list)
    polygons: list[PolygonObstacle] = Field(default_factory=list)
    road: Road | None = None
    vehicle: VehicleParams = Field(default_factory=VehicleParams)
    sensor: SensorParams = Field(default_factory=SensorParams)

    @field_validator("bounds")
    @classmethod
    def _check_bounds(
        cls, v: tuple[float, float, float, float]
    ) -> tuple[float, float, float, float]:
        xmin, ymin, xmax, ymax = v
        if not (xmin < xmax and ymin < ymax):
            raise ValueError(
                f"bounds must be (xmin, ymin, xmax, ymax) with xmin < xmax and ymin < ymax, got {v}"
            )
        return v

    @model_validator(mode="after")
    def _check_start_goal(self) -> Scenario:
        xmin, ymin, xmax, ymax = self.bounds
        for label, (px, py) in (("start", (self.start.x, self.start.y)), ("goal", self.goal)):
            if not (xmin < px < xmax and ymin < py < ymax):
                raise ValueError(f"{label} ({px:g}, {py:g}) is outside bounds {self.bounds}")
            for i, c in enumerate(self.circles):
                if c.contains(px, py):
                    raise ValueError(f"{label} ({px:g}, {py:g}) is inside circles[{i}]")
            for i, p in enumerate(self.polygons):
                if p.contains(px, py):
                    raise ValueError(f"{label} ({px:g}, {py:g}) is inside polygons[{i}]")
        return self

    def point_clearance(self, x: float, y: float) -> float:
        """Distance (m) from the vehicle circle centred at world ``(x, y)`` to the nearest
        obstacle (or wall); negative when the vehicle would overlap it."""
        return ObstacleMap.from_scenario(self).signed_distance(x, y) - self.vehicle.radius

    def with_random_clutter(
        self,
        seed: int,
        n: int,
        *,
        radius_range: tuple[float, float] = (0.3, 0.9),
        margin: float = 1.0,
        name: str | None = None,
    ) -> Scenario:
        """Return a copy with ``n`` extra random circles (deterministic from ``seed``).

        Circles are placed uniformly within the bounds, keeping at least ``margin`` (m)
        of free space around the vehicle circle at the start and at the goal.
        """
        rng = np.random.default_rng(seed)
        xmin, ymin, xmax, ymax = self.bounds
        keep = self.vehicle.radius + margin
        added: list[CircleObstacle] = []
        attempts = 0
        while len(added) < n:
            attempts += 1
            if attempts > 1000 * max(n, 1):
                raise RuntimeError(f"could not place {n} clutter circles in {self.name!r}")
            r = float(rng.uniform(*radius_range))
            cx = float(rng.uniform(xmin + r, xmax - r))
            cy = float(rng.uniform(ymin + r, ymax - r))
            if math.hypot(cx - self.start.x, cy - self.start.y) < r + keep:
                continue
            if math.hypot(cx - self.goal[0], cy - self.goal[1]) < r + keep:
                continue
            added.append(CircleObstacle(x=cx, y=cy, radius=r))
        data = self.model_dump()
        data["circles"] = [*data["circles"], *(c.model_dump() for c in added)]
        data["name"] = name or self.name
        return Scenario.model_validate(data)
