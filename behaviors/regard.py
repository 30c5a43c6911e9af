"""Field-of-regard behaviors: where the camera should look (RegionVotes to ``regard``).

Each votes world-frame ground polygons with a value in [-1, +1]; the
field-of-regard arbiter (:mod:`damn.arbiters.regard`) keeps them in its map and
points the camera. The seed paper's list, plus one:

- :class:`LookAtGoal` (+): the ground between the vehicle and the goal, within
  the camera's useful range, and the goal itself once it is in range.
- :class:`AvoidKnownObstacles` (−): the obstacles the range scanner has
  already found: travel there is impossible, so looking there is wasted.
- :class:`LookNextToMapped` (+): the unseen ground next to what the camera has
  already seen (its own map, built from the head's measured angles), ahead.
- :class:`LookAlongRoute` (+): a strip along the arc the vehicle is being
  commanded on (``cmd/drive``), a few metres to the useful range ahead.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from damn import Input, Inputs
from damn.behavior import Polygon, RegionBehavior
from damn.camera import HeadModel, fill_polygon
from damn.clock import NS
from damn.geometry import points_to_world_frame, wrap_angle
from damn.messages import DriveCommand, HeadState, Pose2D, RangeScan

from .seek_goal import parse_point, positive

Regions = list[tuple[Polygon, float]]


def square(x: float, y: float, half: float) -> NDArray[np.float64]:
    """An axis-aligned square of half-size ``half`` (m) around (x, y), counter-clockwise."""
    return np.array(
        [(x - half, y - half), (x + half, y - half), (x + half, y + half), (x - half, y + half)]
    )


def strip(
    pose: Pose2D, curvature: float, near: float, far: float, width: float, step: float = 1.0
) -> NDArray[np.float64]:
    """The ground ``width`` wide along the arc of ``curvature`` from ``pose``, between
    path lengths ``near`` and ``far`` (m): a world-frame polygon."""
    s = np.linspace(near, far, max(2, math.ceil((far - near) / step) + 1))
    if abs(curvature) < 1e-6:
        x, y, h = s, np.zeros_like(s), np.zeros_like(s)
    else:
        h = curvature * s
        x, y = np.sin(h) / curvature, (1 - np.cos(h)) / curvature
    nx, ny = -np.sin(h), np.cos(h)  # left normal
    left = np.column_stack([x + nx * width / 2, y + ny * width / 2])
    right = np.column_stack([x - nx * width / 2, y - ny * width / 2])
    local = np.vstack([right, left[::-1]])
    return points_to_world_frame(local, pose.x, pose.y, pose.theta)


class LookAtGoal(RegionBehavior):
    """Look toward the goal: +``value`` on the strip toward it, ``near_m`` to ``far_m``
    ahead (``width_m`` wide), and on a square around the goal once it is within ``far_m``."""

    def __init__(
        self,
        name: str = "look_goal",
        *,
        goal: Any = (40.0, 0.0),
        value: float = 1.0,
        near_m: float = 4.0,
        far_m: float = 20.0,
        width_m: float = 4.0,
        **kwargs: Any,
    ) -> None:
        super().__init__(name, **kwargs)
        self.goal = parse_point(goal, "goal")
        self.value = float(value)
        self.near_m = positive(near_m, "near_m")
        self.far_m = positive(far_m, "far_m")
        self.width_m = positive(width_m, "width_m")

    def vote(self, inputs: Inputs) -> Regions | None:
        st = inputs.state
        if st is None:
            return None
        p = st.pose
        gx, gy = self.goal
        d = math.hypot(gx - p.x, gy - p.y)
        out: Regions = []
        if d <= self.far_m:
            out.append((square(gx, gy, self.width_m / 2), self.value))
        far = min(self.far_m, d)
        if far > self.near_m:
            toward = Pose2D(x=p.x, y=p.y, theta=math.atan2(gy - p.y, gx - p.x))
            out.append((strip(toward, 0.0, self.near_m, far, self.width_m), self.value))
        return out


class AvoidKnownObstacles(RegionBehavior):
    """Don't look at obstacles already found: ``value`` (−1) on a ``cell_m`` square per
    scan return remembered for ``memory_s``, the nearest ``max_regions`` within ``reach_m``."""

    scan = Input(RangeScan, "sensor/scan")

    def __init__(
        self,
        name: str = "look_away_from_obstacles",
        *,
        value: float = -1.0,
        cell_m: float = 1.0,
        reach_m: float = 30.0,
        memory_s: float = 60.0,
        max_regions: int = 400,
        **kwargs: Any,
    ) -> None:
        super().__init__(name, **kwargs)
        self.value = float(value)
        self.cell_m = positive(cell_m, "cell_m")
        self.reach_m = positive(reach_m, "reach_m")
        self.memory_s = positive(memory_s, "memory_s")
        if not 1 <= max_regions <= 1024:
            raise ValueError(f"max_regions must be in [1, 1024], got {max_regions}")
        self.max_regions = max_regions
        self.known: dict[tuple[int, int], int] = {}  # cell -> when last seen (ns)

    def remember(self, scan: RangeScan) -> None:
        pts = scan.points(None)
        if not len(pts):
            return
        p = scan.pose
        wx, wy = points_to_world_frame(pts, p.x, p.y, p.theta).T
        for ix, iy in zip(
            np.floor(wx / self.cell_m).astype(int),
            np.floor(wy / self.cell_m).astype(int),
            strict=True,
        ):
            self.known[(int(ix), int(iy))] = scan.stamp_ns

    def vote(self, inputs: Inputs) -> Regions | None:
        st, scan = inputs.state, inputs[self.scan]
        if scan is not None:
            self.remember(scan)
        if st is None:
            return None
        horizon = st.stamp_ns - int(self.memory_s * NS)
        self.known = {k: t for k, t in self.known.items() if t >= horizon}
        if not self.known:
            return []
        cells = np.array(list(self.known), dtype=np.float64)
        cx = (cells[:, 0] + 0.5) * self.cell_m
        cy = (cells[:, 1] + 0.5) * self.cell_m
        d = np.hypot(cx - st.pose.x, cy - st.pose.y)
        order = [i for i in np.argsort(d) if d[i] <= self.reach_m][: self.max_regions]
        half = self.cell_m / 2
        return [(square(float(cx[i]), float(cy[i]), half), self.value) for i in order]


class LookNextToMapped(RegionBehavior):
    """Look next to what is already mapped: ``value`` on unseen ``cell_m`` cells that touch
    seen ones, within the camera's range and ``max_bearing_deg`` of the heading.

    The map is this behavior's own: every tick it marks the cells inside the
    camera's footprint, from the head's measured angles (``state/<head>``) and
    the head model (``height``, ``hfov_deg``, ``vfov_deg``, ``range_max``).
    """

    head_state = Input(HeadState, "state/{head}")

    def __init__(
        self,
        name: str = "look_next_to_mapped",
        *,
        head: str = "head",
        value: float = 0.5,
        cell_m: float = 2.0,
        height: float = 1.5,
        hfov_deg: float = 60.0,
        vfov_deg: float = 40.0,
        range_max: float = 25.0,
        max_bearing_deg: float = 100.0,
        max_regions: int = 200,
        **kwargs: Any,
    ) -> None:
        self.head = head
        super().__init__(name, **kwargs)
        self.value = float(value)
        self.cell_m = positive(cell_m, "cell_m")
        self.model = HeadModel(
            height=height,
            hfov=math.radians(hfov_deg),
            vfov=math.radians(vfov_deg),
            range_max=range_max,
        )
        self.max_bearing = math.radians(positive(max_bearing_deg, "max_bearing_deg"))
        self.max_regions = max_regions
        self.seen: set[tuple[int, int]] = set()

    def look(self, pose: Pose2D, head: HeadState) -> None:
        fp = self.model.footprint(head.pan, head.tilt, samples=4)
        wx, wy = points_to_world_frame(fp, pose.x, pose.y, pose.theta).T
        cm = self.cell_m
        ix = np.arange(math.floor(wx.min() / cm), math.ceil(wx.max() / cm) + 1)
        iy = np.arange(math.floor(wy.min() / cm), math.ceil(wy.max() / cm) + 1)
        inside = fill_polygon((ix + 0.5) * cm, (iy + 0.5) * cm, np.column_stack([wx, wy]))
        for r, col in zip(*np.nonzero(inside), strict=True):
            self.seen.add((int(ix[col]), int(iy[r])))

    def vote(self, inputs: Inputs) -> Regions | None:
        st, head = inputs.state, inputs[self.head_state]
        if st is None or head is None:
            return None
        self.look(st.pose, head)
        cm, p = self.cell_m, st.pose
        frontier: set[tuple[int, int]] = set()
        for ix, iy in self.seen:
            for n in ((ix + 1, iy), (ix - 1, iy), (ix, iy + 1), (ix, iy - 1)):
                if n not in self.seen:
                    frontier.add(n)
        rows = []
        for ix, iy in frontier:
            x, y = (ix + 0.5) * cm, (iy + 0.5) * cm
            d = math.hypot(x - p.x, y - p.y)
            bearing = math.atan2(y - p.y, x - p.x) - p.theta
            bearing = wrap_angle(bearing)
            if d <= self.model.range_max and abs(bearing) <= self.max_bearing:
                rows.append((d, x, y))
        rows.sort()
        return [(square(x, y, cm / 2), self.value) for _, x, y in rows[: self.max_regions]]


class LookAlongRoute(RegionBehavior):
    """Look where the vehicle is going: ``value`` on a strip ``width_m`` wide along the
    commanded arc (``cmd/<drive>``), from ``near_m`` to ``far_m`` of path ahead."""

    drive_cmd = Input(DriveCommand, "cmd/{drive}")

    def __init__(
        self,
        name: str = "look_along_route",
        *,
        drive: str = "drive",
        value: float = 1.0,
        near_m: float = 5.0,
        far_m: float = 20.0,
        width_m: float = 3.0,
        **kwargs: Any,
    ) -> None:
        self.drive = drive
        super().__init__(name, **kwargs)
        self.value = float(value)
        self.near_m = positive(near_m, "near_m")
        self.far_m = positive(far_m, "far_m")
        self.width_m = positive(width_m, "width_m")

    def vote(self, inputs: Inputs) -> Regions | None:
        st = inputs.state
        if st is None:
            return None
        cmd = inputs[self.drive_cmd]
        k = cmd.curvature if cmd is not None else st.curvature
        return [(strip(st.pose, k, self.near_m, self.far_m, self.width_m), self.value)]
