"""Path-arbiter behaviors: the utility of world locations (UtilityVotes to ``path``).

Each votes elements in the world frame, with the uncertainty of what it
perceives, and no knowledge of the vehicle's dynamics: the path arbiter
(:mod:`damn.arbiters.path`) evaluates the trajectories the vehicle can follow.

- :class:`ObstacleUtility` (−, event): every range-scan return, widened by the
  vehicle's radius, with the sensor's range noise as uncertainty.
- :class:`RoadUtility` (+, path): the road's centerline, every ``spacing_m``,
  within ``reach_m`` of the vehicle.
- :class:`GoalUtility` (+, event): the goal, its extent growing with its
  distance so that every arc that heads toward it gains.
- :class:`RouteUtility` (+, path): the global planner's A* route on the
  scenario's a-priori map, ahead of the vehicle. Unlike the turn planner's
  votes, its advice is in the world frame and stays valid as the vehicle moves.
"""

from __future__ import annotations

import math
from typing import Any, ClassVar, Literal

import numpy as np
from numpy.typing import NDArray

from damn import Input, Inputs
from damn.behavior import Elements, UtilityBehavior
from damn.clock import NS
from damn.geometry import points_to_world_frame
from damn.messages import Pose2D, RangeScan

from .follow_road import Polyline, road_from
from .planner import Grid, plan_route
from .seek_goal import parse_point, positive

Empty: Elements = (np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0))


def along(
    line: Polyline, pose: Pose2D, spacing: float, ahead: float, behind: float = 2.0
) -> NDArray[np.float64]:
    """Points of ``line`` every ``spacing`` m from ``behind`` m before the vehicle's
    projection onto it to ``ahead`` m after: an (N, 2) array."""
    s0 = line.project(pose.x, pose.y).station
    stations = np.arange(max(0.0, s0 - behind), min(line.length, s0 + ahead) + 1e-9, spacing)
    return np.array([line.point_at(float(s)) for s in stations]).reshape(-1, 2)


class ObstacleUtility(UtilityBehavior):
    """Obstacles: ``utility`` (−1) at each scan return (world frame), thinned to one per
    ``spacing_m``; extent ``radius`` (the vehicle's radius plus a margin), uncertainty
    ``range_noise_m`` plus ``range_noise_per_m`` per metre of range."""

    scan = Input(RangeScan, "sensor/scan")

    def __init__(
        self,
        name: str = "obstacles",
        *,
        utility: float = -1.0,
        radius: float = 0.6,
        spacing_m: float = 0.25,
        range_noise_m: float = 0.05,
        range_noise_per_m: float = 0.01,
        **kwargs: Any,
    ) -> None:
        kwargs.setdefault("rate_hz", 10.0)
        super().__init__(name, radius=radius, **kwargs)
        self.utility = float(utility)
        self.spacing = positive(spacing_m, "spacing_m")
        self.noise = float(range_noise_m)
        self.noise_per_m = float(range_noise_per_m)

    def vote(self, inputs: Inputs) -> Elements | None:
        scan = inputs[self.scan]
        if scan is None:
            return None
        pts = scan.points(None)
        if not len(pts):
            return Empty
        r = np.hypot(pts[:, 0], pts[:, 1])
        keep = np.unique(np.floor(pts / self.spacing).astype(np.int64), axis=0, return_index=True)[
            1
        ]
        pts, r = pts[np.sort(keep)], r[np.sort(keep)]
        p = scan.pose
        x, y = points_to_world_frame(pts, p.x, p.y, p.theta).T
        return x, y, np.full(len(x), self.utility), self.noise + self.noise_per_m * r


class RoadUtility(UtilityBehavior):
    """The road: ``utility`` along its centerline every ``spacing_m`` within ``reach_m``
    ahead; extent ``radius`` (default a quarter of the road width)."""

    kind: ClassVar[Literal["event", "path"]] = "path"

    def __init__(
        self,
        name: str = "road",
        *,
        scenario: str | None = None,
        road: Any = None,
        width: float | None = None,
        utility: float = 1.0,
        spacing_m: float = 1.0,
        reach_m: float = 30.0,
        sigma_m: float = 0.1,
        radius: float | None = None,
        **kwargs: Any,
    ) -> None:
        road, width = road_from(road, width, scenario)
        kwargs.setdefault("rate_hz", 2.0)
        kwargs.setdefault("ttl_s", 5.0)
        super().__init__(name, radius=radius or positive(width, "width") / 4, **kwargs)
        self.road = Polyline(road)
        self.utility = float(utility)
        self.spacing = positive(spacing_m, "spacing_m")
        self.reach = positive(reach_m, "reach_m")
        self.sigma = float(sigma_m)

    def vote(self, inputs: Inputs) -> Elements | None:
        st = inputs.state
        if st is None:
            return None
        pts = along(self.road, st.pose, self.spacing, self.reach)
        n = len(pts)
        return pts[:, 0], pts[:, 1], np.full(n, self.utility), np.full(n, self.sigma)


class GoalUtility(UtilityBehavior):
    """The goal: one element of ``utility`` at ``goal``, of extent ``max(radius, spread *
    distance)`` so that, from afar, every arc heading toward it gains."""

    def __init__(
        self,
        name: str = "goal",
        *,
        goal: Any = (40.0, 0.0),
        utility: float = 1.0,
        radius: float = 1.0,
        spread: float = 0.5,
        **kwargs: Any,
    ) -> None:
        kwargs.setdefault("rate_hz", 2.0)
        kwargs.setdefault("ttl_s", 5.0)
        super().__init__(name, radius=radius, **kwargs)
        self.goal = parse_point(goal, "goal")
        self.utility = float(utility)
        self.spread = float(spread)
        self.min_radius = float(radius)

    def vote(self, inputs: Inputs) -> Elements | None:
        st = inputs.state
        if st is None:
            return None
        d = math.hypot(self.goal[0] - st.pose.x, self.goal[1] - st.pose.y)
        self.radius = max(self.min_radius, self.spread * d)
        return [self.goal[0]], [self.goal[1]], [self.utility], [0.0]


class RouteUtility(UtilityBehavior):
    """The planner's route: A* on the scenario's a-priori map (as the turn planner,
    :class:`behaviors.planner.GlobalPlanner`), ``utility`` every ``spacing_m`` along it
    within ``reach_m`` ahead. Replans every ``replan_s`` or when the vehicle strays
    more than ``stray_distance`` m from it."""

    kind: ClassVar[Literal["event", "path"]] = "path"

    def __init__(
        self,
        name: str = "route",
        *,
        scenario: str,
        goal: Any = None,
        utility: float = 0.5,
        spacing_m: float = 1.0,
        reach_m: float = 20.0,
        sigma_m: float = 0.3,
        radius: float = 0.5,
        resolution: float = 0.25,
        inflate: float = 0.6,
        replan_s: float = 5.0,
        stray_distance: float = 2.0,
        **kwargs: Any,
    ) -> None:
        from damn.sim import load_scenario

        kwargs.setdefault("rate_hz", 0.5)
        kwargs.setdefault("ttl_s", 10.0)
        super().__init__(name, radius=radius, **kwargs)
        sc = load_scenario(scenario)
        self.goal = parse_point(goal, "goal") if goal is not None else (sc.goal[0], sc.goal[1])
        self.grid = Grid(
            sc, resolution=resolution, inflate=inflate, comfort_distance=1.0, comfort_weight=2.0
        )
        self.inflate = float(inflate)
        self.resolution = float(resolution)
        self.utility = float(utility)
        self.spacing = positive(spacing_m, "spacing_m")
        self.reach = positive(reach_m, "reach_m")
        self.sigma = float(sigma_m)
        self.replan_s = positive(replan_s, "replan_s")
        self.stray = positive(stray_distance, "stray_distance")
        self.plan: Polyline | None = None
        self._plan_ns: int | None = None

    def make_plan(self, x: float, y: float) -> Polyline | None:
        return plan_route(self.grid, (x, y), self.goal, self.inflate, self.resolution)

    def vote(self, inputs: Inputs) -> Elements | None:
        st = inputs.state
        if st is None:
            return None
        p = st.pose
        stale = self._plan_ns is None or st.stamp_ns - self._plan_ns > self.replan_s * NS
        strayed = self.plan is not None and abs(self.plan.project(p.x, p.y).offset) > self.stray
        if self.plan is None or stale or strayed:
            self._plan_ns = st.stamp_ns
            self.plan = self.make_plan(p.x, p.y)
        if self.plan is None:
            return None
        pts = along(self.plan, p, self.spacing, self.reach, behind=0.0)
        n = len(pts)
        return pts[:, 0], pts[:, 1], np.full(n, self.utility), np.full(n, self.sigma)
