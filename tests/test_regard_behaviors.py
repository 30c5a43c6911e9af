"""Field-of-regard behaviors (vote() called directly) and the simulated head and coverage."""

from __future__ import annotations

import math

import numpy as np
import pytest
from behaviors.regard import (
    AvoidKnownObstacles,
    LookAlongRoute,
    LookAtGoal,
    LookNextToMapped,
    square,
    strip,
)

from damn import Inputs
from damn.behavior import RegionBehavior
from damn.camera import HeadModel, fill_polygon
from damn.messages import (
    MAX_REGIONS,
    DriveCommand,
    HeadState,
    Pose2D,
    RangeScan,
    VehicleState,
    VoteHeader,
    pack_f32,
    unpack_f32,
)
from damn.sim.head import Coverage, SimHead, sweep_pan, world_footprint

ORIGIN = Pose2D(x=0.0, y=0.0, theta=0.0)


def state(x: float = 0.0, y: float = 0.0, theta: float = 0.0, k: float = 0.0) -> VehicleState:
    return VehicleState(stamp_ns=10**9, pose=Pose2D(x=x, y=y, theta=theta), speed=1.0, curvature=k)


def inside(poly: np.ndarray, x: float, y: float) -> bool:
    return bool(fill_polygon([x], [y], poly)[0, 0])


# --------------------------------------------------------------------------- behaviors


def test_look_at_goal_covers_the_way_to_the_goal_and_the_goal_once_in_range() -> None:
    b = LookAtGoal("look_goal", goal=(30.0, 30.0), far_m=20.0, width_m=4.0)
    (strip_only,) = b.vote(Inputs(state=state())) or []
    poly, value = strip_only
    assert value == 1.0
    assert inside(poly, 10.0, 10.0)
    assert not inside(poly, 10.0, -10.0)
    near = b.vote(Inputs(state=state(25.0, 25.0))) or []
    assert len(near) == 2
    assert inside(near[0][0], 30.0, 30.0)


def test_avoid_known_obstacles_marks_scan_returns_in_the_world() -> None:
    b = AvoidKnownObstacles("avoid_look", cell_m=1.0)
    ranges = np.full(3, 30.0)
    ranges[1] = 5.0  # one return straight ahead of a vehicle at (10, 0) facing +y
    scan = RangeScan(
        stamp_ns=10**9,
        pose=Pose2D(x=10.0, y=0.0, theta=math.pi / 2),
        angle_min=-0.1,
        angle_increment=0.1,
        max_range=30.0,
        ranges=pack_f32(ranges),
    )
    regions = b.vote(Inputs(state=state(10.0, 0.0, math.pi / 2), scan=scan)) or []
    assert len(regions) == 1
    poly, value = regions[0]
    assert value == -1.0
    assert inside(poly, 10.0, 5.0)


def test_look_next_to_mapped_votes_the_unseen_border_ahead() -> None:
    b = LookNextToMapped("frontier", cell_m=2.0, max_bearing_deg=60.0, range_max=15.0)
    head = HeadState(stamp_ns=0, pan=0.0, tilt=math.radians(20.0))
    regions = b.vote(Inputs(state=state(), head_state=head)) or []
    assert regions
    assert b.seen
    for poly, value in regions:
        cx, cy = poly.mean(axis=0)
        assert value == 0.5
        assert (math.floor(cx / 2), math.floor(cy / 2)) not in b.seen  # unseen cells only
        assert abs(math.atan2(cy, cx)) <= math.radians(60.0) + 0.2
        assert math.hypot(cx, cy) <= 15.0 + 2.0
    assert b.vote(Inputs(state=state())) is None  # no head state: no vote


def test_look_along_route_follows_the_commanded_arc() -> None:
    b = LookAlongRoute("route", near_m=5.0, far_m=20.0, width_m=3.0)
    k = 0.1
    drive = DriveCommand(source="drive", seq=1, stamp_ns=0, curvature=k, speed=1.0)
    ((poly, _),) = b.vote(Inputs(state=state(), drive_cmd=drive)) or []
    s = 12.0  # a point 12 m along the arc of radius 10 m
    assert inside(poly, math.sin(k * s) / k, (1 - math.cos(k * s)) / k)
    assert not inside(poly, 12.0, 0.0)  # straight ahead is off the arc
    np.testing.assert_allclose(strip(ORIGIN, 0.0, 5.0, 20.0, 3.0)[:, 1].max(), 1.5)


def test_region_behavior_drops_bad_polygons_and_caps_the_count() -> None:
    b = RegionBehavior("r")
    header = VoteHeader(source="r", seq=1, stamp_ns=0, pose=ORIGIN)
    good = square(0.0, 0.0, 1.0)
    msg = b.build(
        header,
        [(good, 0.5), ([(0, 0), (1, 1)], 1.0), ([(0, 0), (1, math.nan), (0, 1)], 1.0), (good, 3.0)],
    )
    assert len(msg.regions) == 2
    assert b.regions_dropped == 2
    assert b.votes_clipped == 1
    assert msg.regions[1].value == 1.0
    msg.check()
    many = b.build(header, [(good, 0.1)] * (MAX_REGIONS + 10))
    assert len(many.regions) == MAX_REGIONS
    many.check()
    assert unpack_f32(many.regions[0].points).size == 8


# --------------------------------------------------------------------------- the sim head


def test_sim_head_moves_at_its_rates_within_limits() -> None:
    h = SimHead(pan_rate=1.0, tilt_rate=0.5, pan_max=1.2, tilt=0.0)
    h.command(3.0, 0.4)
    h.step(0.1)
    assert (h.pan, h.tilt) == pytest.approx((0.1, 0.05))
    for _ in range(30):
        h.step(0.1)
    assert (h.pan, h.tilt) == pytest.approx((1.2, 0.4))
    h.command(math.nan, 0.0)  # ignored
    assert h.target == pytest.approx((1.2, 0.4))


def test_sweep_is_a_triangle_wave() -> None:
    a = math.radians(60)
    assert sweep_pan(0.0, a, 4.0) == pytest.approx(-a)
    assert sweep_pan(1.0, a, 4.0) == pytest.approx(0.0)
    assert sweep_pan(2.0, a, 4.0) == pytest.approx(a)
    assert sweep_pan(3.0, a, 4.0) == pytest.approx(0.0)


def test_coverage_of_a_straight_drive_by_hand() -> None:
    """A forward camera on a vehicle driving +x at 1 m/s: its footprint spans 1.68 to
    11.34 m ahead, so every route point is seen long before the vehicle is 2 m short
    of it; a camera looking backwards sees none of the route ahead."""
    m = HeadModel(height=2.0, range_max=30.0)
    fwd, back = Coverage((-5, -10, 60, 10)), Coverage((-5, -10, 60, 10))
    traj = np.array([(t * 1.0, 0.0, t) for t in np.arange(0, 40.1, 0.1)])
    for x, _, t in traj:
        fwd.look(world_footprint(m, 0.0, math.radians(30), x, 0.0, 0.0), t)
        back.look(world_footprint(m, math.pi, math.radians(30), x, 0.0, 0.0), t)
    assert fwd.route_seen(traj, lead_m=2.0) == pytest.approx(1.0)
    assert back.route_seen(traj, lead_m=2.0) == pytest.approx(0.0)
    # An obstacle spanning x = 29.5..30.5: first seen when the far edge (11.34 m ahead)
    # reached x = 29.5, its nearest corner (29.5, 0.5) then 11.35 m away. The backward
    # camera sees it only once the vehicle has driven past (here: through) it.
    obstacle = np.array(square(30.0, 0.0, 0.5))
    (d,) = fwd.obstacle_first_seen(traj, [obstacle])
    # Within the coverage grid (a 0.5 m cell counts once its centre is in view) and the
    # 0.1 m step of the drive: up to 0.35 m less.
    assert math.hypot(11.34, 0.5) - 0.45 <= d <= math.hypot(11.34, 0.5)
    (d_back,) = back.obstacle_first_seen(traj, [obstacle])
    assert d_back < 2.5
    # The area the forward camera swept: the footprint's width over the drive, roughly.
    assert 40 * 2 * 1.416 < fwd.area_seen() < 52 * 2 * 6.3
