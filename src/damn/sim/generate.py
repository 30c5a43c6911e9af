"""Simulator scenario generation: deterministic benchmark scenarios from a kind and a seed.

:func:`generate_scenario` (also reached through ``gen:<kind>:<seed>`` specs in
:func:`~damn.sim.files.load_scenario`) builds one of :data:`SCENARIO_KINDS` with the
``_gen_*`` generators and their geometry helpers, redrawing until
:func:`free_path_exists` holds. Pure numpy; the results are
:class:`~damn.sim.scenario.Scenario` models.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Final, Literal, get_args

import numpy as np
from numpy.typing import NDArray

from damn.geometry import offset_polyline
from damn.sim.obstacles import CircleObstacle, ObstacleMap, PolygonObstacle
from damn.sim.scenario import Pose, Road, Scenario

__all__ = [
    "HARD_KINDS",
    "SCENARIO_KINDS",
    "ScenarioKind",
    "free_path_exists",
    "generate_scenario",
]

FloatArray = NDArray[np.float64]

ScenarioKind = Literal["clutter", "corridor", "u_trap", "road", "narrow_gap"]
#: The kinds of the navigation benchmark's main suite, accepted by :func:`generate_scenario`.
SCENARIO_KINDS: Final[tuple[str, ...]] = get_args(ScenarioKind)
HardKind = Literal["dead_end", "tight_gap"]
#: Harder kinds, also accepted by :func:`generate_scenario`: a car-like vehicle (turning
#: radius 2 m) gets out of them only by reversing.
HARD_KINDS: Final[tuple[str, ...]] = get_args(HardKind)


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
    a0 = float(rng.uniform(0, math.tau))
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
        inner = offset_polyline(pts, side * 0.5 * width)
        outer = offset_polyline(pts, side * (0.5 * width + thick))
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


def _gen_dead_end(rng: np.random.Generator, seed: int) -> Scenario:
    """The vehicle starts inside a blind pocket narrower than its turning circle, facing
    its closed end; the goal is behind it, off to one side."""
    width = float(rng.uniform(2.4, 3.2))  # inner width (m): a U-turn needs > 4.7 m
    depth = float(rng.uniform(4.0, 6.0))  # from the opening to the closed end (m)
    ahead = float(rng.uniform(1.5, 2.5))  # start to the closed end (m)
    thick = 0.4
    x1 = ahead  # closed end
    x0 = ahead - depth  # opening
    h = 0.5 * width
    polygons = [
        _box(x1, -h - thick, x1 + thick, h + thick),
        _box(x0, h, x1, h + thick),
        _box(x0, -h - thick, x1, -h),
    ]
    side = 1.0 if rng.random() < 0.5 else -1.0
    goal = (x0 - float(rng.uniform(6.0, 10.0)), side * float(rng.uniform(2.0, 5.0)))
    keep = [(0.0, 0.0, 2.0), (goal[0], goal[1], 1.5), (0.5 * (x0 + x1), 0.0, 0.5 * depth + h + 2)]
    circles: list[CircleObstacle] = []
    for _ in range(int(rng.integers(0, 4))):
        r = float(rng.uniform(0.3, 0.7))
        px, py = float(rng.uniform(goal[0] - 2.0, x1 + 3.0)), float(rng.uniform(-9.0, 9.0))
        if _far_from(px, py, r, keep):
            circles.append(CircleObstacle(x=px, y=py, radius=r))
    return Scenario(
        name=f"dead_end_{seed}",
        description="A blind pocket narrower than the turning circle, the goal behind it.",
        bounds=(goal[0] - 4.0, -10.0, x1 + 4.0, 10.0),
        start=Pose(x=0.0, y=0.0, theta=float(rng.uniform(-0.15, 0.15))),
        goal=goal,
        circles=circles,
        polygons=polygons,
    )


def _gen_tight_gap(rng: np.random.Generator, seed: int) -> Scenario:
    """A wall across the way close ahead, its one gap off to the side: too close for the
    S-turn a 2 m turning radius needs, so the vehicle must back off first."""
    wx = float(rng.uniform(2.0, 2.8))  # wall (m ahead of the start)
    thick = 0.4
    gap = float(rng.uniform(1.5, 1.9))
    side = 1.0 if rng.random() < 0.5 else -1.0
    yc = side * float(rng.uniform(3.0, 3.8))  # the gap's centre (m)
    ymin, ymax = -8.0, 8.0
    polygons = [
        _box(wx, ymin - 0.5, wx + thick, yc - 0.5 * gap),
        _box(wx, yc + 0.5 * gap, wx + thick, ymax + 0.5),
    ]
    dist = float(rng.uniform(10.0, 14.0))
    goal = (dist, float(rng.uniform(-2.0, 2.0)))
    return Scenario(
        name=f"tight_gap_{seed}",
        description="A wall close ahead with one gap off to the side, nearer than an S-turn allows.",
        bounds=(-6.0, ymin, dist + 3.0, ymax),
        start=Pose(x=0.0, y=0.0, theta=0.0),
        goal=goal,
        polygons=polygons,
    )


_GENERATORS: Final = {
    "clutter": _gen_clutter,
    "corridor": _gen_corridor,
    "u_trap": _gen_u_trap,
    "road": _gen_road,
    "narrow_gap": _gen_narrow_gap,
    "dead_end": _gen_dead_end,
    "tight_gap": _gen_tight_gap,
}


def generate_scenario(kind: ScenarioKind | HardKind | str, seed: int) -> Scenario:
    """Generate a benchmark scenario of ``kind`` (one of :data:`SCENARIO_KINDS` or
    :data:`HARD_KINDS`),
    deterministically from ``seed``.

    The vehicle circle is free at start and goal, and :func:`free_path_exists` holds
    (candidates failing it are redrawn from the same rng stream).
    """
    try:
        gen = _GENERATORS[kind]
    except KeyError:
        raise ValueError(
            f"unknown scenario kind {kind!r}; expected one of {SCENARIO_KINDS + HARD_KINDS}"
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
