"""Road following: vote for the arc that keeps the vehicle on a road's centerline.

Also home of :class:`Polyline`, the station/projection helper the planner reuses for its path.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from behaviors.seek_goal import (
    clip_to_space,
    default_bump_width,
    positive,
    pursuit_curvature,
)
from damn import Inputs, TurnBehavior, bump
from damn.messages import VehicleState


class Projection(NamedTuple):
    """Where a point projects onto a :class:`Polyline`."""

    station: float  # arc length along the polyline to the nearest point (m)
    distance: float  # distance from the point to the polyline (m)
    offset: float  # signed lateral offset (m), LEFT of the direction of travel positive


class Polyline:
    """A world-frame polyline (N >= 2 points, m) with arc-length queries.

    Zero-length segments are dropped. Stations run from 0 at the first point to
    :attr:`length` at the last.
    """

    def __init__(self, points: ArrayLike) -> None:
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        if pts.shape[0] >= 2:
            keep = np.concatenate(([True], np.hypot(*np.diff(pts, axis=0).T) > 1e-9))
            pts = pts[keep]
        if pts.shape[0] < 2 or not np.all(np.isfinite(pts)):
            raise ValueError("a polyline needs at least 2 distinct finite [x, y] points (m)")
        self.points = pts
        self._a = pts[:-1]
        self._e = pts[1:] - pts[:-1]
        self._seg = np.hypot(self._e[:, 0], self._e[:, 1])
        self._cum = np.concatenate(([0.0], np.cumsum(self._seg)))

    @property
    def length(self) -> float:
        """Total length (m)."""
        return float(self._cum[-1])

    def point_at(self, station: float) -> tuple[float, float]:
        """World point (m) at ``station`` (m); beyond either end the end segment is extended
        in a straight line."""
        i = int(
            np.clip(np.searchsorted(self._cum, station, side="right") - 1, 0, self._seg.size - 1)
        )
        f = (station - self._cum[i]) / self._seg[i]
        p = self._a[i] + f * self._e[i]
        return float(p[0]), float(p[1])

    def project(
        self, x: float, y: float, lo: float | None = None, hi: float | None = None
    ) -> Projection:
        """Project world point ``(x, y)`` (m) onto the polyline, optionally only onto the part
        between stations ``lo`` and ``hi`` (m), where the nearest point is searched."""
        a, e, seg = self._a, self._e, self._seg
        px = x - a[:, 0]
        py = y - a[:, 1]
        t = np.clip((px * e[:, 0] + py * e[:, 1]) / (seg * seg), 0.0, 1.0)
        dx = px - t * e[:, 0]
        dy = py - t * e[:, 1]
        d2 = dx * dx + dy * dy
        if lo is not None or hi is not None:
            starts, ends = self._cum[:-1], self._cum[1:]
            outside = np.zeros(seg.shape, dtype=bool)
            if lo is not None:
                outside |= ends < lo
            if hi is not None:
                outside |= starts > hi
            if not outside.all():
                d2 = np.where(outside, np.inf, d2)
        i = int(np.argmin(d2))
        ex, ey = float(e[i, 0]) / float(seg[i]), float(e[i, 1]) / float(seg[i])
        offset = ex * float(dy[i]) - ey * float(dx[i])
        station = float(self._cum[i]) + float(t[i]) * float(seg[i])
        return Projection(station=station, distance=math.sqrt(float(d2[i])), offset=offset)


def fade(abs_offset: float, full: float, fade_distance: float) -> float:
    """Vote strength in [0, 1]: 1 up to ``full`` m off the centerline, then linear to 0
    ``fade_distance`` m further out."""
    if abs_offset <= full:
        return 1.0
    return max(0.0, 1.0 - (abs_offset - full) / fade_distance)


def road_from(
    road: Sequence[Sequence[float]] | None, width: float | None, scenario: str | None
) -> tuple[Sequence[Sequence[float]], float]:
    """The road's centerline and full width (m): as given, or a scenario's (``width``
    given overrides the scenario's); ValueError when neither is given."""
    if road is None:
        if scenario is None:
            raise ValueError("give road [[x, y], ...] and width (m), or a scenario")
        from damn.sim import load_scenario

        sc = load_scenario(scenario)
        if sc.road is None:
            raise ValueError(f"scenario {sc.name!r} has no road")
        road = [list(p) for p in sc.road.points]
        width = sc.road.width if width is None else width
    if width is None:
        raise ValueError("width (the road's full width, m) is required with road")
    return road, width


class FollowRoad(TurnBehavior):
    """Votes for the curvature that brings the vehicle onto and along a road centerline.

    The vehicle position is projected onto the centerline (station ``s``, lateral offset);
    the target is the centerline point at station ``s + lookahead`` (the centerline is
    extended straight past its end) and the desired curvature is pure pursuit toward it,
    ``2 sin(alpha) / L`` (``L`` the distance to the target), clipped into the turn space.
    Votes are a Gaussian bump around it, scaled by a strength that is 1 while the vehicle is
    within ``width`` of the centerline (on the road, or off it by less than half a road
    width) and falls linearly to 0 at ``width + fade_distance``; beyond that -- the vehicle
    is far from the road and the road is no longer a useful reference -- it votes None.
    Votes None until the vehicle state arrives.

    Params:
        road: centerline ``[[x, y], ...]`` in the direction of travel, world frame (m).
        width: full road width (m); required with ``road``.
        scenario: bundled scenario name or TOML path whose ``road`` to use instead.
        lookahead: pure-pursuit look-ahead along the centerline (m), default 4.0.
        bump_width: bump width (1/m); default ``0.25 * max_curvature``.
        fade_distance: how far beyond ``width`` from the centerline the votes fade to 0 (m);
            default = the road width.
        bins, max_curvature, rate_hz (default 10 Hz), ttl_s, ... : see TurnBehavior.
    """

    def __init__(
        self,
        name: str,
        *,
        road: Sequence[Sequence[float]] | None = None,
        width: float | None = None,
        scenario: str | None = None,
        lookahead: float = 4.0,
        bump_width: float | None = None,
        fade_distance: float | None = None,
        **kwargs: Any,
    ) -> None:
        super().__init__(name, **kwargs)
        road, width = road_from(road, width, scenario)
        self.road = Polyline(road)
        self.width = positive(width, "width")
        self.lookahead = positive(lookahead, "lookahead")
        self.bump_width = default_bump_width(self.space, bump_width)
        self.fade_distance = positive(
            self.width if fade_distance is None else fade_distance, "fade_distance"
        )

    def desired(self, state: VehicleState) -> tuple[float, float]:
        """Desired curvature (1/m, clipped) and vote strength in [0, 1] at ``state``."""
        pose = state.pose
        proj = self.road.project(pose.x, pose.y)
        tx, ty = self.road.point_at(proj.station + self.lookahead)
        k = clip_to_space(self.space, pursuit_curvature(pose, tx, ty))
        return k, fade(abs(proj.offset), self.width, self.fade_distance)

    def vote(self, inputs: Inputs) -> NDArray[np.float64] | None:
        state = inputs.get("state")
        if not isinstance(state, VehicleState):
            return None
        k, strength = self.desired(state)
        if strength <= 0.0:
            return None
        return strength * bump(self.space, k, self.bump_width)
