"""Simulator scenario schema: the map, start, goal, vehicle and sensor of a run.

The pydantic models (:class:`Scenario` and its parts), their polygon helpers, and reading
and writing scenario TOML files (:func:`load_scenario`, :func:`scenario_to_toml`,
:func:`save_scenario`). Pure numpy + pydantic; no I/O besides scenario files. Frames and
units are those of :mod:`damn.sim.world`; generated scenarios come from
:mod:`damn.sim.generate`.
"""

from __future__ import annotations

import math
import os
import tomllib
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Final, NamedTuple

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from damn.geometry import beam_angles

__all__ = [
    "CircleObstacle",
    "PolygonObstacle",
    "Pose",
    "Road",
    "RoadProjection",
    "Scenario",
    "ScenarioError",
    "SensorParams",
    "VehicleParams",
    "load_scenario",
    "save_scenario",
    "scenario_to_toml",
]

FloatArray = NDArray[np.float64]

_TWO_PI: Final[float] = 2.0 * math.pi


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
        from damn.sim.world import ObstacleMap  # lazily: damn.sim.world imports this module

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

    ``extends = "<name or path>"`` at the top starts from that scenario: a table
    (``[start]``, ``[vehicle]``, ...) updates the base's key by key, any other key
    (``goal``, ``[[circles]]``, ...) replaces it; a relative path is taken from the
    file's directory.
    """
    data = _scenario_data(path_or_name, ())
    source = data.pop("_source", str(path_or_name))
    try:
        return Scenario.model_validate(data)
    except ValidationError as exc:
        raise ScenarioError(f"{source}: {exc}") from exc


def _scenario_data(path_or_name: str | os.PathLike[str], seen: tuple[Path, ...]) -> dict[str, Any]:
    """The TOML data of a scenario, ``extends`` resolved; ``_source`` names the file."""
    if isinstance(path_or_name, str) and path_or_name.startswith("gen:"):
        from damn.sim.generate import generate_scenario  # lazily: it imports this module

        _, kind, seed = [*path_or_name.split(":"), "0"][:3]
        try:
            return generate_scenario(kind, int(seed)).model_dump()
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
    base = data.pop("extends", None)
    if base is not None:
        if not isinstance(base, str):
            raise ScenarioError(f"{path}: extends must be a scenario name or path, got {base!r}")
        if path.resolve() in seen:
            raise ScenarioError(f"{path}: extends itself (via {[str(p) for p in seen]})")
        if base.endswith(".toml") or "/" in base:
            base = str(path.parent / base)
        merged = _scenario_data(base, (*seen, path.resolve()))
        merged.pop("_source", None)
        for key, value in data.items():
            old = merged.get(key)
            merged[key] = (
                {**old, **value} if isinstance(old, dict) and isinstance(value, dict) else value
            )
        data = merged
    data["_source"] = str(path)
    return data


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
