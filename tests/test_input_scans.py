"""The range converters of :mod:`bridges.inputs.scans`: REP 117 for LaserScan, the mount
offset, MAVLink DISTANCE_SENSOR and OBSTACLE_DISTANCE (FRD -> damn's CCW frame, sectors,
the unknown and no-obstacle codes). Expected values are worked out here from the
definitions (bearing and distance of each obstacle), not with the module's formulas."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
from bridges.inputs.freshness import Freshness
from bridges.inputs.scans import (
    MAV_FRAME_BODY_FRD,
    MAV_FRAME_GLOBAL,
    UINT16_MAX,
    Refused,
    distance_sensors_to_rangescan,
    laserscan_to_rangescan,
    obstacle_distance_to_rangescan,
)

from damn.messages import Pose2D, RangeScan, unpack_f32

pytestmark = pytest.mark.unit

POSE = Pose2D(x=1.0, y=2.0, theta=0.3)


def points(scan: RangeScan) -> list[tuple[float, float]]:
    """The scan's obstacle points (vehicle frame), sorted, rounded to 1 mm."""
    scan.check()
    pts = scan.points()
    return sorted((round(float(x), 3), round(float(y), 3)) for x, y in pts)


def polar(r: float, deg: float) -> tuple[float, float]:
    a = math.radians(deg)
    return (round(r * math.cos(a), 3), round(r * math.sin(a), 3))


# --------------------------------------------------------------------------- LaserScan


def test_laserscan_rep117_codes() -> None:
    # five beams at -90, -45, 0, 45, 90 deg; range_min 0.2, range_max 10
    ranges = [2.0, math.inf, -math.inf, math.nan, 10.0]
    out = laserscan_to_rangescan(-math.pi / 2, math.pi / 4, 0.2, 10.0, ranges, 7, POSE)
    # 2 m at -90 deg; -inf at 0 deg -> at range_min; +inf, NaN and range_max -> no point
    assert points(out.scan) == sorted([polar(2.0, -90), polar(0.2, 0)])
    assert out.dropped == {"nan": 1}
    assert out.scan.max_range == 10.0
    assert out.scan.stamp_ns == 7
    assert out.scan.pose == POSE


def test_laserscan_values_outside_the_range_are_discarded() -> None:
    out = laserscan_to_rangescan(0.0, 0.1, 0.5, 8.0, [0.1, 3.0, 9.0, 4.0], 0, POSE)
    assert points(out.scan) == sorted([polar(3.0, math.degrees(0.1)), polar(4.0, 17.188733)])
    assert out.dropped == {"out_of_range": 2}


def test_laserscan_mostly_invalid_is_refused_not_free() -> None:
    with pytest.raises(Refused) as e:
        laserscan_to_rangescan(0.0, 0.1, 0.1, 5.0, [math.nan] * 10, 0, POSE)
    assert e.value.reason == "invalid"
    with pytest.raises(Refused):
        laserscan_to_rangescan(0.0, 0.1, 0.1, 5.0, [math.nan] * 6 + [1.0] * 4, 0, POSE)
    ok = laserscan_to_rangescan(
        0.0, 0.1, 0.1, 5.0, [math.nan] * 6 + [1.0] * 4, 0, POSE, max_invalid_fraction=0.7
    )
    assert ok.dropped == {"nan": 6}
    assert len(points(ok.scan)) == 4


@pytest.mark.parametrize(
    ("args", "reason"),
    [
        ((0.0, 0.1, 0.1, 5.0, []), "empty"),
        ((0.0, 0.0, 0.1, 5.0, [1.0]), "increment"),
        ((math.nan, 0.1, 0.1, 5.0, [1.0]), "increment"),
        ((0.0, 0.1, 6.0, 5.0, [1.0]), "range"),
        ((0.0, 0.1, 0.1, math.inf, [1.0]), "range"),
    ],
)
def test_laserscan_bad_headers_are_refused(args: tuple, reason: str) -> None:  # type: ignore[type-arg]
    with pytest.raises(Refused) as e:
        laserscan_to_rangescan(*args, 0, POSE)
    assert e.value.reason == reason


def test_laserscan_any_span_and_a_clockwise_scanner() -> None:
    # 1081 beams over 270 deg, one obstacle at +100 deg (index 760 of a CCW scan)
    n, inc = 1081, math.radians(0.25)
    r = np.full(n, math.inf)
    r[760] = 3.0
    ccw = laserscan_to_rangescan(-math.radians(135), inc, 0.1, 30.0, r, 0, POSE).scan
    assert points(ccw) == [polar(3.0, 55.0)]  # -135 + 760 * 0.25
    # the same scanner mounted upside down: beams run clockwise from +135 deg
    cw = laserscan_to_rangescan(math.radians(135), -inc, 0.1, 30.0, r, 0, POSE).scan
    assert points(cw) == [polar(3.0, -55.0)]
    assert cw.angle_increment > 0
    assert -math.pi <= cw.angle_min < math.pi


def test_laserscan_mount_yaw_only_is_exact() -> None:
    out = laserscan_to_rangescan(-0.5, 0.5, 0.1, 10.0, [1.0, 2.0, 3.0], 0, POSE, (0, 0, math.pi))
    assert points(out.scan) == sorted(
        [polar(1.0, 180 - 28.647890), polar(2.0, 180), polar(3.0, 180 + 28.647890)]
    )
    assert len(unpack_f32(out.scan.ranges)) == 3


def test_laserscan_mount_offset_rebins_around_the_vehicle_origin() -> None:
    # scanner 0.5 m ahead, 0.2 m left, turned 90 deg left; 360 beams of 1 deg
    n = 360
    r = np.full(n, math.inf)
    r[180] = 2.0  # its beam at angle_min + 180 deg = 0 deg: along its own +x = vehicle +y
    r[270] = -math.inf  # 90 deg in the scanner = vehicle -x, at range_min 0.3
    mount = (0.5, 0.2, math.pi / 2)
    out = laserscan_to_rangescan(-math.pi, math.radians(1), 0.3, 12.0, r, 0, POSE, mount)
    # true obstacle positions, in the vehicle frame
    want = [(0.5, 0.2 + 2.0), (0.5 - 0.3, 0.2)]
    got = out.scan.points()
    assert len(got) == 2
    for wx, wy in want:
        i = int(np.argmin(np.hypot(got[:, 0] - wx, got[:, 1] - wy)))
        rho = math.hypot(wx, wy)
        # the distance is kept; the bearing is off by at most half a beam (0.5 deg)
        assert math.hypot(*got[i]) == pytest.approx(rho, abs=1e-5)
        err = abs(math.atan2(got[i][1], got[i][0]) - math.atan2(wy, wx))
        assert err <= math.radians(0.5) + 1e-9
    assert out.scan.max_range == pytest.approx(12.0 + math.hypot(0.5, 0.2))
    assert out.scan.angle_increment == pytest.approx(math.radians(1))


# --------------------------------------------------------------------------- DISTANCE_SENSOR


def reading(orientation: int, cur: int, lo: int = 20, hi: int = 700, q: int = 0) -> SimpleNamespace:
    return SimpleNamespace(
        orientation=orientation,
        min_distance=lo,
        max_distance=hi,
        current_distance=cur,
        signal_quality=q,
    )


def test_distance_sensor_orientations_frd_to_ccw() -> None:
    # forward 1 m, right (YAW_90) 2 m, left (YAW_270) 3 m, back 4 m, forward-left (YAW_315) 1.5 m
    rs = [reading(0, 100), reading(2, 200), reading(6, 300), reading(4, 400), reading(7, 150)]
    out = distance_sensors_to_rangescan(rs, 5, POSE)
    assert points(out.scan) == sorted(
        [(1.0, 0.0), (0.0, -2.0), (0.0, 3.0), (-4.0, 0.0), polar(1.5, 45)]
    )
    assert out.scan.max_range == 7.0
    assert out.dropped == {}


def test_distance_sensor_codes_and_drops() -> None:
    rs = [
        reading(0, 700),  # at max: no obstacle
        reading(1, 5),  # below min (20 cm): an obstacle at min
        reading(25, 100),  # PITCH_270, downward: not horizontal
        reading(100, 100),  # custom: not handled
        reading(2, 100, q=1),  # invalid signal
        reading(4, 100, lo=300, hi=300),  # no range
        reading(3, 250),
        reading(3, 120),  # two on one beam: the nearer
    ]
    out = distance_sensors_to_rangescan(rs, 0, POSE)
    assert points(out.scan) == sorted([polar(0.2, -45), polar(1.2, -135)])
    assert out.dropped == {"orientation": 2, "invalid_signal": 1, "range": 1}
    with pytest.raises(Refused) as e:
        distance_sensors_to_rangescan([reading(24, 100)], 0, POSE)
    assert e.value.reason == "invalid"


# --------------------------------------------------------------------------- OBSTACLE_DISTANCE


def sectors(**at: int) -> list[int]:
    d = [UINT16_MAX] * 72
    for k, v in at.items():
        d[int(k[1:])] = v
    return d


def test_obstacle_distance_body_frd_sectors() -> None:
    # 5 deg sectors from -90 deg (left, FRD) clockwise: sector 18 is forward, 36 right
    d = sectors(s18=150, s36=300, s0=250, s10=1001, s20=1000)
    out = obstacle_distance_to_rangescan(
        d,
        increment=5,
        min_distance=20,
        max_distance=1000,
        angle_offset=-90.0,
        frame=MAV_FRAME_BODY_FRD,
        stamp_ns=3,
        pose=POSE,
    )
    # sector i is FRD bearing -90 + 5 i (clockwise) = damn bearing 90 - 5 i (CCW)
    assert points(out.scan) == sorted(
        [(1.5, 0.0), (0.0, -3.0), (0.0, 2.5), polar(10.0, 90 - 100)]
    )  # s10 = max + 1: no obstacle; s20 = max: still a return
    assert out.dropped == {"unknown": 67}
    assert out.scan.max_range == pytest.approx(10.01)


def test_obstacle_distance_increment_f_wins_and_its_sign_is_the_direction() -> None:
    base = dict(increment=5, min_distance=0, max_distance=500, stamp_ns=0, pose=POSE)
    d = sectors(s4=200)
    cw = obstacle_distance_to_rangescan(d, increment_f=2.5, frame=MAV_FRAME_BODY_FRD, **base)  # type: ignore[arg-type]
    assert points(cw.scan) == [polar(2.0, -10.0)]  # 4 x 2.5 deg clockwise = right
    ccw = obstacle_distance_to_rangescan(d, increment_f=-2.5, frame=MAV_FRAME_BODY_FRD, **base)  # type: ignore[arg-type]
    assert points(ccw.scan) == [polar(2.0, 10.0)]
    plain = obstacle_distance_to_rangescan(d, frame=MAV_FRAME_BODY_FRD, **base)  # type: ignore[arg-type]
    assert points(plain.scan) == [polar(2.0, -20.0)]


def test_obstacle_distance_north_aligned_needs_the_heading() -> None:
    d = sectors(s0=300)  # an obstacle due north (the GLOBAL frame's sector 0)
    kw = dict(increment=5, min_distance=0, max_distance=500, stamp_ns=0, pose=POSE)
    with pytest.raises(Refused) as e:
        obstacle_distance_to_rangescan(d, frame=MAV_FRAME_GLOBAL, **kw)  # type: ignore[arg-type]
    assert e.value.reason == "heading"
    # the vehicle heads east (NED yaw +90 deg): north is on its left
    out = obstacle_distance_to_rangescan(
        d,
        frame=MAV_FRAME_GLOBAL,
        yaw_ned=math.pi / 2,
        **kw,  # type: ignore[arg-type]
    )
    assert points(out.scan) == [(0.0, 3.0)]


@pytest.mark.parametrize(
    ("change", "reason"),
    [
        ({"distances": [100] * 71}, "length"),
        ({"increment": 0}, "increment"),
        ({"max_distance": 0}, "range"),
        ({"frame": 8}, "frame"),
        ({"distances": [UINT16_MAX] * 72}, "invalid"),
    ],
)
def test_obstacle_distance_refusals(change: dict, reason: str) -> None:  # type: ignore[type-arg]
    kw = dict(
        distances=[100] * 72,
        increment=5,
        min_distance=0,
        max_distance=500,
        frame=MAV_FRAME_BODY_FRD,
        stamp_ns=0,
        pose=POSE,
    )
    kw.update(change)
    with pytest.raises(Refused) as e:
        obstacle_distance_to_rangescan(**kw)  # type: ignore[arg-type]
    assert e.value.reason == reason


# --------------------------------------------------------------------------- freshness


def test_freshness_refuses_repeats_old_and_future_stamps() -> None:
    s = 1_000_000_000
    f = Freshness(max_age_s=0.5, future_s=0.2, reboot_s=3.0)
    now = 1_700_000_000 * s  # the receiver's clock (UNIX ns)
    assert f.check("a", now - s // 10, now) == ("", now - s // 10)  # UNIX stamp, 0.1 s old
    assert f.check("a", now - s // 10, now) == ("stale", 0)  # the same reading again
    assert f.check("b", now - s, now) == ("old", 0)
    assert f.check("b", now + s, now) == ("future", 0)
    # boot-time stamps: the least-delayed reading sets the offset (5 s of boot = now)
    assert f.check("c", 5 * s, now) == ("", now)
    assert f.check("c", 6 * s, now + s + s // 10) == ("", now + s)  # 0.1 s in transit: kept
    assert f.check("c", 7 * s, now + 3 * s) == ("old", 0)  # 1 s late
    assert f.check("c", 1 * s, now + 20 * s) == (
        "",
        now + 20 * s,
    )  # 5 s back (> reboot_s): a reboot
