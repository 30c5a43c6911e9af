"""Simulator core: scenario model, vehicle model, range sensor, world stepping, collisions.

This module is pure numpy + pydantic: no I/O besides reading/writing scenario files, no
networking, no asyncio. A simulator process wraps :class:`World` and publishes its state
and scans on the message bus.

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
import os
import tomllib
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Final, Literal, NamedTuple, get_args

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from damn.geometry import beam_angles, scan_points

__all__ = [
    "SCENARIO_KINDS",
    "CircleObstacle",
    "ObstacleMap",
    "PolygonObstacle",
    "Pose",
    "RangeScan",
    "Road",
    "RoadProjection",
    "Scenario",
    "ScenarioError",
    "ScenarioKind",
    "SensorParams",
    "VehicleParams",
    "VehicleState",
    "World",
    "free_path_exists",
    "generate_scenario",
    "load_scenario",
    "obstacle_points",
    "save_scenario",
    "scenario_to_toml",
]

FloatArray = NDArray[np.float64]

_TWO_PI: Final[float] = 2.0 * math.pi
_EPS: Final[float] = 1e-12


# =============================================================================== scenario model


def _polygon_area(points: Sequence[tuple[float, float]]) -> float:
    """Signed shoelace area (m^2), positive for CCW vertex order."""
    area = 0.0
    n = len(points)
    for i in range(n):
        x0, y0 = points[i]
        x1, y1 = points[(i + 1) % n]
        area += x0 * y1 - x1 * y0
    return 0.5 * area


def _point_in_polygon(x: float, y: float, points: Sequence[tuple[float, float]]) -> bool:
    """Even-odd rule point containment (world frame, m)."""
    inside = False
    n = len(points)
    for i in range(n):
        ax, ay = points[i]
        bx, by = points[(i + 1) % n]
        if (ay > y) != (by > y) and x < ax + (y - ay) * (bx - ax) / (by - ay):
            inside = not inside
    return inside


class CircleObstacle(BaseModel):
    """A solid disc obstacle (a ``[[circles]]`` table in scenario files)."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    x: float  # centre, world frame (m)
    y: float  # centre, world frame (m)
    radius: float = Field(gt=0.0)  # (m)

    def contains(self, x: float, y: float) -> bool:
        """True when world point ``(x, y)`` (m) lies strictly inside the disc."""
        return math.hypot(x - self.x, y - self.y) < self.radius


class PolygonObstacle(BaseModel):
    """A solid simple polygon obstacle (a ``[[polygons]]`` table in scenario files).

    ``points`` are world-frame vertices (m) in either winding order; at least 3, with
    non-zero area. Self-intersecting outlines are not rejected but use the even-odd rule.
    """

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    points: list[tuple[float, float]] = Field(min_length=3)

    @field_validator("points")
    @classmethod
    def _check_area(cls, v: list[tuple[float, float]]) -> list[tuple[float, float]]:
        if abs(_polygon_area(v)) < 1e-9:
            raise ValueError("polygon has zero area (collinear or repeated vertices)")
        return v

    def contains(self, x: float, y: float) -> bool:
        """True when world point ``(x, y)`` (m) lies inside the polygon (even-odd rule)."""
        return _point_in_polygon(x, y, self.points)

    def centroid_and_radius(self) -> tuple[float, float, float]:
        """Vertex centroid ``(cx, cy)`` and the radius of the circle around it enclosing
        every vertex (all m); a cheap conservative bounding circle."""
        pts = np.asarray(self.points, dtype=np.float64)
        c = pts.mean(axis=0)
        r = float(np.max(np.hypot(pts[:, 0] - c[0], pts[:, 1] - c[1])))
        return float(c[0]), float(c[1]), r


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
    max_reverse_speed: float = Field(default=0.0, ge=0.0)  # reverse limit (m/s); 0 = no reverse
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


class ScenarioError(ValueError):
    """A scenario file could not be read or is invalid; the message names file and field."""


def load_scenario(path_or_name: str | os.PathLike[str]) -> Scenario:
    """Load a scenario from a TOML file, or a bundled scenario by bare name.

    A :class:`~pathlib.Path`, or a string ending in ``.toml`` or containing a path
    separator, is read as a file; any other string (``"default"``) is resolved with
    :func:`damn.scenarios.scenario_path`. A missing top-level ``name`` defaults to the
    file stem. Raises :class:`ScenarioError` for malformed TOML or invalid content (the
    message lists each offending field), ``FileNotFoundError`` when nothing is found.
    ``gen:<kind>:<seed>`` generates one with :func:`generate_scenario` instead.
    """
    if isinstance(path_or_name, str) and path_or_name.startswith("gen:"):
        _, kind, seed = [*path_or_name.split(":"), "0"][:3]
        try:
            return generate_scenario(kind, int(seed))
        except ValueError as exc:
            raise ScenarioError(f"{path_or_name}: {exc}") from exc
    if isinstance(path_or_name, str) and not (
        path_or_name.endswith(".toml") or "/" in path_or_name or os.sep in path_or_name
    ):
        from damn.scenarios import scenario_path

        path = scenario_path(path_or_name)
    else:
        path = Path(path_or_name)
    try:
        with path.open("rb") as fh:
            data = tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{path}: invalid TOML: {exc}") from exc
    data.setdefault("name", path.stem)
    try:
        return Scenario.model_validate(data)
    except ValidationError as exc:
        raise ScenarioError(f"{path}: {exc}") from exc


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, str):
        # JSON string escapes are a subset of TOML basic-string escapes.
        import json

        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def scenario_to_toml(scenario: Scenario) -> str:
    """Serialize ``scenario`` to TOML text that :func:`load_scenario` reads back equal."""
    data = scenario.model_dump()
    lines: list[str] = []
    tables = ("start", "vehicle", "sensor", "road")
    arrays = ("circles", "polygons")
    for key, value in data.items():
        if key not in tables and key not in arrays:
            lines.append(f"{key} = {_toml_value(value)}")
    for key in tables:
        if data[key] is None:
            continue
        lines.append("")
        lines.append(f"[{key}]")
        for k, v in data[key].items():
            lines.append(f"{k} = {_toml_value(v)}")
    for key in arrays:
        for item in data[key]:
            lines.append("")
            lines.append(f"[[{key}]]")
            for k, v in item.items():
                lines.append(f"{k} = {_toml_value(v)}")
    return "\n".join(lines) + "\n"


def save_scenario(scenario: Scenario, path: str | os.PathLike[str]) -> None:
    """Write ``scenario`` as a TOML file at ``path`` (see :func:`scenario_to_toml`)."""
    Path(path).write_text(scenario_to_toml(scenario), encoding="utf-8")


# =============================================================================== geometry


class ObstacleMap:
    """Precomputed obstacle geometry for fast signed-distance queries and ray casting.

    Build once per scenario (``ObstacleMap.from_scenario``); all queries are in the world
    frame (m). Signed distance is the distance from a point to the nearest obstacle
    surface, negative inside an obstacle (or outside the arena when the bounds are walls),
    ``inf`` when there is nothing at all.
    """

    def __init__(
        self,
        circles: Sequence[CircleObstacle] = (),
        polygons: Sequence[PolygonObstacle] = (),
        walls: tuple[float, float, float, float] | None = None,
    ) -> None:
        """``walls`` is an optional solid arena boundary ``(xmin, ymin, xmax, ymax)`` (m)."""
        # Circles: centre (m) and radius (m).
        self._cx = np.array([c.x for c in circles], dtype=np.float64)
        self._cy = np.array([c.y for c in circles], dtype=np.float64)
        self._cr = np.array([c.radius for c in circles], dtype=np.float64)
        self._cr2 = self._cr * self._cr
        # Polygon edges: start point a (m), edge vector e = b - a (m), grouped by polygon.
        ax: list[float] = []
        ay: list[float] = []
        bx: list[float] = []
        by: list[float] = []
        starts: list[int] = []
        for p in polygons:
            starts.append(len(ax))
            n = len(p.points)
            for i in range(n):
                ax.append(p.points[i][0])
                ay.append(p.points[i][1])
                bx.append(p.points[(i + 1) % n][0])
                by.append(p.points[(i + 1) % n][1])
        self._pax = np.array(ax, dtype=np.float64)
        self._pay = np.array(ay, dtype=np.float64)
        self._pex = np.array(bx, dtype=np.float64) - self._pax
        self._pey = np.array(by, dtype=np.float64) - self._pay
        self._pby = np.array(by, dtype=np.float64)
        len2 = self._pex * self._pex + self._pey * self._pey  # (m^2)
        # 1/len^2 (1/m^2), 0 for zero-length edges (repeated vertices) so t clamps to 0.
        self._pinv_len2 = np.where(len2 > 0.0, 1.0 / np.where(len2 > 0.0, len2, 1.0), 0.0)
        # x-slope (dx/dy) used by the even-odd crossing test; unused (0) for horizontal edges.
        self._pdxdy = np.where(
            self._pey != 0.0, self._pex / np.where(self._pey != 0.0, self._pey, 1.0), 0.0
        )
        self._pstarts = np.array(starts, dtype=np.intp)
        self._walls = walls
        # Ray-cast segments: polygon edges plus the arena walls.
        rax, ray, rex, rey = list(ax), list(ay), list(self._pex), list(self._pey)
        if walls is not None:
            xmin, ymin, xmax, ymax = walls
            corners = [(xmin, ymin), (xmax, ymin), (xmax, ymax), (xmin, ymax)]
            for i in range(4):
                (x0, y0), (x1, y1) = corners[i], corners[(i + 1) % 4]
                rax.append(x0)
                ray.append(y0)
                rex.append(x1 - x0)
                rey.append(y1 - y0)
        self._sax = np.array(rax, dtype=np.float64)
        self._say = np.array(ray, dtype=np.float64)
        self._sex = np.array(rex, dtype=np.float64)
        self._sey = np.array(rey, dtype=np.float64)

    @classmethod
    def from_scenario(cls, scenario: Scenario) -> ObstacleMap:
        """Geometry of ``scenario``'s circles, polygons and (if walled) bounds."""
        return cls(
            scenario.circles,
            scenario.polygons,
            scenario.bounds if scenario.bounds_are_walls else None,
        )

    @property
    def n_circles(self) -> int:
        """Number of circle obstacles."""
        return int(self._cx.size)

    @property
    def n_polygons(self) -> int:
        """Number of polygon obstacles."""
        return int(self._pstarts.size)

    def signed_distance(self, x: float, y: float) -> float:
        """Signed distance (m) from world point ``(x, y)`` to the nearest obstacle surface."""
        best = math.inf
        if self._cx.size:
            best = float(np.min(np.hypot(self._cx - x, self._cy - y) - self._cr))
        if self._pstarts.size:
            px = x - self._pax
            py = y - self._pay
            t = (px * self._pex + py * self._pey) * self._pinv_len2
            np.clip(t, 0.0, 1.0, out=t)
            dx = px - t * self._pex
            dy = py - t * self._pey
            d2 = np.minimum.reduceat(dx * dx + dy * dy, self._pstarts)
            crossing = ((self._pay > y) != (self._pby > y)) & (
                x < self._pax + (y - self._pay) * self._pdxdy
            )
            inside = np.bitwise_xor.reduceat(crossing, self._pstarts)
            d = np.sqrt(d2)
            best = min(best, float(np.min(np.where(inside, -d, d))))
        if self._walls is not None:
            xmin, ymin, xmax, ymax = self._walls
            best = min(best, x - xmin, xmax - x, y - ymin, ymax - y)
        return best

    def signed_distances(self, xs: ArrayLike, ys: ArrayLike) -> FloatArray:
        """Vectorized :meth:`signed_distance` for world points ``xs``, ``ys`` (m), any
        broadcastable shapes; returns an array of that shape."""
        bx, by = np.broadcast_arrays(
            np.asarray(xs, dtype=np.float64), np.asarray(ys, dtype=np.float64)
        )
        shape = bx.shape
        x = bx.reshape(-1, 1)
        y = by.reshape(-1, 1)
        best = np.full(x.shape[0], np.inf)
        if self._cx.size:
            best = np.minimum(best, np.min(np.hypot(self._cx - x, self._cy - y) - self._cr, axis=1))
        if self._pstarts.size:
            px = x - self._pax
            py = y - self._pay
            t = np.clip((px * self._pex + py * self._pey) * self._pinv_len2, 0.0, 1.0)
            dx = px - t * self._pex
            dy = py - t * self._pey
            d = np.sqrt(np.minimum.reduceat(dx * dx + dy * dy, self._pstarts, axis=1))
            crossing = ((self._pay > y) != (self._pby > y)) & (
                x < self._pax + (y - self._pay) * self._pdxdy
            )
            inside = np.bitwise_xor.reduceat(crossing, self._pstarts, axis=1)
            best = np.minimum(best, np.min(np.where(inside, -d, d), axis=1))
        if self._walls is not None:
            xmin, ymin, xmax, ymax = self._walls
            xf = x[:, 0]
            yf = y[:, 0]
            walls = np.minimum(np.minimum(xf - xmin, xmax - xf), np.minimum(yf - ymin, ymax - yf))
            best = np.minimum(best, walls)
        return best.reshape(shape)

    def raycast(self, ox: float, oy: float, angles: FloatArray, max_range: float) -> FloatArray:
        """Distance (m) along each world-frame ray ``angles`` (rad) from ``(ox, oy)`` to the
        first obstacle or wall surface, capped at ``max_range`` (m, meaning no return).

        A ray starting inside a circle reports 0.
        """
        dx = np.cos(angles)
        dy = np.sin(angles)
        best = np.full(angles.shape, np.inf)
        if self._cx.size:
            fx = ox - self._cx  # origin relative to centres (m)
            fy = oy - self._cy
            c = fx * fx + fy * fy - self._cr2  # > 0 when the origin is outside the circle
            b = dx[:, None] * fx + dy[:, None] * fy  # (beams, circles)
            disc = b * b - c
            hit = disc >= 0.0
            t1 = -b - np.sqrt(np.where(hit, disc, 0.0))
            t = np.where(c <= 0.0, 0.0, np.where(hit & (t1 >= 0.0), t1, np.inf))
            best = np.minimum(best, np.min(t, axis=1))
        if self._sax.size:
            qx = self._sax - ox  # segment start relative to the origin (m)
            qy = self._say - oy
            den = dx[:, None] * self._sey - dy[:, None] * self._sex  # cross(d, e)
            num_t = qx * self._sey - qy * self._sex  # cross(q, e)
            num_s = qx * dy[:, None] - qy * dx[:, None]  # cross(q, d)
            ok = np.abs(den) > _EPS
            safe = np.where(ok, den, 1.0)
            t = num_t / safe
            s = num_s / safe
            valid = ok & (t >= 0.0) & (s >= 0.0) & (s <= 1.0)
            best = np.minimum(best, np.min(np.where(valid, t, np.inf), axis=1))
        out: FloatArray = np.minimum(best, max_range)
        return out


# =============================================================================== state & scan


@dataclass(frozen=True, slots=True)
class VehicleState:
    """A snapshot of the simulated vehicle, returned by :meth:`World.step`."""

    x: float  # world frame (m)
    y: float  # world frame (m)
    theta: float  # heading, CCW from +x (rad), wrapped to [-pi, pi]
    speed: float  # actual speed (m/s), forward positive
    curvature: float  # actual curvature (1/m), positive = left
    t: float  # simulation time (s)


@dataclass(frozen=True, slots=True, eq=False)
class RangeScan:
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


def obstacle_points(scan: RangeScan) -> FloatArray:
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
        self._theta = math.remainder(scenario.start.theta, _TWO_PI)  # (rad)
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
    def state(self) -> VehicleState:
        """The current vehicle state."""
        return VehicleState(self._x, self._y, self._theta, self._speed, self._curv, self._t)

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

    def step(self, dt: float, cmd_curvature: float, cmd_speed: float) -> VehicleState:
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
            self._theta = math.remainder(self._theta + dth, _TWO_PI)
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

    def scan(self) -> RangeScan:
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
        return RangeScan(
            angle_min=sp.angle_min,
            angle_increment=sp.angle_increment,
            ranges=ranges.astype(np.float32),
            max_range=sp.max_range,
            stamp=self._t,
            pose=self.pose,
        )


# =============================================================================== generation

ScenarioKind = Literal["clutter", "corridor", "u_trap", "road", "narrow_gap"]
#: The kinds accepted by :func:`generate_scenario`.
SCENARIO_KINDS: Final[tuple[str, ...]] = get_args(ScenarioKind)


def free_path_exists(scenario: Scenario, resolution: float = 0.15, margin: float = 0.0) -> bool:
    """True when a grid search (cell size ``resolution``, m) finds a collision-free path for
    the vehicle circle (inflated by ``margin``, m) from start to goal within the bounds.

    A coarse feasibility check used by :func:`generate_scenario`; it ignores kinematics.
    """
    xmin, ymin, xmax, ymax = scenario.bounds
    xs = np.arange(xmin + 0.5 * resolution, xmax, resolution)
    ys = np.arange(ymin + 0.5 * resolution, ymax, resolution)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    omap = ObstacleMap.from_scenario(scenario)
    free = omap.signed_distances(gx, gy) > scenario.vehicle.radius + margin

    def cell(px: float, py: float) -> tuple[int, int]:
        i = int(np.clip(round((px - xs[0]) / resolution), 0, xs.size - 1))
        j = int(np.clip(round((py - ys[0]) / resolution), 0, ys.size - 1))
        return i, j

    si, sj = cell(scenario.start.x, scenario.start.y)
    gi, gj = cell(*scenario.goal)
    # The cells under start/goal may be marginally blocked by discretization; free them.
    free[si, sj] = True
    free[gi, gj] = True
    reached = np.zeros_like(free)
    reached[si, sj] = True
    while True:
        grown = reached.copy()
        grown[1:, :] |= reached[:-1, :]
        grown[:-1, :] |= reached[1:, :]
        grown[:, 1:] |= reached[:, :-1]
        grown[:, :-1] |= reached[:, 1:]
        grown &= free
        if grown[gi, gj]:
            return True
        if np.array_equal(grown, reached):
            return False
        reached = grown


def _rect(cx: float, cy: float, length: float, width: float, angle: float = 0.0) -> PolygonObstacle:
    """Rectangle centred at ``(cx, cy)`` (m), ``length`` along ``angle`` (rad), ``width`` across."""
    c, s = math.cos(angle), math.sin(angle)
    hl, hw = 0.5 * length, 0.5 * width
    pts = [(-hl, -hw), (hl, -hw), (hl, hw), (-hl, hw)]
    return PolygonObstacle(points=[(cx + c * u - s * v, cy + s * u + c * v) for u, v in pts])


def _box(x0: float, y0: float, x1: float, y1: float) -> PolygonObstacle:
    """Axis-aligned rectangle with corners ``(x0, y0)`` and ``(x1, y1)`` (m)."""
    return PolygonObstacle(points=[(x0, y0), (x1, y0), (x1, y1), (x0, y1)])


def _offset_polyline(points: FloatArray, offset: float) -> FloatArray:
    """Offset a polyline (N, 2) by ``offset`` (m, left positive) with mitred joins."""
    e = np.diff(points, axis=0)
    e /= np.hypot(e[:, 0], e[:, 1])[:, None]
    nrm = np.stack((-e[:, 1], e[:, 0]), axis=1)  # left normals of the segments
    out = np.empty_like(points)
    out[0] = points[0] + offset * nrm[0]
    out[-1] = points[-1] + offset * nrm[-1]
    for i in range(1, len(points) - 1):
        m = nrm[i - 1] + nrm[i]
        m /= np.hypot(*m)
        out[i] = points[i] + m * (offset / max(float(m @ nrm[i]), 0.3))
    return out


def _far_from(cx: float, cy: float, r: float, keep: Iterable[tuple[float, float, float]]) -> bool:
    """True when the circle ``(cx, cy, r)`` stays clear of every ``(x, y, clearance)``."""
    return all(math.hypot(cx - kx, cy - ky) >= r + kc for kx, ky, kc in keep)


def _random_polygon(rng: np.random.Generator, cx: float, cy: float, size: float) -> PolygonObstacle:
    """A random convex-ish obstacle: a rotated rectangle or triangle around ``(cx, cy)`` (m)."""
    if rng.random() < 0.6:
        return _rect(
            cx,
            cy,
            size * float(rng.uniform(1.0, 2.0)),
            size * float(rng.uniform(0.4, 0.9)),
            float(rng.uniform(0, math.pi)),
        )
    a0 = float(rng.uniform(0, _TWO_PI))
    angles = a0 + np.array([0.0, 2.1, 4.2]) + rng.uniform(-0.3, 0.3, 3)
    return PolygonObstacle(
        points=[(cx + size * math.cos(a), cy + size * math.sin(a)) for a in angles]
    )


def _gen_clutter(rng: np.random.Generator, seed: int) -> Scenario:
    length = float(rng.uniform(24.0, 32.0))
    goal = (length, float(rng.uniform(-5.0, 5.0)))
    start = Pose(x=0.0, y=0.0, theta=math.atan2(goal[1], goal[0]))
    keep = [(0.0, 0.0, 2.0), (goal[0], goal[1], 1.5)]
    circles: list[CircleObstacle] = []
    polygons: list[PolygonObstacle] = []
    for _ in range(int(rng.integers(16, 24))):
        r = float(rng.uniform(0.3, 1.0))
        cx, cy = float(rng.uniform(2.0, length - 1.0)), float(rng.uniform(-8.5, 8.5))
        if _far_from(cx, cy, r, keep):
            circles.append(CircleObstacle(x=cx, y=cy, radius=r))
    for _ in range(int(rng.integers(3, 8))):
        cx, cy = float(rng.uniform(3.0, length - 2.0)), float(rng.uniform(-8.0, 8.0))
        poly = _random_polygon(rng, cx, cy, float(rng.uniform(0.6, 1.4)))
        px, py, pr = poly.centroid_and_radius()
        if _far_from(px, py, pr, keep):
            polygons.append(poly)
    return Scenario(
        name=f"clutter_{seed}",
        description="Random circles and polygons between start and goal.",
        bounds=(-3.0, -10.0, length + 3.0, 10.0),
        start=start,
        goal=goal,
        circles=circles,
        polygons=polygons,
    )


def _gen_corridor(rng: np.random.Generator, seed: int) -> Scenario:
    knots = [(-3.0, 0.0), (4.0, 0.0)]
    y = 0.0
    while knots[-1][0] < 28.0:
        y = float(np.clip(y + rng.uniform(-2.5, 2.5), -5.0, 5.0))
        knots.append((knots[-1][0] + float(rng.uniform(5.0, 8.0)), y))
    pts = np.asarray(knots, dtype=np.float64)
    width = float(rng.uniform(2.6, 3.6))  # free width between walls (m)
    thick = 0.4  # wall thickness (m)
    polygons: list[PolygonObstacle] = []
    for side in (1.0, -1.0):
        inner = _offset_polyline(pts, side * 0.5 * width)
        outer = _offset_polyline(pts, side * (0.5 * width + thick))
        for i in range(len(pts) - 1):
            quad = [inner[i], inner[i + 1], outer[i + 1], outer[i]]
            polygons.append(PolygonObstacle(points=[(float(p[0]), float(p[1])) for p in quad]))
    road = Road(points=[(float(p[0]), float(p[1])) for p in pts], width=width)
    total = road.length
    goal_p = _point_at_station(pts, total - 2.5)
    circles: list[CircleObstacle] = []
    side = 1.0 if rng.random() < 0.5 else -1.0
    for s in np.sort(rng.uniform(6.0, total - 6.0, int(rng.integers(2, 5)))):
        r = float(rng.uniform(0.25, 0.45))
        cx, cy, hd = _point_at_station(pts, float(s))
        lat = side * (0.5 * width - r)  # touching one wall, leaving width - 2r free
        circles.append(
            CircleObstacle(x=cx - math.sin(hd) * lat, y=cy + math.cos(hd) * lat, radius=r)
        )
        side = -side
    keep = [(0.0, 0.0, 1.5), (goal_p[0], goal_p[1], 1.5)]
    circles = [c for c in circles if _far_from(c.x, c.y, c.radius, keep)]
    allp = np.vstack([np.asarray(p.points) for p in polygons])
    lo = allp.min(axis=0) - 1.0
    hi = allp.max(axis=0) + 1.0
    return Scenario(
        name=f"corridor_{seed}",
        description="A walled corridor with bends and a few pillars against alternating walls.",
        bounds=(float(lo[0]) + 1.5, float(lo[1]), float(hi[0]) - 1.5, float(hi[1])),
        start=Pose(x=0.0, y=0.0, theta=0.0),
        goal=(goal_p[0], goal_p[1]),
        circles=circles,
        polygons=polygons,
        road=road,
    )


def _point_at_station(pts: FloatArray, s: float) -> tuple[float, float, float]:
    """World point ``(x, y)`` (m) at arc length ``s`` (m) along polyline ``pts`` and the
    polyline heading there (rad)."""
    e = np.diff(pts, axis=0)
    seg = np.hypot(e[:, 0], e[:, 1])
    cum = np.concatenate(([0.0], np.cumsum(seg)))
    i = int(np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1))
    f = (s - cum[i]) / seg[i]
    p = pts[i] + f * e[i]
    return float(p[0]), float(p[1]), math.atan2(float(e[i, 1]), float(e[i, 0]))


def _gen_u_trap(rng: np.random.Generator, seed: int) -> Scenario:
    dist = float(rng.uniform(18.0, 24.0))
    goal = (dist, float(rng.uniform(-1.0, 1.0)))
    cx = float(rng.uniform(0.45, 0.6)) * dist  # back wall (m)
    half_w = 0.5 * float(rng.uniform(4.0, 7.0))  # inner half width (m)
    depth = float(rng.uniform(3.0, 5.0))  # arm length (m)
    thick = 0.5
    yc = float(rng.uniform(-1.0, 1.0))
    ang = float(rng.uniform(-0.2, 0.2))
    c, s = math.cos(ang), math.sin(ang)

    def place(p: PolygonObstacle) -> PolygonObstacle:
        return PolygonObstacle(
            points=[(cx + c * (x - cx) - s * y, yc + s * (x - cx) + c * y) for x, y in p.points]
        )

    polygons = [
        place(_box(cx, -half_w - thick, cx + thick, half_w + thick)),
        place(_box(cx - depth, half_w, cx, half_w + thick)),
        place(_box(cx - depth, -half_w - thick, cx, -half_w)),
    ]
    keep = [(0.0, 0.0, 2.0), (goal[0], goal[1], 1.5), (cx - 0.5 * depth, yc, half_w + depth + 1.0)]
    circles: list[CircleObstacle] = []
    for _ in range(int(rng.integers(0, 5))):
        r = float(rng.uniform(0.3, 0.8))
        px, py = float(rng.uniform(1.0, dist + 2.0)), float(rng.uniform(-10.0, 10.0))
        if _far_from(px, py, r, keep):
            circles.append(CircleObstacle(x=px, y=py, radius=r))
    return Scenario(
        name=f"u_trap_{seed}",
        description="A U-shaped cul-de-sac opening toward the start, with the goal behind it.",
        bounds=(-4.0, -12.0, dist + 4.0, 12.0),
        start=Pose(x=0.0, y=0.0, theta=math.atan2(goal[1], goal[0])),
        goal=goal,
        circles=circles,
        polygons=polygons,
    )


def _gen_road(rng: np.random.Generator, seed: int) -> Scenario:
    knots = [(0.0, 0.0)]
    y = 0.0
    while knots[-1][0] < 36.0:
        y = float(np.clip(y + rng.uniform(-2.0, 2.0), -6.0, 6.0)) if len(knots) > 1 else 0.0
        knots.append((knots[-1][0] + float(rng.uniform(6.0, 9.0)), y))
    pts = np.asarray(knots, dtype=np.float64)
    width = float(rng.uniform(3.5, 5.0))
    road = Road(points=knots, width=width)
    total = road.length
    goal = _point_at_station(pts, total)
    keep = [(0.0, 0.0, 2.0), (goal[0], goal[1], 1.5)]
    circles: list[CircleObstacle] = []
    placed: list[tuple[float, float, float]] = []
    for _ in range(int(rng.integers(7, 12))):
        r = float(rng.uniform(0.4, 0.9))
        sx, sy, hd = _point_at_station(pts, float(rng.uniform(5.0, total - 3.0)))
        side = 1.0 if rng.random() < 0.5 else -1.0
        if rng.random() < 0.5:
            lat = side * float(rng.uniform(0.0, 0.5 * width - r))  # on the road
        else:
            lat = side * (0.5 * width + r + float(rng.uniform(0.3, 3.0)))  # beside it
        px, py = sx - math.sin(hd) * lat, sy + math.cos(hd) * lat
        # Every pair of obstacles leaves a gap of at least 2 m.
        if _far_from(px, py, r, keep) and _far_from(
            px, py, r, [(x, y, rr + 2.0) for x, y, rr in placed]
        ):
            placed.append((px, py, r))
            circles.append(CircleObstacle(x=px, y=py, radius=r))
    ys = pts[:, 1]
    return Scenario(
        name=f"road_{seed}",
        description="A winding road with obstacles on and beside it; gaps >= 2 m.",
        bounds=(-3.0, float(ys.min()) - 9.0, float(pts[-1, 0]) + 3.0, float(ys.max()) + 9.0),
        start=Pose(x=0.0, y=0.0, theta=0.0),
        goal=(goal[0], goal[1]),
        circles=circles,
        road=road,
    )


def _gen_narrow_gap(rng: np.random.Generator, seed: int) -> Scenario:
    dist = float(rng.uniform(16.0, 22.0))
    goal = (dist, float(rng.uniform(-2.0, 2.0)))
    ymin, ymax = -8.0, 8.0
    wx = float(rng.uniform(0.4, 0.6)) * dist  # wall position (m)
    thick = float(rng.uniform(0.3, 0.6))
    gap = float(rng.uniform(1.2, 1.8))  # free gap width (m); vehicle diameter is 0.7 m
    yc = float(rng.uniform(-3.0, 3.0))
    polygons = [
        _box(wx, ymin - 0.5, wx + thick, yc - 0.5 * gap),
        _box(wx, yc + 0.5 * gap, wx + thick, ymax + 0.5),
    ]
    keep = [(0.0, 0.0, 2.0), (goal[0], goal[1], 1.5), (wx, yc, 3.0), (wx + thick, yc, 3.0)]
    circles: list[CircleObstacle] = []
    for _ in range(int(rng.integers(0, 5))):
        r = float(rng.uniform(0.3, 0.7))
        px, py = float(rng.uniform(1.0, dist + 1.0)), float(rng.uniform(ymin + 1.0, ymax - 1.0))
        if abs(px - wx) > r + 1.0 and _far_from(px, py, r, keep):
            circles.append(CircleObstacle(x=px, y=py, radius=r))
    return Scenario(
        name=f"narrow_gap_{seed}",
        description="A wall across the arena with one narrow gap to pass through.",
        bounds=(-3.0, ymin, dist + 3.0, ymax),
        start=Pose(x=0.0, y=0.0, theta=math.atan2(goal[1], goal[0])),
        goal=goal,
        circles=circles,
        polygons=polygons,
    )


_GENERATORS: Final = {
    "clutter": _gen_clutter,
    "corridor": _gen_corridor,
    "u_trap": _gen_u_trap,
    "road": _gen_road,
    "narrow_gap": _gen_narrow_gap,
}


def generate_scenario(kind: ScenarioKind | str, seed: int) -> Scenario:
    """Generate a benchmark scenario of ``kind`` (one of :data:`SCENARIO_KINDS`),
    deterministically from ``seed``.

    The vehicle circle is free at start and goal, and :func:`free_path_exists` holds
    (candidates failing it are redrawn from the same rng stream).
    """
    try:
        gen = _GENERATORS[kind]
    except KeyError:
        raise ValueError(
            f"unknown scenario kind {kind!r}; expected one of {SCENARIO_KINDS}"
        ) from None
    rng = np.random.default_rng(seed)
    for _ in range(50):
        scenario = gen(rng, seed)
        r = scenario.vehicle.radius
        if (
            scenario.point_clearance(scenario.start.x, scenario.start.y) > 0.5
            and scenario.point_clearance(*scenario.goal) > 0.5 * r
            and free_path_exists(scenario)
        ):
            return scenario
    raise RuntimeError(f"could not generate a feasible {kind!r} scenario for seed {seed}")
