"""Obstacles of a simulated world: the shapes a scenario lists and the geometry queries on them.

:class:`CircleObstacle` and :class:`PolygonObstacle` are the ``[[circles]]`` and
``[[polygons]]`` tables of scenario files; :class:`ObstacleMap` precomputes them (and an
arena's walls) for signed distances and ray casts. Frames and units are those of
:mod:`damn.sim.world` (world frame, m, rad). Pure numpy + pydantic.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Final, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import BaseModel, ConfigDict, Field, field_validator

__all__ = ["Arena", "CircleObstacle", "ObstacleMap", "PolygonObstacle"]

FloatArray = NDArray[np.float64]

_EPS: Final[float] = 1e-12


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


class Arena(Protocol):
    """What :meth:`ObstacleMap.from_scenario` reads of a scenario (a
    :class:`~damn.sim.scenario.Scenario` is one): its obstacles and bounds (m)."""

    @property
    def circles(self) -> Sequence[CircleObstacle]: ...
    @property
    def polygons(self) -> Sequence[PolygonObstacle]: ...
    @property
    def bounds(self) -> tuple[float, float, float, float]: ...
    @property
    def bounds_are_walls(self) -> bool: ...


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
    def from_scenario(cls, scenario: Arena) -> ObstacleMap:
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
