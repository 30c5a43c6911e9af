"""Tests for damn.spaces: command spaces, vote shaping and arc collision geometry."""

from __future__ import annotations

import dataclasses
import math
import pickle
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray

from damn.geometry import points_to_world_frame
from damn.spaces import (
    CommandSpace,
    arc_collision_distances,
    bump,
    clearance_votes,
    clip_votes,
    curvature_space,
    points_to_vehicle_frame,
    speed_space,
)

FAST = settings(max_examples=100, deadline=None)


# --- CommandSpace -----------------------------------------------------------------------


def test_curvature_space_defaults() -> None:
    space = curvature_space()
    assert space.kind == "curvature"
    assert space.n == 51
    assert space.lo == -0.125
    assert space.hi == 0.125
    assert space.step == pytest.approx(0.005, abs=1e-15)
    vals = space.values
    assert vals.dtype == np.float64
    assert vals.shape == (51,)
    assert vals[0] == -0.125
    assert vals[-1] == 0.125
    assert vals[25] == pytest.approx(0.0, abs=1e-15)
    assert np.all(np.diff(vals) > 0)


def test_speed_space_defaults() -> None:
    space = speed_space()
    assert space.kind == "speed"
    assert (space.lo, space.hi, space.n) == (0.0, 2.0, 21)
    assert space.step == pytest.approx(0.1)
    np.testing.assert_allclose(space.values, np.linspace(0.0, 2.0, 21))


def test_space_is_frozen_and_values_cannot_leak_edits() -> None:
    space = curvature_space()
    vals = space.values
    vals[0] = 1.0
    assert space.values[0] == -0.125
    with pytest.raises(AttributeError):
        space.n = 3  # type: ignore[misc]
    assert space == curvature_space()
    assert dataclasses.asdict(space) == {"kind": "curvature", "lo": -0.125, "hi": 0.125, "n": 51}
    assert pickle.loads(pickle.dumps(space)) == space
    assert hash(space) == hash(curvature_space())
    assert space != curvature_space(n=41)


@pytest.mark.parametrize(
    ("kind", "lo", "hi", "n", "match"),
    [
        ("steering", -1.0, 1.0, 5, "kind"),
        ("curvature", -1.0, 1.0, 1, "at least 2"),
        ("curvature", -1.0, 1.0, 0, "at least 2"),
        ("curvature", 1.0, 1.0, 5, "smaller"),
        ("curvature", 1.0, -1.0, 5, "smaller"),
        ("speed", 0.0, math.inf, 5, "finite"),
        ("speed", math.nan, 1.0, 5, "finite"),
    ],
)
def test_command_space_validation(kind: str, lo: float, hi: float, n: int, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        CommandSpace(kind, lo, hi, n)


def test_factory_validation() -> None:
    with pytest.raises(ValueError, match=r"max_curvature must be positive and finite, got 0\.0"):
        curvature_space(max_curvature=0.0)
    with pytest.raises(ValueError, match=r"max_curvature must be positive and finite, got -0\.1"):
        curvature_space(max_curvature=-0.1)
    with pytest.raises(ValueError, match=r"lo must be smaller than hi, got lo=1\.0, hi=0\.0"):
        speed_space(max_speed=0.0, min_speed=1.0)
    with pytest.raises(ValueError, match="a command space needs at least 2 options, got n=1"):
        speed_space(n=1)


def test_index_value_round_trip() -> None:
    space = curvature_space()
    assert space.index_of(0.0) == pytest.approx(25.0)
    assert space.index_of(0.04) == pytest.approx(33.0)
    assert space.index_of(0.0375) == pytest.approx(32.5)
    assert space.index_of(10.0) == 50.0
    assert space.index_of(-10.0) == 0.0
    assert space.value_at(32.5) == pytest.approx(0.0375)
    assert space.value_at(33) == space.values[33]
    assert space.value_at(-3.0) == space.lo
    assert space.value_at(99.0) == space.hi
    assert space.nearest_index(0.0374) == 32
    assert space.nearest_index(0.0376) == 33
    assert space.nearest_index(1.0) == 50
    with pytest.raises(ValueError, match="cannot index a NaN command value"):
        space.index_of(math.nan)
    with pytest.raises(ValueError, match="cannot evaluate a NaN option index"):
        space.value_at(math.nan)


def test_contains_value() -> None:
    space = speed_space()
    assert space.contains_value(0.0)
    assert space.contains_value(2.0)
    assert space.contains_value(1.234)
    assert not space.contains_value(-1e-6)
    assert not space.contains_value(2.0001)
    assert not space.contains_value(math.nan)


@FAST
@given(
    n=st.integers(min_value=2, max_value=200),
    lo=st.floats(-10.0, 10.0),
    span=st.floats(0.01, 20.0),
    frac=st.floats(0.0, 1.0),
)
def test_index_of_inverts_value_at(n: int, lo: float, span: float, frac: float) -> None:
    space = CommandSpace("speed", lo, lo + span, n)
    idx = frac * (n - 1)
    value = space.value_at(idx)
    assert space.contains_value(value)
    assert space.index_of(value) == pytest.approx(idx, abs=1e-6)
    assert 0 <= space.nearest_index(value) <= n - 1
    assert abs(space.nearest_index(value) - idx) <= 0.5 + 1e-6


# --- votes -------------------------------------------------------------------------------


def test_bump_shape() -> None:
    space = curvature_space()
    votes = bump(space, 0.04, 0.055)
    assert votes.shape == (51,)
    assert int(np.argmax(votes)) == 33
    assert votes[33] == pytest.approx(1.0)
    assert np.all(votes >= -1.0)
    assert np.all(votes <= 1.0)
    # one width away the vote is 2*exp(-1/2) - 1
    k = space.nearest_index(0.04 - 0.055)
    expected = 2 * math.exp(-((space.values[k] - 0.04) ** 2) / (2 * 0.055**2)) - 1
    assert votes[k] == pytest.approx(expected)
    with pytest.raises(ValueError, match=r"width must be positive and finite, got 0\.0"):
        bump(space, 0.0, 0.0)
    with pytest.raises(ValueError, match="desired must be finite, got nan"):
        bump(space, math.nan, 0.1)


@FAST
@given(desired=st.floats(-1.0, 1.0), width=st.floats(1e-4, 10.0))
def test_bump_range(desired: float, width: float) -> None:
    votes = bump(curvature_space(), desired, width)
    assert np.all(votes >= -1.0)
    assert np.all(votes <= 1.0)


def test_clip_votes() -> None:
    raw = np.array([-5.0, -1.0, 0.3, 1.0, 7.0, np.nan, np.inf, -np.inf])
    out = clip_votes(raw)
    np.testing.assert_array_equal(out, [-1.0, -1.0, 0.3, 1.0, 1.0, -1.0, 1.0, -1.0])
    assert np.isnan(raw[5])  # input untouched
    assert clip_votes([[2.0, 0.5]]).shape == (1, 2)


def test_clearance_votes() -> None:
    d = np.array([0.0, 1.0, 2.0, 3.0, 4.0, 10.0, np.inf, np.nan])
    out = clearance_votes(d, stop_distance=1.0, safe_distance=3.0)
    np.testing.assert_allclose(out, [-1.0, -1.0, 0.0, 1.0, 1.0, 1.0, 1.0, -1.0])
    mid = clearance_votes([1.5], stop_distance=1.0, safe_distance=3.0)
    assert mid[0] == pytest.approx(-0.5)
    with pytest.raises(
        ValueError, match=r"stop_distance \(3\.0 m\) must be smaller than safe_distance \(3\.0 m\)"
    ):
        clearance_votes(d, stop_distance=3.0, safe_distance=3.0)
    with pytest.raises(ValueError, match=r"stop_distance must be >= 0 m, got -1\.0"):
        clearance_votes(d, stop_distance=-1.0, safe_distance=3.0)
    with pytest.raises(
        ValueError, match=r"stop_distance and safe_distance must be finite, got 0\.0, inf"
    ):
        clearance_votes(d, stop_distance=0.0, safe_distance=math.inf)


@FAST
@given(a=st.floats(0.0, 50.0), b=st.floats(0.0, 50.0))
def test_clearance_votes_monotone(a: float, b: float) -> None:
    lo, hi = sorted((a, b))
    out = clearance_votes([lo, hi], stop_distance=2.0, safe_distance=8.0)
    assert -1.0 <= out[0] <= out[1] <= 1.0


# --- geometry ----------------------------------------------------------------------------


def test_obstacle_dead_ahead_blocks_straight_but_not_hard_turns() -> None:
    ks = curvature_space(n=11, max_curvature=0.5).values
    d = arc_collision_distances(ks, [[5.0, 0.0]], vehicle_radius=0.5, max_distance=20.0)
    straight = int(np.argmin(np.abs(ks)))
    # straight ahead the disc touches the point after 5.0 - 0.5 = 4.5 m
    assert d[straight] == pytest.approx(4.5, abs=0.05)
    # hard turns (radius 2 m) never get near (5, 0)
    assert d[0] == 20.0
    assert d[-1] == 20.0
    assert np.all(d <= 20.0)
    assert np.all(d >= 0.0)


def test_positive_curvature_turns_left() -> None:
    # Obstacle ahead and to the LEFT (+y): a left turn (k > 0) is blocked, a right turn is not.
    obstacle = [[3.0, 1.5]]
    k = 0.25  # radius 4 m: the left arc passes right over the obstacle
    d = arc_collision_distances([k, -k], obstacle, vehicle_radius=0.4, max_distance=10.0)
    assert d[0] < 10.0
    assert d[1] == 10.0


def test_arc_matches_circle_geometry() -> None:
    # A point on the left circle of radius 1/k at angle phi is reached after s = phi / k,
    # minus the bit of arc inside the vehicle radius.
    k = 0.2
    radius = 1.0 / k
    phi = 1.0
    point = [[radius * math.sin(phi), radius * (1.0 - math.cos(phi))]]
    r = 0.3
    d = arc_collision_distances([k], point, vehicle_radius=r, max_distance=30.0)
    # chord of length r on the circle subtends angle 2*asin(r / (2 R))
    expected = (phi - 2.0 * math.asin(r / (2.0 * radius))) * radius
    assert d[0] == pytest.approx(expected, abs=0.02)


def test_arc_collision_edge_cases() -> None:
    ks = [-0.1, 0.0, 0.1]
    assert arc_collision_distances(
        ks, np.zeros((0, 2)), vehicle_radius=0.5, max_distance=7.0
    ).tolist() == [7.0, 7.0, 7.0]
    # an obstacle inside the vehicle disc blocks every option immediately
    d0 = arc_collision_distances(ks, [[0.1, 0.0]], vehicle_radius=0.5, max_distance=7.0)
    np.testing.assert_array_equal(d0, [0.0, 0.0, 0.0])
    # an obstacle behind the vehicle does not block forward motion
    behind = arc_collision_distances(ks, [[-3.0, 0.0]], vehicle_radius=0.5, max_distance=7.0)
    np.testing.assert_array_equal(behind, [7.0, 7.0, 7.0])
    assert arc_collision_distances(0.0, [[3.0, 0.0]], vehicle_radius=1.0, max_distance=9.0)[
        0
    ] == pytest.approx(2.0, abs=0.05)
    with pytest.raises(ValueError, match=r"obstacles_xy must have shape \(N, 2\), got \(1, 3\)"):
        arc_collision_distances(ks, [[1.0, 2.0, 3.0]], vehicle_radius=0.5, max_distance=7.0)
    with pytest.raises(ValueError, match=r"vehicle_radius must be positive and finite, got 0\.0"):
        arc_collision_distances(ks, [[1.0, 2.0]], vehicle_radius=0.0, max_distance=7.0)
    with pytest.raises(ValueError, match=r"max_distance must be positive and finite, got -1\.0"):
        arc_collision_distances(ks, [[1.0, 2.0]], vehicle_radius=0.5, max_distance=-1.0)
    with pytest.raises(ValueError, match="step must be positive and finite, got 0"):
        arc_collision_distances(ks, [[1.0, 2.0]], vehicle_radius=0.5, max_distance=5, step=0)
    with pytest.raises(ValueError, match="curvatures must be finite"):
        arc_collision_distances([np.nan], [[1.0, 2.0]], vehicle_radius=0.5, max_distance=5)


@FAST
@given(
    k=st.floats(-0.5, 0.5),
    ox=st.floats(-10.0, 10.0),
    oy=st.floats(-10.0, 10.0),
)
def test_arc_collision_mirror_symmetry(k: float, ox: float, oy: float) -> None:
    # Mirroring the world across the x axis mirrors left and right turns.
    kw = {"vehicle_radius": 0.5, "max_distance": 12.0}
    d = arc_collision_distances([k], [[ox, oy]], **kw)
    dm = arc_collision_distances([-k], [[ox, -oy]], **kw)
    assert d[0] == pytest.approx(dm[0], abs=1e-9)
    assert 0.0 <= d[0] <= 12.0


@FAST
@given(
    k=st.floats(-0.5, 0.5),
    pts=st.lists(st.tuples(st.floats(-10, 10), st.floats(-10, 10)), min_size=1, max_size=6),
)
def test_arc_collision_is_min_over_obstacles(k: float, pts: list[tuple[float, float]]) -> None:
    kw = {"vehicle_radius": 0.5, "max_distance": 12.0}
    together = arc_collision_distances([k], pts, **kw)[0]
    separately = min(arc_collision_distances([k], [p], **kw)[0] for p in pts)
    assert together == pytest.approx(separately, abs=1e-12)


def test_points_to_vehicle_frame() -> None:
    # Vehicle at (1, 2) facing +y (theta = pi/2): a point at (1, 5) is 3 m dead ahead,
    # a point at (0, 2) is 1 m to its left.
    out = points_to_vehicle_frame([[1.0, 5.0], [0.0, 2.0]], 1.0, 2.0, math.pi / 2)
    np.testing.assert_allclose(out, [[3.0, 0.0], [0.0, 1.0]], atol=1e-12)
    with pytest.raises(ValueError, match=r"points_xy must have shape \(N, 2\), got \(2,\)"):
        points_to_vehicle_frame([1.0, 2.0], 0.0, 0.0, 0.0)
    # And back: 3 m ahead and 1 m left of that vehicle, in the world.
    back = points_to_world_frame([[3.0, 0.0], [0.0, 1.0]], 1.0, 2.0, math.pi / 2)
    np.testing.assert_allclose(back, [[1.0, 5.0], [0.0, 2.0]], atol=1e-12)
    with pytest.raises(ValueError, match=r"points_xy must have shape \(N, 2\), got \(2,\)"):
        points_to_world_frame([1.0, 2.0], 0.0, 0.0, 0.0)


@FAST
@given(
    x=st.floats(-50, 50),
    y=st.floats(-50, 50),
    theta=st.floats(-7.0, 7.0),
    px=st.floats(-50, 50),
    py=st.floats(-50, 50),
)
def test_points_to_vehicle_frame_inverts_pose(
    x: float, y: float, theta: float, px: float, py: float
) -> None:
    local = points_to_vehicle_frame([[px, py]], x, y, theta)[0]
    back_x = x + math.cos(theta) * local[0] - math.sin(theta) * local[1]
    back_y = y + math.sin(theta) * local[0] + math.cos(theta) * local[1]
    assert back_x == pytest.approx(px, abs=1e-9)
    assert back_y == pytest.approx(py, abs=1e-9)
    assert math.hypot(*local) == pytest.approx(math.hypot(px - x, py - y), abs=1e-9)
    back = points_to_world_frame([local], x, y, theta)[0]  # the inverse, as a function
    assert back == pytest.approx([back_x, back_y], abs=1e-9)


def _reference_clearance(k: float, s: NDArray[np.float64], obstacle: tuple[float, float]) -> Any:
    """Distance from the arc position after arc length s to the obstacle (plain formulas)."""
    if abs(k) < 1e-12:
        x, y = s, np.zeros_like(s)
    else:
        x, y = np.sin(k * s) / k, (1.0 - np.cos(k * s)) / k
    return np.hypot(x - obstacle[0], y - obstacle[1])


@FAST
@given(
    k=st.floats(-0.5, 0.5),
    ox=st.floats(-8.0, 8.0),
    oy=st.floats(-8.0, 8.0),
    radius=st.floats(0.2, 1.0),
)
def test_arc_collision_distance_matches_reference(
    k: float, ox: float, oy: float, radius: float
) -> None:
    max_distance = 10.0
    d = arc_collision_distances([k], [[ox, oy]], vehicle_radius=radius, max_distance=max_distance)
    dist = float(d[0])
    # Sampling every radius/2 guarantees detection of anything closer than
    # sqrt(1 - 1/16) * radius; shallower grazes may be missed (documented).
    graze = radius * math.sqrt(1.0 - 1.0 / 16.0) - 1e-9
    # the path is free (up to the documented grazing depth) all the way up to dist ...
    if dist > 0.0:
        before = np.linspace(0.0, dist, 4001)
        assert np.all(_reference_clearance(k, before, (ox, oy)) > graze)
    if 0.0 < dist < max_distance:
        # ... and dist is the contact: the clearance there is the radius (from the free side)
        at = float(_reference_clearance(k, np.array([dist]), (ox, oy))[0])
        assert radius - 1e-9 <= at <= radius + 1e-6
    elif dist == 0.0:
        assert math.hypot(ox, oy) <= radius + 1e-9
