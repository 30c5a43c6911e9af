"""Unit tests for the concrete behaviors in ``behaviors/``: ``vote()`` called directly.

No bus: inputs are :class:`damn.Inputs` built from messages; behaviors that need the node
clock get a :class:`damn.clock.ManualClock`.
"""

from __future__ import annotations

import importlib
import inspect
import json
import logging
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from behaviors.avoid import AvoidObstacles, arc_free_distances, scan_points
from behaviors.follow_road import FollowRoad, Polyline
from behaviors.planner import GlobalPlanner
from behaviors.seek_goal import SeekGoal, pursuit_curvature
from behaviors.speed import Cruise, CurvatureLimit, GoalApproach, SlowNearObstacles
from behaviors.teleop import Teleop, TeleopSpeed
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray

from damn import Inputs, SpeedBehavior, TurnBehavior
from damn.clock import ManualClock
from damn.messages import Pose2D, RangeScan, TeleopCommand, VehicleState, pack_f32
from damn.node import make_node
from damn.sim import (
    CircleObstacle,
    ObstacleMap,
    PolygonObstacle,
    Pose,
    Scenario,
    load_scenario,
    save_scenario,
)
from damn.spaces import arc_collision_distances, curvature_space

NS = 1_000_000_000
BEAMS = 61
ANGLE_MIN = -math.pi / 2
ANGLE_INC = math.pi / (BEAMS - 1)
MAX_RANGE = 8.0

# --- helpers -----------------------------------------------------------------------------


def state(
    x: float = 0.0,
    y: float = 0.0,
    theta: float = 0.0,
    *,
    stamp_s: float = 0.0,
    speed: float = 0.0,
    curvature: float = 0.0,
) -> VehicleState:
    return VehicleState(
        stamp_ns=int(stamp_s * NS),
        pose=Pose2D(x=x, y=y, theta=theta),
        speed=speed,
        curvature=curvature,
    )


def scan_of(
    ranges: Any,
    *,
    angle_min: float = ANGLE_MIN,
    angle_increment: float = ANGLE_INC,
    max_range: float = MAX_RANGE,
    pose: Pose2D | None = None,
) -> RangeScan:
    return RangeScan(
        stamp_ns=0,
        pose=pose or Pose2D(x=0.0, y=0.0, theta=0.0),
        angle_min=angle_min,
        angle_increment=angle_increment,
        max_range=max_range,
        ranges=pack_f32(ranges),
    )


def scan_circles(*circles: tuple[float, float, float]) -> RangeScan:
    """A 61-beam, 180-degree scan from the origin (heading +x) of circles (x, y, radius)."""
    omap = ObstacleMap([CircleObstacle(x=x, y=y, radius=r) for x, y, r in circles])
    angles = ANGLE_MIN + ANGLE_INC * np.arange(BEAMS, dtype=np.float64)
    return scan_of(omap.raycast(0.0, 0.0, angles, MAX_RANGE))


def peak(b: TurnBehavior, votes: NDArray[np.float64] | None) -> float:
    """The curvature (1/m) a turn behavior votes for most."""
    assert votes is not None
    return float(b.space.values[int(np.argmax(votes))])


def check_votes(b: TurnBehavior, votes: Any) -> NDArray[np.float64]:
    assert votes is not None
    a = np.asarray(votes, dtype=np.float64)
    assert a.shape == (b.space.n,)
    assert np.all(np.isfinite(a))
    assert np.all((a >= -1.0) & (a <= 1.0))
    return a


# --- AvoidObstacles ----------------------------------------------------------------------


def test_avoid_votes_against_obstacle_ahead_and_for_free_turns() -> None:
    b = AvoidObstacles("avoid", max_curvature=0.5)
    votes = check_votes(b, b.vote(Inputs(state=state(), scan=scan_circles((3.0, 0.0, 0.5)))))
    mid = b.space.n // 2
    assert votes[mid] < 0.0  # straight runs into the obstacle after ~2 m
    # the sharpest turns are free
    assert votes[0] == 1.0
    assert votes[-1] == 1.0
    # Symmetric obstacle -> symmetric votes; vote falls toward the blocked straight arc.
    np.testing.assert_allclose(votes, votes[::-1], atol=1e-6)
    assert np.all(np.diff(votes[: mid + 1]) <= 1e-9)


def test_avoid_votes_fully_against_arcs_blocked_within_stop_distance() -> None:
    b = AvoidObstacles("avoid", max_curvature=0.5, stop_distance=1.0)
    inputs = Inputs(state=state(), scan=scan_circles((1.3, 0.3, 0.15)))  # close, a bit left
    votes = check_votes(b, b.vote(inputs))
    found = b.free_distances(inputs)
    assert found is not None
    blocked = found[0] <= 1.0
    # straight and left run into it
    assert blocked[b.space.n // 2]
    assert blocked[-1]
    assert np.all(votes[blocked] == -1.0)
    assert votes[0] == 1.0  # a sharp right turn passes it


def test_avoid_mirrored_obstacle_gives_mirrored_votes() -> None:
    b = AvoidObstacles("avoid", max_curvature=0.5)
    left = check_votes(b, b.vote(Inputs(state=state(), scan=scan_circles((3.0, 0.8, 0.5)))))
    right = check_votes(b, b.vote(Inputs(state=state(), scan=scan_circles((3.0, -0.8, 0.5)))))
    np.testing.assert_allclose(left, right[::-1], atol=1e-5)
    mid = b.space.n // 2
    assert left[:mid].sum() > left[mid + 1 :].sum()  # obstacle on the left: prefer right turns
    assert left.min() < 0.0


def test_avoid_without_scan_votes_none_and_without_state_still_votes() -> None:
    b = AvoidObstacles("avoid")
    assert b.vote(Inputs(state=state(), scan=None)) is None
    check_votes(b, b.vote(Inputs(state=None, scan=scan_circles((3.0, 0.0, 0.5)))))


def test_avoid_moves_scan_points_to_the_latest_pose() -> None:
    scan = scan_circles((4.0, 0.0, 0.3))
    p0 = scan_points(scan)
    p1 = scan_points(scan, state(1.0, 0.0, 0.0))
    np.testing.assert_allclose(p1, p0 - [1.0, 0.0], atol=1e-9)
    p2 = scan_points(scan, state(0.0, 0.0, math.pi / 2))  # turned left: obstacle on the right
    np.testing.assert_allclose(p2, np.stack((p0[:, 1], -p0[:, 0]), axis=1), atol=1e-6)
    b = AvoidObstacles("avoid", max_curvature=0.5)
    here = check_votes(b, b.vote(Inputs(state=state(), scan=scan)))
    closer = check_votes(b, b.vote(Inputs(state=state(1.0, 0.0, 0.0), scan=scan)))
    assert closer[b.space.n // 2] < here[b.space.n // 2]


def test_arc_free_distances_exact_cases() -> None:
    r = 0.45
    # Straight line, point 0.2 m to the side at x = 3: contact at 3 - sqrt(r^2 - 0.2^2).
    d = arc_free_distances([0.0], [[3.0, 0.2]], vehicle_radius=r, max_distance=8.0)
    assert d[0] == pytest.approx(3.0 - math.sqrt(r * r - 0.04), abs=1e-12)
    # Left turn of radius 2 (centre (0, 2)); a point on the path a quarter turn ahead, (2, 2):
    # contact half-angle Delta with sin(Delta/2) = r / (2 R): s = R (pi/2 - Delta).
    delta = 2.0 * math.asin(r / 4.0)
    d = arc_free_distances([0.5], [[2.0, 2.0]], vehicle_radius=r, max_distance=8.0)
    assert d[0] == pytest.approx(2.0 * (math.pi / 2 - delta), abs=1e-12)
    # Right turn mirrors it; behind, beside and within reach.
    d = arc_free_distances([-0.5], [[2.0, -2.0]], vehicle_radius=r, max_distance=8.0)
    assert d[0] == pytest.approx(2.0 * (math.pi / 2 - delta), abs=1e-12)
    d = arc_free_distances([0.0, 0.1], [[-3.0, 0.0]], vehicle_radius=r, max_distance=8.0)
    assert d[0] == 8.0
    assert d[1] == 8.0
    d = arc_free_distances([0.0, 0.3], [[0.2, 0.1]], vehicle_radius=r, max_distance=8.0)
    assert np.all(d == 0.0)
    assert np.all(
        arc_free_distances([0.0, 0.2], np.zeros((0, 2)), vehicle_radius=r, max_distance=5.0) == 5.0
    )


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), max_curvature=st.floats(0.05, 2.0))
def test_arc_free_distances_agrees_with_library(seed: int, max_curvature: float) -> None:
    """Equal to damn.spaces.arc_collision_distances (a sampled, conservative version of the
    same model) except where the library misses a graze between samples (it is then longer)."""
    rng = np.random.default_rng(seed)
    ks = np.concatenate((curvature_space(21, max_curvature).values, [1e-7, -1e-7, 1e-5]))
    pts = rng.uniform(-8.0, 8.0, size=(int(rng.integers(1, 40)), 2))
    mine = arc_free_distances(ks, pts, vehicle_radius=0.45, max_distance=8.0)
    lib = arc_collision_distances(ks, pts, vehicle_radius=0.45, max_distance=8.0)
    assert np.all((np.abs(mine - lib) < 1e-3) | (lib > mine))


@settings(max_examples=150, deadline=None)
@given(
    ranges=st.lists(st.floats(0.0, 30.0), min_size=1, max_size=120),
    max_range=st.floats(1.5, 30.0),
    angle_min=st.floats(-math.pi, 0.0),
    angle_increment=st.floats(0.0, 0.2),
    bins=st.integers(1, 50).map(lambda n: 2 * n + 1),
    max_curvature=st.floats(0.01, 3.0),
    pose=st.tuples(st.floats(-2.0, 2.0), st.floats(-2.0, 2.0), st.floats(-4.0, 4.0)),
)
def test_avoid_votes_are_valid_for_any_scan(
    ranges: list[float],
    max_range: float,
    angle_min: float,
    angle_increment: float,
    bins: int,
    max_curvature: float,
    pose: tuple[float, float, float],
) -> None:
    b = AvoidObstacles("avoid", bins=bins, max_curvature=max_curvature)
    r = np.minimum(np.asarray(ranges), max_range)
    scan = scan_of(r, angle_min=angle_min, angle_increment=angle_increment, max_range=max_range)
    for s in (None, state(*pose)):
        check_votes(b, b.vote(Inputs(state=s, scan=scan)))


# --- SeekGoal ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("goal", "sign"), [((0.0, 10.0), 1), ((0.0, -10.0), -1), ((10.0, 0.0), 0), ((5.0, 1.0), 1)]
)
def test_seek_goal_turns_toward_the_goal(goal: tuple[float, float], sign: int) -> None:
    b = SeekGoal("seek", goal=list(goal), max_curvature=0.5)
    k = peak(b, check_votes(b, b.vote(Inputs(state=state()))))
    if sign == 0:
        assert abs(k) <= b.space.step / 2
    else:
        assert np.sign(k) == sign
        assert abs(k) > b.space.step


def test_seek_goal_pure_pursuit_formula() -> None:
    b = SeekGoal("seek", goal=[4.0, 4.0], max_curvature=0.5, lookahead=4.0)
    # alpha = pi/4, L = min(4 sqrt 2, 4) = 4: k = 2 sin(pi/4) / 4.
    assert b.desired_curvature(state().pose) == pytest.approx(2 * math.sin(math.pi / 4) / 4)
    # A heading pose: goal straight ahead of a vehicle facing north-east.
    assert b.desired_curvature(state(0, 0, math.pi / 4).pose) == pytest.approx(0.0, abs=1e-12)
    # Clipped into the space; behind -> hardest turn toward its side.
    assert SeekGoal("s", goal=[0.5, 1.0]).desired_curvature(state().pose) == 0.125
    assert pursuit_curvature(state().pose, -5.0, -0.1, 4.0) == pytest.approx(-0.5)
    assert pursuit_curvature(state().pose, -5.0, 0.1, 4.0) == pytest.approx(0.5)


def test_seek_goal_none_until_state_and_at_goal() -> None:
    b = SeekGoal("seek", goal=[3.0, 0.0])
    assert b.vote(Inputs(state=None)) is None
    assert b.vote(Inputs(state=state(2.9, 0.0))) is None


# --- FollowRoad --------------------------------------------------------------------------

ROAD = [[0.0, 0.0], [50.0, 0.0]]


def test_follow_road_steers_back_to_the_centerline() -> None:
    b = FollowRoad("road", road=ROAD, width=4.0, max_curvature=0.5)
    right = peak(b, check_votes(b, b.vote(Inputs(state=state(10.0, -1.5)))))
    left = peak(b, check_votes(b, b.vote(Inputs(state=state(10.0, 1.5)))))
    on = peak(b, check_votes(b, b.vote(Inputs(state=state(10.0, 0.0)))))
    assert right > b.space.step  # right of the road: steer left
    assert left < -b.space.step
    assert abs(on) <= b.space.step / 2
    # Heading off the road to the left while on the centerline: steer right.
    assert peak(b, b.vote(Inputs(state=state(10.0, 0.0, 0.4)))) < 0.0


def test_follow_road_fades_far_from_the_road() -> None:
    b = FollowRoad("road", road=ROAD, width=4.0)
    full = check_votes(b, b.vote(Inputs(state=state(10.0, -3.9))))
    half = check_votes(b, b.vote(Inputs(state=state(10.0, -6.0))))
    assert np.max(np.abs(full)) == pytest.approx(1.0)
    assert np.max(np.abs(half)) == pytest.approx(0.5, abs=1e-6)
    assert b.vote(Inputs(state=state(10.0, -8.5))) is None
    assert b.vote(Inputs(state=None)) is None


def test_follow_road_bends_and_extends_past_the_end() -> None:
    b = FollowRoad("road", road=[[0, 0], [10, 0], [10, 10]], width=3.0, max_curvature=0.5)
    assert peak(b, b.vote(Inputs(state=state(8.5, 0.0)))) > 0.0  # the road turns left ahead
    assert abs(peak(b, b.vote(Inputs(state=state(10.0, 12.0, math.pi / 2))))) < 0.02


def test_polyline_project_and_point_at() -> None:
    line = Polyline([[0, 0], [10, 0], [10, 10]])
    assert line.length == 20.0
    assert line.point_at(15.0) == (10.0, 5.0)
    assert line.point_at(23.0) == (10.0, 13.0)
    p = line.project(4.0, -1.0)
    assert (p.station, p.distance, p.offset) == pytest.approx((4.0, 1.0, -1.0))
    # Windowed search ignores the nearer part outside the window.
    p = line.project(9.0, 5.0, lo=12.0)
    assert p.station == pytest.approx(15.0)
    assert p.distance == pytest.approx(1.0)


# --- GlobalPlanner -----------------------------------------------------------------------


def rollout(
    b: TurnBehavior, start: tuple[float, float, float], steps: int, dt: float = 0.2
) -> list[tuple[float, float]]:
    """Drive a unicycle at 1 m/s on the curvature each vote peaks at, until it votes None."""
    x, y, th = start
    path = [(x, y)]
    for i in range(steps):
        votes = b.vote(Inputs(state=state(x, y, th, stamp_s=i * dt)))
        if votes is None:
            break
        k = peak(b, check_votes(b, votes))
        x += dt * math.cos(th)
        y += dt * math.sin(th)
        th += dt * k
        path.append((x, y))
    return path


def in_u(x: float, y: float) -> bool:
    """Inside the bundled u_trap's cul-de-sac (arms at y = ±3..3.5, x 7..12, back at 12)."""
    return 7.0 < x < 12.5 and abs(y) < 3.5


def test_planner_leads_around_the_u_trap_where_seeking_gets_caught() -> None:
    sc = load_scenario("u_trap")
    omap = ObstacleMap.from_scenario(sc)
    start = (sc.start.x, sc.start.y, sc.start.theta)
    planner = GlobalPlanner("plan", scenario="u_trap", max_curvature=0.5)
    first = peak(planner, planner.vote(Inputs(state=state(*start))))
    assert abs(first) > 0.1  # it turns away from the straight line into the U right away
    path = rollout(planner, start, 300)
    gx, gy = sc.goal
    assert math.hypot(path[-1][0] - gx, path[-1][1] - gy) <= 0.5
    assert not any(in_u(x, y) for x, y in path)
    assert min(omap.signed_distance(x, y) for x, y in path) > sc.vehicle.radius
    # Control: pure goal seeking drives straight into the cul-de-sac.
    seek = SeekGoal("seek", goal=list(sc.goal), max_curvature=0.5)
    assert any(in_u(x, y) for x, y in rollout(seek, start, 60))


def wall_scenario(gap_north: bool, *, enclosed_goal: bool = False) -> Scenario:
    """A wall across x = 6..6.5 with the only way through at the north (or south) end."""
    wall = [(6.0, -10.0), (6.5, -10.0), (6.5, 2.0), (6.0, 2.0)]
    if not gap_north:
        wall = [(x, -y) for x, y in wall]
    polygons = [PolygonObstacle(points=wall)]
    if enclosed_goal:  # a closed box around the goal
        polygons += [
            PolygonObstacle(points=[(10.0, -2.0), (14.0, -2.0), (14.0, -1.6), (10.0, -1.6)]),
            PolygonObstacle(points=[(10.0, 1.6), (14.0, 1.6), (14.0, 2.0), (10.0, 2.0)]),
            PolygonObstacle(points=[(10.0, -2.0), (10.4, -2.0), (10.4, 2.0), (10.0, 2.0)]),
            PolygonObstacle(points=[(13.6, -2.0), (14.0, -2.0), (14.0, 2.0), (13.6, 2.0)]),
        ]
    return Scenario(
        name="wall",
        bounds=(-3.0, -10.0, 15.0, 10.0),
        start=Pose(x=0.0, y=0.0, theta=0.0),
        goal=(12.0, 0.0),
        polygons=polygons,
    )


@pytest.mark.parametrize("gap_north", [True, False])
def test_planner_steers_toward_the_way_around_a_wall(gap_north: bool) -> None:
    b = GlobalPlanner("plan", scenario=wall_scenario(gap_north), max_curvature=0.5)
    k = peak(b, check_votes(b, b.vote(Inputs(state=state()))))
    assert (k > 0.05) if gap_north else (k < -0.05)
    assert b.plan is not None
    assert b.plans_made == 1
    # The plan passes the wall's open end.
    ys = b.plan.points[np.abs(b.plan.points[:, 0] - 6.25) < 0.5, 1]
    assert (ys.min() > 2.0) if gap_north else (ys.max() < -2.0)


def test_planner_votes_none_when_the_goal_is_enclosed(caplog: pytest.LogCaptureFixture) -> None:
    b = GlobalPlanner("plan", scenario=wall_scenario(True, enclosed_goal=True), replan_s=5.0)
    with caplog.at_level(logging.WARNING):
        assert b.vote(Inputs(state=state(stamp_s=0.0))) is None
        assert b.vote(Inputs(state=state(stamp_s=1.0))) is None  # not retried yet
        assert b.vote(Inputs(state=state(stamp_s=6.0))) is None  # retried, still no path
    assert b.plans_failed == 2
    assert len([r for r in caplog.records if "no path" in r.getMessage()]) == 1


def test_planner_caches_and_replans_when_strayed_or_old() -> None:
    b = GlobalPlanner("plan", scenario=wall_scenario(True), replan_s=5.0, max_curvature=0.5)
    b.vote(Inputs(state=state(stamp_s=0.0)))
    b.vote(Inputs(state=state(0.3, 0.1, 0.2, stamp_s=0.5)))
    assert b.plans_made == 1  # cached
    b.vote(Inputs(state=state(0.3, -3.0, 0.0, stamp_s=1.0)))  # pushed 3 m off the plan
    assert b.plans_made == 2
    b.vote(Inputs(state=state(0.3, -3.0, 0.0, stamp_s=6.5)))  # older than replan_s
    assert b.plans_made == 3
    assert b.vote(Inputs(state=None)) is None


def test_planner_reads_a_scenario_file(tmp_path: Path) -> None:
    path = tmp_path / "wall.toml"
    save_scenario(wall_scenario(False), path)
    b = make_node("behaviors.planner:GlobalPlanner", "plan", {"scenario": str(path)})
    assert isinstance(b, GlobalPlanner)
    assert peak(b, b.vote(Inputs(state=state()))) < 0.0
    assert b.rate_hz == 2.0
    assert b.ttl_s == 4.0


# --- Teleop ------------------------------------------------------------------------------


def teleop_cmd(curvature: float, speed: float, stamp_s: float) -> TeleopCommand:
    return TeleopCommand(
        source="operator", stamp_ns=int(stamp_s * NS), curvature=curvature, speed=speed
    )


def test_teleop_votes_for_the_operator_curvature_while_fresh() -> None:
    b = Teleop("teleop", max_curvature=0.5)
    b._clock = ManualClock(100 * NS)
    assert peak(b, check_votes(b, b.vote(Inputs(teleop=teleop_cmd(0.2, 1.0, 99.8))))) == (
        pytest.approx(0.2)
    )
    assert peak(b, b.vote(Inputs(teleop=teleop_cmd(-3.0, 1.0, 100.0)))) == -0.5  # clipped
    assert b.vote(Inputs(teleop=teleop_cmd(0.2, 1.0, 99.4))) is None  # 0.6 s old: stale
    assert b.vote(Inputs(teleop=None)) is None
    clock = ManualClock(100 * NS)
    b._clock = clock
    fresh = Inputs(teleop=teleop_cmd(0.1, 1.0, 100.0))
    assert b.vote(fresh) is not None
    clock.advance(0.6)
    assert b.vote(fresh) is None


def test_teleop_speed_is_the_operator_speed_while_fresh() -> None:
    b = TeleopSpeed("teleop_speed", max_speed=2.0, timeout_s=0.5)
    b._clock = ManualClock(50 * NS)
    assert b.vote(Inputs(teleop=teleop_cmd(0.0, 0.7, 49.9))) == pytest.approx(0.7)
    assert b.vote(Inputs(teleop=teleop_cmd(0.0, -0.5, 50.0))) == 0.0
    assert b.vote(Inputs(teleop=teleop_cmd(0.0, 5.0, 50.0))) == 2.0
    assert b.vote(Inputs(teleop=teleop_cmd(0.0, 0.7, 49.0))) is None
    assert b.vote(Inputs(teleop=None)) is None


def test_teleop_listens_to_its_operator() -> None:
    b = Teleop("teleop", operator="joy")
    key, type_ = b.inputs()["teleop"]
    assert key == "damn/default/teleop/joy"
    assert type_ is TeleopCommand
    assert "state" in b.inputs()


# --- speed behaviors ---------------------------------------------------------------------


def test_cruise() -> None:
    assert Cruise("cruise", speed=0.8).vote(Inputs()) == 0.8
    assert Cruise("cruise", max_speed=1.5).vote(Inputs()) == 1.5
    with pytest.raises(ValueError, match=r"speed must be >= 0 m/s, got -1\.0"):
        Cruise("cruise", speed=-1.0)


def one_return(distance: float, beam: int = BEAMS // 2) -> RangeScan:
    r = np.full(BEAMS, MAX_RANGE)
    r[beam] = distance
    return scan_of(r)


def test_slow_near_obstacles_is_linear_and_monotone_in_distance() -> None:
    b = SlowNearObstacles("slow", max_speed=2.0)  # stop 0.8 m, slow 4 m
    ds = np.linspace(0.0, 7.9, 80)
    vs = [b.vote(Inputs(scan=one_return(float(d)))) for d in ds]
    assert all(v is not None and 0.0 <= v <= 2.0 for v in vs)
    assert np.all(np.diff(np.asarray(vs, dtype=float)) >= 0.0)
    assert b.vote(Inputs(scan=one_return(0.79))) == 0.0
    assert b.vote(Inputs(scan=one_return(0.5))) == 0.0
    assert b.vote(Inputs(scan=one_return(2.4))) == pytest.approx(1.0)  # halfway
    assert b.vote(Inputs(scan=one_return(4.0))) == 2.0
    assert b.vote(Inputs(scan=scan_of(np.full(BEAMS, MAX_RANGE)))) == 2.0  # nothing seen


def test_slow_near_obstacles_looks_only_in_the_cone() -> None:
    b = SlowNearObstacles("slow", max_speed=2.0, cone=0.6)

    def beam_at(angle: float) -> int:
        return round((angle - ANGLE_MIN) / ANGLE_INC)

    assert b.vote(Inputs(scan=one_return(1.0, beam_at(1.0)))) == 2.0  # 1 rad to the left
    assert b.vote(Inputs(scan=one_return(1.0, beam_at(-0.5)))) == pytest.approx(0.125)
    assert b.vote(Inputs(scan=None)) is None


def test_slow_near_obstacles_corridor_ignores_what_is_beside_the_path() -> None:
    b = SlowNearObstacles("slow", max_speed=2.0, cone=0.6, corridor=0.5)

    def beam_at(angle: float) -> int:
        return round((angle - ANGLE_MIN) / ANGLE_INC)

    # 2 m out at 0.5 rad: lateral offset 0.96 m, outside the corridor -> full speed.
    assert b.vote(Inputs(scan=one_return(2.0, beam_at(0.5)))) == 2.0
    # 2 m dead ahead: inside the corridor -> slowed.
    assert b.vote(Inputs(scan=one_return(2.0, beam_at(0.0)))) == pytest.approx(0.75)


def test_slow_near_obstacles_on_a_curve_slows_for_what_is_on_the_curve() -> None:
    # A post 1.3 m ahead and 1.0 m left: beside a straight path (outside the corridor),
    # on the arc of a hard left turn (curvature 0.5: radius 2 m around (0, 2)).
    scan = scan_circles((1.3, 1.0, 0.15))
    plain = SlowNearObstacles("slow", max_speed=2.0, cone=0.6, corridor=0.5)
    arc = SlowNearObstacles("slow", max_speed=2.0, cone=0.6, corridor=0.5, arc_radius=0.45)
    turning, straight = state(curvature=0.5), state(curvature=0.0)
    assert plain.vote(Inputs(state=turning, scan=scan)) == 2.0  # the corridor misses it
    slowed = arc.vote(Inputs(state=turning, scan=scan))
    assert slowed is not None
    assert slowed < 1.0  # of 2.0
    assert arc.vote(Inputs(state=straight, scan=scan)) == 2.0  # not on a straight path
    assert arc.vote(Inputs(state=None, scan=scan)) == 2.0  # no state: the corridor alone


def test_curvature_limit_formula() -> None:
    b = CurvatureLimit("curv", max_speed=2.0, a_lat_max=0.8)
    assert b.vote(Inputs(state=state(curvature=0.5))) == pytest.approx(math.sqrt(0.8 / 0.5))
    assert b.vote(Inputs(state=state(curvature=-0.5))) == pytest.approx(math.sqrt(1.6))
    assert b.vote(Inputs(state=state(curvature=0.1))) == 2.0  # sqrt(8) > max_speed
    assert b.vote(Inputs(state=state(curvature=0.0))) == 2.0
    assert b.vote(Inputs(state=None)) is None
    ks = np.linspace(0.0, 2.0, 50)
    assert np.all(np.diff([b.limit(float(k)) for k in ks]) <= 0.0)


def test_goal_approach() -> None:
    b = GoalApproach("approach", goal=[10.0, 0.0], max_speed=2.0)  # stop 0.5, slow 4, creep 0.3

    def at(d: float) -> float | None:
        return b.vote(Inputs(state=state(10.0 - d, 0.0)))

    assert at(0.0) == 0.0
    assert at(0.5) == 0.0
    assert at(0.6) == pytest.approx(0.3)  # creep
    assert at(2.25) == pytest.approx(1.0)  # 2 * (2.25 - 0.5) / 3.5
    assert at(4.0) == 2.0
    assert at(9.0) == 2.0
    vs = [at(float(d)) for d in np.linspace(0.0, 9.0, 91)]
    assert np.all(np.diff(np.asarray(vs, dtype=float)) >= 0.0)
    assert b.vote(Inputs(state=None)) is None


# --- construction as the launcher does it ------------------------------------------------

#: JSON params for every behavior class in behaviors/ (several variants where useful).
LAUNCH_PARAMS: dict[str, list[str]] = {
    "behaviors.avoid:AvoidObstacles": [
        "{}",
        '{"vehicle_radius": 0.4, "stop_distance": 0.8, "safe_distance": 4, "bins": 61,'
        ' "max_curvature": 0.5, "rate_hz": 20}',
    ],
    "behaviors.seek_goal:SeekGoal": ['{"goal": [5, 5]}', '{"scenario": "u_trap", "width": 0.1}'],
    "behaviors.follow_road:FollowRoad": [
        '{"road": [[0, 0], [10, 0], [20, 5]], "width": 4, "lookahead": 3}',
        '{"scenario": "default"}',
    ],
    "behaviors.planner:GlobalPlanner": [
        '{"scenario": "u_trap"}',
        '{"scenario": "default", "goal": [3, 0], "resolution": 0.5, "inflate": 0.4,'
        ' "rate_hz": 0.5, "max_curvature": 0.5}',
    ],
    "behaviors.teleop:Teleop": ['{"operator": "joy", "timeout_s": 0.3}'],
    "behaviors.teleop:TeleopSpeed": ['{"operator": "joy"}'],
    "behaviors.speed:Cruise": ['{"speed": 1.0}'],
    "behaviors.speed:SlowNearObstacles": ['{"cone": 0.5, "max_speed": 1.5}'],
    "behaviors.speed:CurvatureLimit": ['{"a_lat_max": 1.0}'],
    "behaviors.speed:GoalApproach": ['{"goal": [1, 2]}', '{"scenario": "u_trap"}'],
}


@pytest.mark.parametrize(
    ("entry", "params"), [(e, p) for e, ps in LAUNCH_PARAMS.items() for p in ps]
)
def test_behaviors_construct_from_json_params(entry: str, params: str) -> None:
    node = make_node(entry, "b1", {**json.loads(params), "ns": "test"})
    assert isinstance(node, TurnBehavior | SpeedBehavior)
    assert node.__doc__
    assert "Params" in node.__doc__
    for key, type_ in node.inputs().values():
        assert key.startswith("damn/test/")
        assert isinstance(type_, type)


@pytest.mark.parametrize(
    "module", ["avoid", "seek_goal", "follow_road", "planner", "teleop", "speed"]
)
def test_every_behavior_class_has_launch_params(module: str) -> None:
    mod = importlib.import_module(f"behaviors.{module}")
    classes = [
        f"{mod.__name__}:{name}"
        for name, obj in inspect.getmembers(mod, inspect.isclass)
        if obj.__module__ == mod.__name__ and issubclass(obj, TurnBehavior | SpeedBehavior)
    ]
    assert classes
    assert set(classes) <= set(LAUNCH_PARAMS)


def test_bad_params_are_reported() -> None:
    with pytest.raises(ValueError, match=r"give goal \[x, y\] \(m\) or a scenario"):
        make_node("behaviors.seek_goal:SeekGoal", "s", {})  # no goal
    with pytest.raises(
        ValueError, match=r"need 0 <= stop_distance < safe_distance \(m\), got 6\.0, 5\.0"
    ):
        make_node("behaviors.avoid:AvoidObstacles", "a", {"stop_distance": 6.0})
    with pytest.raises(ValueError, match="scenario 'u_trap' has no road"):
        make_node("behaviors.follow_road:FollowRoad", "f", {"scenario": "u_trap"})  # no road
    with pytest.raises(
        ValueError,
        match=r"bad parameters for behaviors\.speed:Cruise: .*unexpected keyword argument 'no_such_param'",
    ):
        make_node("behaviors.speed:Cruise", "c", {"no_such_param": 1})


async def test_silent_input_reads_as_none_after_timeout() -> None:
    """A behavior whose sensor stops stops voting (no votes on stale data)."""
    import asyncio

    from behaviors.seek_goal import SeekGoal

    from damn.clock import ManualClock
    from damn.messages import TurnVotes
    from damn.node import serve
    from damn.testing import wait_all_idle
    from damn.transport import MemoryNetwork, MemoryTransport

    net = MemoryNetwork()
    clock = ManualClock(10**18)
    b = SeekGoal("seek", ns="t", goal=[10.0, 0.0], rate_hz=10, input_timeout_s=0.5)
    tb = MemoryTransport(net)
    task = asyncio.create_task(serve(b, tb, clock=clock))
    probe = MemoryTransport(net)
    from damn.bus import Bus

    bus = Bus(probe)
    votes = bus.subscribe("damn/t/votes/turn/seek", TurnVotes)
    st = bus.publisher("damn/t/state/vehicle", VehicleState)
    await wait_all_idle()  # the node is up: subscribed, and waiting on the clock
    assert hasattr(b, "_pub")
    st.publish(state())
    for _ in range(3):  # each step: every delivery and wake-up done before the next
        await wait_all_idle()
        clock.advance(0.1)
        await wait_all_idle()
    assert votes.drain(), "votes while the state is fresh"
    for _ in range(10):  # 1 s without state: past the 0.5 s input timeout
        clock.advance(0.1)
        await wait_all_idle()
    votes.drain()
    for _ in range(5):
        clock.advance(0.1)
        await wait_all_idle()
    assert votes.drain() == []
    task.cancel()
    await asyncio.gather(task, return_exceptions=True)
