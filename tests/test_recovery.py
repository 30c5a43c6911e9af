"""Recovery: backing out of a dead end (behaviors.recovery), and the mission it saves."""

from __future__ import annotations

import math

import numpy as np
import pytest
from behaviors.recovery import BackOut, Reverse, ScanMemory, reverse_ends
from benchmarks.navbench import run_lockstep

from damn import Inputs
from damn.messages import Pose2D, RangeScan, VehicleState, VoteHeader, pack_f32
from damn.sim import CircleObstacle, ObstacleMap, PolygonObstacle

from .conftest import ROOT

BEAMS = 61


def scan_at(omap: ObstacleMap, x: float, y: float, theta: float) -> RangeScan:
    """A 180-degree, 61-beam scan of ``omap`` from the pose (as the simulator takes it)."""
    angles = -math.pi / 2 + math.pi / (BEAMS - 1) * np.arange(BEAMS)
    return RangeScan(
        stamp_ns=0,
        pose=Pose2D(x=x, y=y, theta=theta),
        angle_min=-math.pi / 2,
        angle_increment=math.pi / (BEAMS - 1),
        max_range=8.0,
        ranges=pack_f32(omap.raycast(x, y, angles + theta, 8.0)),
    )


def at(x: float, y: float, theta: float = 0.0, curvature: float = 0.0) -> VehicleState:
    return VehicleState(
        stamp_ns=0, pose=Pose2D(x=x, y=y, theta=theta), speed=0.0, curvature=curvature
    )


def box(x0: float, y0: float, x1: float, y1: float) -> PolygonObstacle:
    return PolygonObstacle(points=[(x0, y0), (x1, y0), (x1, y1), (x0, y1)])


def test_reverse_ends_run_the_forward_circle_backwards() -> None:
    ks = np.array([0.0, 0.5, -0.5])
    ends = reverse_ends(ks, np.full(3, 1.0))
    assert ends[0] == pytest.approx([-1.0, 0.0, 0.0])
    # Backing with the wheels turned left: the rear goes left, the nose swings right.
    assert ends[1, 0] < 0
    assert ends[1, 1] > 0
    assert ends[1, 2] == pytest.approx(-0.5)
    assert ends[2] == pytest.approx(ends[1] * [1, -1, -1])
    # Each end is on the circle of radius 1/|k| around (0, 1/k).
    assert math.hypot(ends[1, 0], ends[1, 1] - 2.0) == pytest.approx(2.0)


def test_memory_keeps_one_point_per_cell_and_the_newest_cells() -> None:
    omap = ObstacleMap([CircleObstacle(x=3.0, y=0.0, radius=0.5)])
    mem = ScanMemory(cell_m=0.1, max_cells=1000)
    mem.add(scan_at(omap, 0.0, 0.0, 0.0))
    n = len(mem)
    mem.add(scan_at(omap, 0.0, 0.0, 0.0))
    assert len(mem) == n > 0  # the same scan again adds nothing
    # Seen from 2 m further on, the points are 2 m nearer in the vehicle frame.
    near = mem.around(Pose2D(x=2.0, y=0.0, theta=0.0), 2.0)
    assert len(near) == n
    assert np.all(near[:, 0] < 1.0)
    small = ScanMemory(cell_m=0.1, max_cells=3)
    small.add(scan_at(omap, 0.0, 0.0, 0.0))
    assert len(small) == 3


def test_back_out_swings_the_nose_toward_the_open_side() -> None:
    # A dead end: a crate right ahead, a wall beyond it on the right; open to the left.
    omap = ObstacleMap(polygons=[box(1.0, -3.0, 1.6, 0.5), box(1.0, -3.0, 6.0, -2.4)])
    b = BackOut("back_out", goal=(8.0, 0.0), bins=51, max_curvature=0.5)
    votes = b.vote(Inputs(state=at(0.0, 0.0), scan=scan_at(omap, 0.0, 0.0, 0.0)))
    assert votes is not None
    assert votes.shape == (51,)
    assert np.all(np.abs(votes) <= 1.0)
    best = float(b.space.values[int(np.argmax(votes))])
    assert best < 0  # back with the wheels right: the nose turns left, past the crate
    mirrored = ObstacleMap(polygons=[box(1.0, -0.5, 1.6, 3.0), box(1.0, 2.4, 6.0, 3.0)])
    b2 = BackOut("back_out", goal=(8.0, 0.0), bins=51, max_curvature=0.5)
    votes2 = b2.vote(Inputs(state=at(0.0, 0.0), scan=scan_at(mirrored, 0.0, 0.0, 0.0)))
    assert votes2 is not None
    assert float(b2.space.values[int(np.argmax(votes2))]) > 0


def test_back_out_votes_against_arcs_blocked_behind() -> None:
    # A wall seen while the vehicle faced west; now it faces east with the wall 0.2 m
    # behind its body: no arc backs 0.3 m (min_back_m), so every one gets -1.
    omap = ObstacleMap(polygons=[box(0.6, -3.0, 0.8, 3.0), box(4.0, -3.0, 4.5, 3.0)])
    b = BackOut("back_out", goal=(8.0, 0.0), bins=51, max_curvature=0.5)
    b.vote(Inputs(state=at(3.5, 0.0, math.pi), scan=scan_at(omap, 3.5, 0.0, math.pi)))
    votes = b.vote(Inputs(state=at(1.5, 0.0), scan=scan_at(omap, 1.5, 0.0, 0.0)))
    assert votes is not None
    assert np.all(votes == -1.0)
    # With 1.5 m behind it, backing is possible again.
    votes = b.vote(Inputs(state=at(2.8, 0.0), scan=scan_at(omap, 2.8, 0.0, 0.0)))
    assert votes is not None
    assert votes.max() == 1.0
    assert b.vote(Inputs(state=None, scan=scan_at(omap, 0, 0, 0))) is None


def test_reverse_asks_to_back_while_free_and_stops_before_an_obstacle() -> None:
    r = Reverse("reverse", speed=0.4, max_speed=1.5, stop_distance=0.3, slow_distance=1.2)
    assert r.space.lo == pytest.approx(-0.4)
    post = ObstacleMap([CircleObstacle(x=0.0, y=0.0, radius=0.2)])
    # Seen while facing west (its east face at x = 0.2); then the vehicle faces east.
    r.vote(Inputs(state=at(3.0, 0.0, math.pi), scan=scan_at(post, 3.0, 0.0, math.pi)))
    free = r.vote(Inputs(state=at(4.0, 0.0), scan=scan_at(post, 4.0, 0.0, 0.0)))
    assert free == pytest.approx(-0.4)
    slow = r.vote(Inputs(state=at(1.4, 0.0), scan=scan_at(post, 1.4, 0.0, 0.0)))  # 0.7 m free
    assert slow is not None
    assert -0.4 < slow < 0.0
    stop = r.vote(Inputs(state=at(0.9, 0.0), scan=scan_at(post, 0.9, 0.0, 0.0)))  # 0.2 m free
    assert stop == 0.0
    with pytest.raises(ValueError, match="beyond min_speed"):
        Reverse("reverse", speed=0.6, min_speed=-0.5)


def test_a_speed_behavior_may_not_reverse_beyond_its_space() -> None:
    r = Reverse("reverse", speed=0.4)
    header = VoteHeader(source="reverse", seq=1, stamp_ns=0, pose=Pose2D(x=0, y=0, theta=0))
    assert r.build(header, -0.4).max_speed == pytest.approx(-0.4)  # type: ignore[attr-defined]
    with pytest.raises(ValueError, match="max speed"):
        r.build(header, -0.5)
    with pytest.raises(ValueError, match="min_speed"):
        Reverse("reverse", speed=0.4, min_speed=0.2)


def test_south_branch_reaches_the_goal_only_through_recovery() -> None:
    """In lockstep (deterministic): the default demo's deployment from just before the
    crate. Without the recovery behaviors the same run stalls in front of it."""
    dep = ROOT / "deployments" / "demo.toml"
    run = run_lockstep(dep, scenario="south_branch", seed=0, strategy="fusion", interpolate=True)
    assert run["reached_goal"], run["reason"]
    assert run["collisions"] == 0, run["reason"]
    assert run["recoveries"] >= 1
    assert "recovery" in run["modes"]
    stuck = run_lockstep(
        dep,
        scenario="south_branch",
        seed=0,
        strategy="fusion",
        interpolate=True,
        disable=("back_out", "reverse"),
    )
    assert not stuck["reached_goal"], stuck["reason"]
    assert stuck["outcome"] == "stalled", stuck["reason"]


def test_a_dead_end_is_left_in_reverse() -> None:
    """A blind pocket narrower than the turning circle, the goal behind: out only by
    backing; without the recovery behaviors the vehicle stays in it."""
    dep, sc = ROOT / "deployments" / "demo.toml", "gen:dead_end:0"
    run = run_lockstep(dep, scenario=sc, seed=0, strategy="fusion", interpolate=True)
    assert run["reached_goal"]
    assert run["collisions"] == 0
    assert run["recoveries"] >= 1
    stuck = run_lockstep(
        dep,
        scenario=sc,
        seed=0,
        strategy="fusion",
        interpolate=True,
        disable=("back_out", "reverse"),
        time_limit_s=25.0,
    )
    assert not stuck["reached_goal"]
    assert stuck["distance_to_goal_m"] > 10.0
