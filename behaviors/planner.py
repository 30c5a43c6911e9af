"""A global planner as a behavior: plans on an a-priori map and *advises* by voting.

"Higher-level planners are instantiated as behaviors and send votes to the arbiter just as
any other behavior would. Thus, plans are not used in a top-down fashion but rather as a
source of advice" (Rosenblatt, DAMN). :class:`GlobalPlanner` runs A* on an occupancy grid
built from a scenario's known obstacles and votes for the arc that follows the plan; obstacle
avoidance (which sees what the map does not) still has its say in the arbiter.
"""

from __future__ import annotations

import heapq
import math
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from behaviors.follow_road import Polyline
from behaviors.seek_goal import (
    clip_to_space,
    default_bump_width,
    goal_from,
    positive,
    pursuit_curvature,
)
from damn import Inputs, TurnBehavior, bump
from damn.clock import NS
from damn.messages import VehicleState
from damn.sim import ObstacleMap, Scenario, load_scenario

_SQRT2 = math.sqrt(2.0)
#: Cells per signed-distance query batch when building the grid (bounds memory).
_CHUNK = 4096


class Grid:
    """An occupancy grid over a scenario's bounds, for planning.

    Cell ``(i, j)`` has its centre at ``(xmin + (i + 0.5) res, ymin + (j + 0.5) res)`` (m).
    A cell is free when its centre is more than ``inflate`` m from every obstacle (and wall,
    if the bounds are walls); ``penalty`` (>= 0, dimensionless) is an extra cost per metre
    travelled through cells within ``comfort_distance`` m of the inflated obstacles, so paths
    keep some room when they can.
    """

    def __init__(
        self,
        scenario: Scenario,
        *,
        resolution: float,
        inflate: float,
        comfort_distance: float,
        comfort_weight: float,
    ) -> None:
        xmin, ymin, xmax, ymax = scenario.bounds
        self.res = resolution
        self.x0 = xmin
        self.y0 = ymin
        self.nx = max(1, math.ceil((xmax - xmin) / resolution))
        self.ny = max(1, math.ceil((ymax - ymin) / resolution))
        xs = xmin + (np.arange(self.nx) + 0.5) * resolution
        ys = ymin + (np.arange(self.ny) + 0.5) * resolution
        gx, gy = np.meshgrid(xs, ys, indexing="ij")
        omap = ObstacleMap.from_scenario(scenario)
        flat_x, flat_y = gx.ravel(), gy.ravel()
        sd = np.empty(flat_x.size, dtype=np.float64)
        for start in range(0, flat_x.size, _CHUNK):
            sl = slice(start, start + _CHUNK)
            sd[sl] = omap.signed_distances(flat_x[sl], flat_y[sl])
        self.clearance = sd.reshape(self.nx, self.ny)  # signed distance to obstacles (m)
        self.free = self.clearance > inflate
        if comfort_distance > 0.0 and comfort_weight > 0.0:
            near = np.clip(1.0 - (self.clearance - inflate) / comfort_distance, 0.0, 1.0)
            self.penalty = comfort_weight * near
        else:
            self.penalty = np.zeros_like(self.clearance)

    def cell_of(self, x: float, y: float) -> tuple[int, int]:
        """The cell containing world point ``(x, y)`` (m), clipped into the grid."""
        i = int(np.clip(math.floor((x - self.x0) / self.res), 0, self.nx - 1))
        j = int(np.clip(math.floor((y - self.y0) / self.res), 0, self.ny - 1))
        return i, j

    def center(self, i: int, j: int) -> tuple[float, float]:
        """World centre (m) of cell ``(i, j)``."""
        return self.x0 + (i + 0.5) * self.res, self.y0 + (j + 0.5) * self.res

    def nearest_free(self, x: float, y: float, radius: float) -> tuple[int, int] | None:
        """The free cell whose centre is nearest ``(x, y)`` within ``radius`` m, or None."""
        i, j = self.cell_of(x, y)
        if self.free[i, j]:
            return i, j
        n = math.ceil(radius / self.res) + 1
        i0, i1 = max(0, i - n), min(self.nx, i + n + 1)
        j0, j1 = max(0, j - n), min(self.ny, j + n + 1)
        window = self.free[i0:i1, j0:j1]
        if not window.any():
            return None
        ci = self.x0 + (np.arange(i0, i1) + 0.5) * self.res
        cj = self.y0 + (np.arange(j0, j1) + 0.5) * self.res
        d2 = (ci[:, None] - x) ** 2 + (cj[None, :] - y) ** 2
        d2 = np.where(window, d2, np.inf)
        a, b = np.unravel_index(int(np.argmin(d2)), d2.shape)
        if d2[a, b] > radius * radius:
            return None
        return i0 + int(a), j0 + int(b)

    def astar(self, start: tuple[int, int], goal: tuple[int, int]) -> list[tuple[int, int]] | None:
        """Cheapest 8-connected path of free cells from ``start`` to ``goal`` (both free), or
        None. Step cost: length (m) times ``1 + penalty`` of the cell entered; diagonal steps
        may not cut the corner of a blocked cell. Octile-distance heuristic (admissible)."""
        nx, ny, res = self.nx, self.ny, self.res
        free = self.free.ravel().tolist()
        pen = self.penalty.ravel().tolist()
        s = start[0] * ny + start[1]
        g = goal[0] * ny + goal[1]
        gi, gj = goal
        moves = [
            (di, dj, (_SQRT2 if di and dj else 1.0) * res)
            for di in (-1, 0, 1)
            for dj in (-1, 0, 1)
            if di or dj
        ]
        best: dict[int, float] = {s: 0.0}
        parent: dict[int, int] = {}
        heap: list[tuple[float, float, int]] = [(0.0, 0.0, s)]
        closed: set[int] = set()
        k = _SQRT2 - 1.0
        while heap:
            _, cost, cur = heapq.heappop(heap)
            if cur in closed:
                continue
            if cur == g:
                path = [cur]
                while cur in parent:
                    cur = parent[cur]
                    path.append(cur)
                path.reverse()
                return [(c // ny, c % ny) for c in path]
            closed.add(cur)
            ci, cj = divmod(cur, ny)
            for di, dj, step in moves:
                ni, nj = ci + di, cj + dj
                if not (0 <= ni < nx and 0 <= nj < ny):
                    continue
                nxt = ni * ny + nj
                if not free[nxt] or nxt in closed:
                    continue
                if di and dj and not (free[ci * ny + nj] and free[ni * ny + cj]):
                    continue
                c = cost + step * (1.0 + pen[nxt])
                if c < best.get(nxt, math.inf):
                    best[nxt] = c
                    parent[nxt] = cur
                    ax, ay = abs(ni - gi), abs(nj - gj)
                    h = res * (max(ax, ay) + k * min(ax, ay))
                    heapq.heappush(heap, (c + h, c, nxt))
        return None


def plan_route(
    grid: Grid,
    start: tuple[float, float],
    goal: tuple[float, float],
    inflate: float,
    resolution: float,
) -> Polyline | None:
    """A* on ``grid`` from world ``start`` to ``goal`` (each snapped to the nearest free
    cell); the path as a polyline from ``start`` to ``goal`` (m), or None when none exists."""
    snap = max(inflate + 2.0 * resolution, 1.0)
    a = grid.nearest_free(*start, snap)
    b = grid.nearest_free(*goal, snap)
    if a is None or b is None:
        return None
    cells = grid.astar(a, b)
    if cells is None:
        return None
    return Polyline([start, *(grid.center(i, j) for i, j in cells), goal])


class GlobalPlanner(TurnBehavior):
    """Votes for the arc that follows an A* plan on the scenario's a-priori map.

    At construction the scenario's known obstacles are rasterized into an occupancy grid
    (:class:`Grid`, cells ``resolution`` m, obstacles inflated by ``inflate`` m, a soft cost
    near them). On a vote tick, when there is no plan, the vehicle strayed more than
    ``stray_distance`` m from it, or it is older than ``replan_s`` (vehicle-state time), A*
    (8-connected) plans from the vehicle's cell (or the nearest free one) to the goal's. The
    desired curvature is pure pursuit toward the point ``lookahead`` m further along the plan
    than the vehicle's projection onto it; votes are a Gaussian bump around it. Votes None
    until the state arrives, within ``arrive_radius`` of the goal, and when no plan exists
    (logged as a warning at most once per 10 s; a failed plan is retried after ``replan_s``).

    Params:
        scenario: bundled scenario name or TOML path (or a :class:`damn.sim.Scenario`, from
            Python) giving the map (its circles, polygons and walled bounds) and the grid area.
        goal: ``[x, y]`` (m, world frame); default the scenario's goal.
        resolution: grid cell size (m), default 0.25.
        inflate: obstacle inflation (m) -- cells closer than this to an obstacle are blocked;
            default 0.6 (vehicle radius 0.35 plus a margin).
        comfort_distance, comfort_weight: beyond the inflation, cells within
            ``comfort_distance`` m (default 1.0) of obstacles cost up to ``1 + comfort_weight``
            (default 2.0) times their length, linearly; set either to 0 for plain shortest paths.
        lookahead: pure-pursuit look-ahead along the plan (m), default 3.0.
        stray_distance: replan when farther than this from the plan (m), default 2.0.
        replan_s: replan at least this often (s of vehicle-state time), default 5.0.
        width: bump width (1/m); default ``0.25 * max_curvature``.
        arrive_radius: go silent within this distance of the goal (m), default 0.3.
        rate_hz: vote rate, default 2 Hz (the plan is cached, so a vote is cheap; the
            arbiter ignores votes computed more than 2 m / 0.5 rad away from the current pose,
            which at 1.5 m/s rules out the very slow rates planners usually run at).
        ttl_s: vote time-to-live, default 4 s.
        bins, max_curvature, ... : see TurnBehavior.
    """

    def __init__(
        self,
        name: str,
        *,
        scenario: str | Scenario,
        goal: Sequence[float] | None = None,
        resolution: float = 0.25,
        inflate: float = 0.6,
        comfort_distance: float = 1.0,
        comfort_weight: float = 2.0,
        lookahead: float = 3.0,
        stray_distance: float = 2.0,
        replan_s: float = 5.0,
        width: float | None = None,
        arrive_radius: float = 0.3,
        rate_hz: float = 2.0,
        ttl_s: float = 4.0,
        **kwargs: Any,
    ) -> None:
        super().__init__(name, rate_hz=rate_hz, ttl_s=ttl_s, **kwargs)
        sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
        self.scenario = sc
        self.goal = goal_from(goal, None) if goal is not None else (sc.goal[0], sc.goal[1])
        self.resolution = positive(resolution, "resolution")
        if not (math.isfinite(inflate) and inflate >= 0.0):
            raise ValueError(f"inflate must be >= 0 m, got {inflate!r}")
        self.inflate = float(inflate)
        self.lookahead = positive(lookahead, "lookahead")
        self.stray_distance = positive(stray_distance, "stray_distance")
        self.replan_s = positive(replan_s, "replan_s")
        self.width = default_bump_width(self.space, width)
        self.arrive_radius = float(arrive_radius)
        self.grid = Grid(
            sc,
            resolution=self.resolution,
            inflate=self.inflate,
            comfort_distance=float(comfort_distance),
            comfort_weight=float(comfort_weight),
        )
        self.plan: Polyline | None = None
        self.plans_made = 0
        self.plans_failed = 0
        self._plan_ns: int | None = None  # state stamp of the last planning attempt
        self._progress = 0.0  # station (m) of the vehicle's last projection onto the plan
        self._last_warning = -math.inf  # time.monotonic() of the last "no plan" log line

    # ------------------------------------------------------------------ planning

    def make_plan(self, x: float, y: float) -> Polyline | None:
        """A* from world ``(x, y)`` to the goal; the path as a polyline starting at ``(x, y)``
        and ending at the goal (m), or None when no path exists."""
        return plan_route(self.grid, (x, y), self.goal, self.inflate, self.resolution)

    def _replan(self, x: float, y: float, stamp_ns: int) -> None:
        self._plan_ns = stamp_ns
        self.plan = self.make_plan(x, y)
        self._progress = 0.0
        if self.plan is not None:
            self.plans_made += 1
            return
        self.plans_failed += 1
        now = time.monotonic()
        if now - self._last_warning >= 10.0:
            self._last_warning = now
            self.log.warning(
                "no path from (%.2f, %.2f) to goal (%.2f, %.2f) on the map of %r; not voting",
                x,
                y,
                self.goal[0],
                self.goal[1],
                self.scenario.name,
            )

    def _due(self, stamp_ns: int) -> bool:
        if self._plan_ns is None or stamp_ns < self._plan_ns:
            return True
        return stamp_ns - self._plan_ns >= self.replan_s * NS

    # ------------------------------------------------------------------ voting

    def desired_curvature(self, state: VehicleState) -> float | None:
        """Clipped pure-pursuit curvature (1/m) along the plan (replanning as needed), or
        None when arrived or without a plan."""
        pose = state.pose
        gx, gy = self.goal
        if math.hypot(gx - pose.x, gy - pose.y) <= self.arrive_radius:
            return None
        if self._due(state.stamp_ns):  # first plan, periodic replan, or retry after failure
            self._replan(pose.x, pose.y, state.stamp_ns)
        if self.plan is None:
            return None
        window = max(5.0, 2.0 * self.lookahead)
        proj = self.plan.project(pose.x, pose.y, self._progress - 1.0, self._progress + window)
        if proj.distance > self.stray_distance:
            self._replan(pose.x, pose.y, state.stamp_ns)
            if self.plan is None:
                return None
            proj = self.plan.project(pose.x, pose.y, 0.0, window)
        self._progress = max(self._progress, proj.station)
        station = min(proj.station + self.lookahead, self.plan.length)
        tx, ty = self.plan.point_at(station)
        return clip_to_space(self.space, pursuit_curvature(pose, tx, ty))

    def vote(self, inputs: Inputs) -> NDArray[np.float64] | None:
        state = inputs.get("state")
        if not isinstance(state, VehicleState):
            return None
        k = self.desired_curvature(state)
        if k is None:
            return None
        return bump(self.space, k, self.width)
