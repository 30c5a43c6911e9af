"""Tests for 2-D command spaces and fusion: damn.spaces.GridSpace/bump2d, damn.fusion *2d."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from numpy.typing import NDArray

import damn
from damn.fusion import (
    FusionResult2D,
    NoValidVotes,
    Peak2D,
    fuse,
    fuse2d,
    interpolate_peak,
    interpolate_peak2d,
    smooth,
    smooth2d,
)
from damn.spaces import (
    CommandSpace,
    GridSpace,
    bump,
    bump2d,
    curvature_space,
    grid_space,
    speed_space,
)

FAST = settings(max_examples=100, deadline=None)

# A small grid symmetric about 0 on both axes (for the mirror properties): 7 curvatures in
# [-0.1, 0.1] 1/m x 5 speeds in [-1, 1] m/s.
NX, NY = 7, 5
SYM = GridSpace(
    curvature_space(n=NX, max_curvature=0.1), speed_space(n=NY, max_speed=1.0, min_speed=-1.0)
)
# A grid whose option values are exact binary fractions (steps 0.5 and 0.25), so votes
# centered on an option are exactly symmetric about it.
EXACT = GridSpace(CommandSpace("curvature", -3.0, 3.0, 13), CommandSpace("speed", 0.0, 2.5, 11))

vote_values = st.floats(-1.0, 1.0, allow_nan=False, width=64)
weight_values = st.floats(0.0, 10.0, allow_nan=False)


def _kernel(sigma: float) -> NDArray[np.float64]:
    """The normalized Gaussian kernel, |x| <= 4 sigma, written out independently."""
    r = math.floor(4.0 * sigma)
    x = np.arange(-r, r + 1, dtype=np.float64)
    k = np.exp(-0.5 * (x / sigma) ** 2)
    return np.asarray(k / k.sum(), dtype=np.float64)


@st.composite
def votes_and_weights(
    draw: st.DrawFn, min_rows: int = 1, max_rows: int = 4
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(N, NX, NY) votes in [-1, 1] and (N,) non-negative weights with one positive."""
    n = draw(st.integers(min_rows, max_rows))
    votes = draw(arrays(np.float64, (n, NX, NY), elements=vote_values))
    weights = draw(arrays(np.float64, (n,), elements=weight_values))
    i = draw(st.integers(0, n - 1))
    weights[i] = draw(st.floats(0.01, 10.0))
    return votes, weights


def _clear_winner(result: FusionResult2D, gap: float = 1e-9) -> bool:
    """True when the smoothed maximum beats every other bin by more than ``gap``."""
    ordered = np.sort(result.smoothed, axis=None)
    return bool(ordered[-1] - ordered[-2] > gap)


# --- GridSpace --------------------------------------------------------------------------


def test_grid_space_shape_values_and_mesh() -> None:
    grid = grid_space(curvature_space(n=5, max_curvature=0.1), speed_space(n=3))
    assert grid.shape == (5, 3)
    assert grid.n == 15
    xs, ys = grid.values
    np.testing.assert_array_equal(xs, grid.x.values)
    np.testing.assert_array_equal(ys, [0.0, 1.0, 2.0])
    mx, my = grid.mesh
    assert mx.shape == my.shape == (5, 3)
    np.testing.assert_array_equal(mx[:, 1], xs)
    np.testing.assert_array_equal(my[2, :], ys)
    assert mx[4, 0] == 0.1
    assert my[4, 0] == 0.0
    # fresh arrays: editing them does not touch the grid
    xs[0] = 9.0
    mx[0, 0] = 9.0
    assert grid.values[0][0] == -0.1
    assert grid.mesh[0][0, 0] == -0.1


def test_grid_space_defaults_to_curvature_by_speed() -> None:
    grid = grid_space()
    assert grid.x == curvature_space()
    assert grid.y == speed_space()
    assert grid.shape == (51, 21)
    assert grid_space(y=speed_space(n=4)).shape == (51, 4)


def test_grid_space_index_and_value_conversions() -> None:
    grid = GridSpace(CommandSpace("curvature", -0.1, 0.1, 5), CommandSpace("speed", 0.0, 2.0, 5))
    assert grid.index_of(0.0, 1.0) == (2.0, 2.0)
    assert grid.index_of(0.025, 0.25) == pytest.approx((2.5, 0.5))
    assert grid.index_of(-5.0, 9.0) == (0.0, 4.0)  # clipped per axis
    assert grid.value_at(1.0, 3.0) == (-0.05, 1.5)
    assert grid.value_at(2.5, 0.5) == pytest.approx((0.025, 0.25))
    assert grid.value_at(-3.0, 99.0) == (-0.1, 2.0)
    assert grid.nearest_index(0.026, 0.24) == (3, 0)
    assert grid.nearest_index(0.025, 0.25) == (3, 1)  # halves round up
    assert grid.contains_value(0.1, 0.0)
    assert not grid.contains_value(0.11, 1.0)
    assert not grid.contains_value(0.0, -0.01)
    assert not grid.contains_value(math.nan, 1.0)
    with pytest.raises(ValueError, match="NaN"):
        grid.index_of(0.0, math.nan)
    with pytest.raises(ValueError, match="NaN"):
        grid.value_at(math.nan, 0.0)


def test_grid_flat_index_is_row_major() -> None:
    grid = GridSpace(curvature_space(n=4), speed_space(n=3))
    votes = np.arange(12, dtype=np.float64).reshape(grid.shape)
    flat = votes.reshape(-1)
    for ix in range(4):
        for iy in range(3):
            assert grid.flat_index(ix, iy) == ix * 3 + iy
            assert flat[grid.flat_index(ix, iy)] == votes[ix, iy]
    for bad in [(4, 0), (0, 3), (-1, 0)]:
        with pytest.raises(ValueError, match="outside the 4x3 grid"):
            grid.flat_index(*bad)


def test_grid_space_validation_and_immutability() -> None:
    with pytest.raises(ValueError, match="axis y must be a CommandSpace"):
        GridSpace(curvature_space(), 21)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="axis x must be a CommandSpace"):
        grid_space((-1.0, 1.0, 5), speed_space())  # type: ignore[arg-type]
    grid = grid_space()
    with pytest.raises(dataclasses.FrozenInstanceError):
        grid.x = speed_space()  # type: ignore[misc]
    assert grid == grid_space()
    assert hash(grid) == hash(grid_space())
    assert grid != grid_space(y=speed_space(n=5))


@FAST
@given(fx=st.floats(0.0, NX - 1), fy=st.floats(0.0, NY - 1))
def test_grid_index_of_inverts_value_at(fx: float, fy: float) -> None:
    vx, vy = SYM.value_at(fx, fy)
    assert SYM.contains_value(vx, vy)
    assert SYM.index_of(vx, vy) == pytest.approx((fx, fy), abs=1e-9)


# --- bump2d ---------------------------------------------------------------------------------


def test_bump2d_shape_range_and_peak() -> None:
    grid = grid_space()
    votes = bump2d(grid, (0.04, 1.2), (0.055, 0.5))
    assert votes.shape == grid.shape
    assert votes.dtype == np.float64
    assert np.all(votes >= -1.0)
    assert np.all(votes <= 1.0)
    ix, iy = np.unravel_index(int(np.argmax(votes)), grid.shape)
    assert (int(ix), int(iy)) == grid.nearest_index(0.04, 1.2) == (33, 12)
    assert votes[ix, iy] == pytest.approx(1.0)
    # one width away along either axis gives the same vote (axis-aligned ellipse)
    e = bump2d(EXACT, (0.0, 1.0), (1.0, 0.5))
    assert e[EXACT.nearest_index(1.0, 1.0)] == pytest.approx(e[EXACT.nearest_index(0.0, 1.5)])
    assert e[EXACT.nearest_index(0.0, 1.0)] == 1.0
    # far from the desired command the votes approach -1
    assert bump2d(grid, (0.125, 2.0), (0.01, 0.1))[0, 0] == -1.0


def test_bump2d_rows_and_columns_match_bump_exactly() -> None:
    grid = grid_space()
    vy = float(grid.y.values[7])
    vx = float(grid.x.values[40])
    votes = bump2d(grid, (0.03, vy), (0.05, 0.4))
    np.testing.assert_array_equal(votes[:, 7], bump(grid.x, 0.03, 0.05))
    votes = bump2d(grid, (vx, 1.33), (0.05, 0.4))
    np.testing.assert_array_equal(votes[40, :], bump(grid.y, 1.33, 0.4))


def test_bump2d_errors() -> None:
    grid = grid_space()
    for width in [(0.0, 1.0), (1.0, -1.0), (math.inf, 1.0), (1.0, math.nan)]:
        with pytest.raises(ValueError, match="width"):
            bump2d(grid, (0.0, 1.0), width)
    with pytest.raises(ValueError, match="desired"):
        bump2d(grid, (math.nan, 1.0), (0.1, 0.1))
    with pytest.raises(ValueError, match="pair"):
        bump2d(grid, (0.0, 1.0, 2.0), (0.1, 0.1))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="pair"):
        bump2d(grid, (0.0, 1.0), 0.1)  # type: ignore[arg-type]


# --- smooth2d -------------------------------------------------------------------------------


def test_smooth2d_zero_sigma_is_a_copy() -> None:
    c = np.arange(12, dtype=np.float64).reshape(3, 4)
    out = smooth2d(c, 0.0)
    np.testing.assert_array_equal(out, c)
    out[0, 0] = 99.0
    assert c[0, 0] == 0.0
    np.testing.assert_array_equal(smooth2d(c, (0.0, 0.0)), c)


def test_smooth2d_impulse_is_outer_product_of_kernels() -> None:
    c = np.zeros((21, 25))
    c[10, 12] = 1.0
    out = smooth2d(c, (1.0, 1.5))
    kx, ky = _kernel(1.0), _kernel(1.5)  # radii 4 and 6 bins
    np.testing.assert_allclose(out[6:15, 6:19], np.outer(kx, ky), rtol=0, atol=1e-15)
    outside = np.ones_like(out, dtype=bool)
    outside[6:15, 6:19] = False
    assert np.all(out[outside] == 0.0)  # truncated at 4 sigma on each axis
    assert out.sum() == pytest.approx(1.0)


def test_smooth2d_is_1d_smooth_along_each_axis() -> None:
    rng = np.random.default_rng(7)
    c = rng.uniform(-1.0, 1.0, size=(9, 6))
    for sx, sy in [(1.0, 1.0), (0.7, 2.5), (0.0, 1.5), (3.0, 0.0), (20.0, 0.4)]:
        expected = c.copy()
        for iy in range(c.shape[1]):
            expected[:, iy] = smooth(expected[:, iy], sx)
        for ix in range(c.shape[0]):
            expected[ix, :] = smooth(expected[ix, :], sy)
        np.testing.assert_allclose(smooth2d(c, (sx, sy)), expected, rtol=0, atol=1e-12)
    # a single number smooths both axes alike
    np.testing.assert_array_equal(smooth2d(c, 1.3), smooth2d(c, (1.3, 1.3)))
    # one-row and one-column arrays are 1-D smoothing
    curve = c[:, 0]
    np.testing.assert_allclose(smooth2d(curve[None, :], 1.2)[0], smooth(curve, 1.2), atol=1e-12)
    np.testing.assert_allclose(smooth2d(curve[:, None], 1.2)[:, 0], smooth(curve, 1.2), atol=1e-12)


def test_smooth2d_edges_replicate_nearest_value() -> None:
    np.testing.assert_allclose(smooth2d(np.full((6, 8), -0.4), 1.5), -0.4, rtol=0, atol=1e-15)
    # a ramp along x stays linear inside, flattens at the ends, and stays constant along y
    ramp = np.repeat(np.arange(20, dtype=np.float64)[:, None], 5, axis=1)
    out = smooth2d(ramp, 1.0)
    np.testing.assert_allclose(out[4:16], ramp[4:16], atol=1e-12)
    assert np.all(out[0] > ramp[0])
    assert np.all(out[-1] < ramp[-1])
    np.testing.assert_array_equal(out, np.repeat(out[:, :1], 5, axis=1))


def test_smooth2d_errors() -> None:
    for bad_sigma in [-1.0, math.nan, math.inf, (1.0, -0.5), (1.0,), (1.0, 1.0, 1.0)]:
        with pytest.raises(ValueError, match="sigma_bins"):
            smooth2d(np.zeros((3, 3)), bad_sigma)  # type: ignore[arg-type]
    for bad_shape in [(5,), (0, 3), (2, 2, 2)]:
        with pytest.raises(ValueError, match="2-D"):
            smooth2d(np.zeros(bad_shape), 1.0)


@FAST
@given(
    c=arrays(np.float64, (NX, NY), elements=vote_values),
    sx=st.floats(0.0, 4.0),
    sy=st.floats(0.0, 4.0),
)
def test_smooth2d_is_bounded_and_exactly_mirror_symmetric(
    c: NDArray[np.float64], sx: float, sy: float
) -> None:
    out = smooth2d(c, (sx, sy))
    assert out.shape == c.shape
    assert np.all(out >= c.min() - 1e-12)
    assert np.all(out <= c.max() + 1e-12)
    np.testing.assert_array_equal(smooth2d(c[::-1, :], (sx, sy))[::-1, :], out)
    np.testing.assert_array_equal(smooth2d(c[:, ::-1], (sx, sy))[:, ::-1], out)


# --- interpolate_peak2d ---------------------------------------------------------------------


def test_interpolate_peak2d_simple_cases() -> None:
    c = np.zeros((5, 7))
    c[2, 3] = 1.0
    assert interpolate_peak2d(c) == Peak2D(index=(2, 3), position=(2.0, 3.0), value=1.0)
    # a tie between two x neighbors puts the peak halfway along x only
    c = np.zeros((4, 3))
    c[1, 1] = c[2, 1] = 1.0
    peak = interpolate_peak2d(c)
    assert peak.index == (1, 1)  # equally near the center (1.5, 1): first in row-major order
    assert peak.position == pytest.approx((1.5, 1.0))
    # edges and corners: no fit along the axis that is at its edge
    c = np.zeros((4, 5))
    c[0, 2], c[1, 2], c[0, 1] = 3.0, 2.0, 1.0
    peak = interpolate_peak2d(c)
    assert peak.index == (0, 2)
    assert peak.position[0] == 0.0
    assert peak.position[1] == pytest.approx(2.0 + 0.5 * (1.0 - 0.0) / (1.0 - 6.0 + 0.0))
    c = np.zeros((3, 3))
    c[2, 2] = 1.0
    assert interpolate_peak2d(c).position == (2.0, 2.0)
    assert interpolate_peak2d([[5.0]]) == Peak2D((0, 0), (0.0, 0.0), 5.0)


def test_interpolate_peak2d_exact_ties_go_to_the_center() -> None:
    # flat: the middle option on both axes (odd sizes), like interpolate_peak
    assert interpolate_peak2d(np.ones((5, 7))) == Peak2D((2, 3), (2.0, 3.0), 1.0)
    # even sizes: of the four central bins (all equally near), the first in row-major order,
    # matching the 1-D rule's lower of the two middle bins
    assert interpolate_peak2d(np.ones((4, 6))).index == (1, 2)
    assert interpolate_peak(np.ones(4)).index == 1
    assert interpolate_peak(np.ones(6)).index == 2
    # Euclidean nearness: (1, 3) is nearer the center (2, 2) than (0, 2) is
    c = np.zeros((5, 5))
    c[0, 2] = c[1, 3] = c[4, 4] = 1.0
    assert interpolate_peak2d(c).index == (1, 3)
    # mirrored, symmetric ties: the first in row-major order
    c = np.zeros((5, 5))
    c[1, 2] = c[3, 2] = 1.0
    assert interpolate_peak2d(c).index == (1, 2)
    c = np.zeros((5, 5))
    c[2, 1] = c[2, 3] = 1.0
    assert interpolate_peak2d(c).index == (2, 1)


def test_interpolate_peak2d_errors() -> None:
    for bad in [np.zeros(3), np.zeros((0, 3)), np.zeros((2, 2, 2))]:
        with pytest.raises(ValueError, match="2-D"):
            interpolate_peak2d(bad)
    with pytest.raises(ValueError, match="finite"):
        interpolate_peak2d([[0.0, math.nan], [1.0, 0.0]])
    with pytest.raises(ValueError, match="finite"):
        interpolate_peak2d([[0.0, math.inf], [1.0, 0.0]])


@FAST
@given(curve=arrays(np.float64, (9,), elements=vote_values))
def test_interpolate_peak2d_of_one_row_is_interpolate_peak(curve: NDArray[np.float64]) -> None:
    one = interpolate_peak(curve)
    row = interpolate_peak2d(curve[None, :])
    col = interpolate_peak2d(curve[:, None])
    assert row.index == (0, one.index)
    assert col.index == (one.index, 0)
    assert row.position[0] == 0.0
    assert col.position[1] == 0.0
    assert row.position[1] == pytest.approx(one.position, abs=1e-12)
    assert col.position[0] == pytest.approx(one.position, abs=1e-12)
    assert row.value == col.value == one.value
    # varying along one axis only: the other axis goes to its middle
    tiled = np.repeat(curve[:, None], 5, axis=1)
    peak = interpolate_peak2d(tiled)
    assert peak.index == (one.index, 2)
    assert peak.position[1] == 2.0


@FAST
@given(
    nx=st.integers(3, 30),
    ny=st.integers(3, 30),
    fx=st.floats(0.0, 1.0),
    fy=st.floats(0.0, 1.0),
    p=st.floats(0.01, 100.0),
    q=st.floats(0.01, 100.0),
    height=st.floats(-10.0, 10.0),
)
def test_interpolate_peak2d_returns_vertex_of_sampled_paraboloid(
    nx: int, ny: int, fx: float, fy: float, p: float, q: float, height: float
) -> None:
    # vertex strictly inside (1, n - 2) on each axis: its nearest sample is an interior bin
    x0 = 1.0 + fx * (nx - 3)
    y0 = 1.0 + fy * (ny - 3)
    x = np.arange(nx, dtype=np.float64)[:, None]
    y = np.arange(ny, dtype=np.float64)[None, :]
    curve = height - p * (x - x0) ** 2 - q * (y - y0) ** 2
    peak = interpolate_peak2d(curve)
    assert peak.position == pytest.approx((x0, y0), abs=1e-9)
    assert peak.value == float(curve.max())


@FAST
@given(curve=arrays(np.float64, (NX, NY), elements=st.sampled_from([-1.0, 0.0, 0.5, 1.0])))
def test_interpolate_peak2d_tie_rule_and_half_bin_bound(curve: NDArray[np.float64]) -> None:
    # few distinct values, so exact ties are common
    peak = interpolate_peak2d(curve)
    ix, iy = peak.index
    assert curve[ix, iy] == curve.max() == peak.value
    ties = np.argwhere(curve == curve.max())
    d2 = (2 * ties[:, 0] - (NX - 1)) ** 2 + (2 * ties[:, 1] - (NY - 1)) ** 2
    nearest = ties[d2 == d2.min()]
    assert (ix, iy) == (int(nearest[0, 0]), int(nearest[0, 1]))  # nearest, then row-major
    assert abs(peak.position[0] - ix) <= 0.5
    assert abs(peak.position[1] - iy) <= 0.5
    assert 0.0 <= peak.position[0] <= NX - 1
    assert 0.0 <= peak.position[1] <= NY - 1


# --- fuse2d ---------------------------------------------------------------------------------


def test_fuse2d_curvature_by_speed_example() -> None:
    grid = grid_space()  # 51 curvatures x 21 speeds
    votes = np.stack(
        (bump2d(grid, (0.04, 1.5), (0.055, 0.6)), bump2d(grid, (0.0, 0.5), (0.055, 0.6)))
    )
    result = fuse2d(grid, votes, [0.8, 0.2])
    assert isinstance(result, FusionResult2D)
    assert result.weighted.shape == result.smoothed.shape == (51, 21)
    ix, iy = result.peak_index
    assert result.score == float(result.smoothed[ix, iy]) == float(result.smoothed.max())
    assert grid.contains_value(*result.command)
    # pulled from behavior 1's (0.04 1/m, 1.5 m/s) toward behavior 2's (0.0, 0.5)
    assert 0.025 < result.command[0] < 0.04
    assert 1.0 < result.command[1] < 1.5
    assert result.command == grid.value_at(*result.peak_position)
    assert not result.weighted.flags.writeable
    assert not result.smoothed.flags.writeable
    # flattened row-major votes give the very same result
    flat = fuse2d(grid, votes.reshape(2, -1), [0.8, 0.2])
    np.testing.assert_array_equal(flat.smoothed, result.smoothed)
    assert flat.command == result.command
    # interpolate=False snaps to the best bin
    snapped = fuse2d(grid, votes, [0.8, 0.2], interpolate=False)
    assert snapped.peak_index == result.peak_index
    assert snapped.peak_position == (float(ix), float(iy))
    assert snapped.command == (float(grid.x.values[ix]), float(grid.y.values[iy]))
    raw = fuse2d(grid, votes, [0.8, 0.2], sigma_bins=0.0)
    np.testing.assert_array_equal(raw.smoothed, raw.weighted)


def test_fuse2d_reproduces_figure3_along_x() -> None:
    # Figure 3's two turn behaviors, indifferent to speed: the x command is the paper's 0.0330
    grid = grid_space()
    turn = np.stack((bump(grid.x, 0.04, 0.055), bump(grid.x, 0.0, 0.055)))
    votes = np.repeat(turn[:, :, None], grid.y.n, axis=2)
    result = fuse2d(grid, votes, [0.8, 0.2])
    one = fuse(grid.x, turn, [0.8, 0.2])
    assert result.peak_index == (one.peak_index, 10) == (32, 10)  # speed: the middle option
    assert result.command[0] == pytest.approx(one.command, abs=1e-12)
    assert round(result.command[0], 4) == 0.0330
    assert result.command[1] == float(grid.y.values[10])


def test_fuse2d_couples_the_axes() -> None:
    # A behavior forbidding sharp turns at high speed makes the fused command slow down
    # rather than straighten out, which two independent 1-D arbiters cannot express.
    grid = grid_space(curvature_space(n=21, max_curvature=0.1), speed_space(n=11))
    mx, my = grid.mesh
    goal = bump2d(grid, (0.08, 2.0), (0.03, 1.5))
    safety = np.where(np.abs(mx) * my > 0.06, -1.0, 1.0)  # lateral-acceleration-like limit
    result = fuse2d(grid, np.stack((goal, safety)), [0.5, 0.5], sigma_bins=0.0)
    vx, vy = result.command
    assert abs(vx) * vy <= 0.06
    # still turning sharply, but well below the 2 m/s wanted
    assert vx >= 0.06
    assert vy < 1.0


def test_fuse2d_errors() -> None:
    with pytest.raises(ValueError, match=r"\(2, 7, 4\).*\(N, 7, 5\) or \(N, 35\)"):
        fuse2d(SYM, np.zeros((2, 7, 4)), [1.0, 1.0])
    with pytest.raises(ValueError, match=r"\(2, 34\)"):
        fuse2d(SYM, np.zeros((2, 34)), [1.0, 1.0])
    with pytest.raises(ValueError, match=r"\(7, 5\)"):
        fuse2d(SYM, np.zeros((7, 5)), [1.0])
    with pytest.raises(ValueError, match="weights"):
        fuse2d(SYM, np.zeros((2, 7, 5)), [1.0])
    with pytest.raises(ValueError, match="finite"):
        fuse2d(SYM, np.full((1, 7, 5), math.nan), [1.0])
    with pytest.raises(ValueError, match="sigma_bins"):
        fuse2d(SYM, np.zeros((1, 7, 5)), [1.0], sigma_bins=(1.0, -1.0))
    with pytest.raises(NoValidVotes):
        fuse2d(SYM, np.zeros((2, 7, 5)), [0.0, 0.0])
    with pytest.raises(NoValidVotes):
        fuse2d(SYM, np.zeros((0, 7, 5)), np.zeros(0))


def test_public_api_exports_the_2d_names() -> None:
    for name in [
        "FusionResult2D",
        "GridSpace",
        "bump2d",
        "fuse2d",
        "grid_space",
        "interpolate_peak2d",
        "smooth2d",
    ]:
        assert name in damn.__all__
    assert damn.fuse2d is fuse2d
    assert damn.GridSpace is GridSpace


@FAST
@given(vw=votes_and_weights(), sx=st.floats(0.0, 3.0), sy=st.floats(0.0, 3.0), interp=st.booleans())
def test_fuse2d_output_within_grid(
    vw: tuple[NDArray[np.float64], NDArray[np.float64]], sx: float, sy: float, interp: bool
) -> None:
    result = fuse2d(SYM, *vw, sigma_bins=(sx, sy), interpolate=interp)
    assert SYM.contains_value(*result.command)
    ix, iy = result.peak_index
    assert 0 <= ix < NX
    assert 0 <= iy < NY
    assert abs(result.peak_position[0] - ix) <= 0.5
    assert abs(result.peak_position[1] - iy) <= 0.5
    assert np.all(np.abs(result.weighted) <= 1.0 + 1e-12)


@FAST
@given(vw=votes_and_weights(), extra=arrays(np.float64, (2, NX, NY), elements=vote_values))
def test_zero_weight_behaviors_change_nothing(
    vw: tuple[NDArray[np.float64], NDArray[np.float64]], extra: NDArray[np.float64]
) -> None:
    votes, weights = vw
    base = fuse2d(SYM, votes, weights)
    more = fuse2d(
        SYM,
        np.concatenate((extra[:1], votes, extra[1:])),
        np.concatenate(([0.0], weights, [0.0])),
    )
    np.testing.assert_array_equal(base.smoothed, more.smoothed)
    assert base.peak_index == more.peak_index
    assert base.command == more.command
    assert base.score == more.score


@FAST
@given(vw=votes_and_weights(), c=st.floats(1e-3, 1e3))
def test_scaling_weights_changes_nothing(
    vw: tuple[NDArray[np.float64], NDArray[np.float64]], c: float
) -> None:
    votes, weights = vw
    base = fuse2d(SYM, votes, weights)
    scaled = fuse2d(SYM, votes, weights * c)
    np.testing.assert_allclose(base.weighted, scaled.weighted, rtol=0, atol=1e-12)
    assume(_clear_winner(base, 1e-6))
    assert scaled.peak_index == base.peak_index
    assert scaled.command == pytest.approx(base.command, abs=1e-9)


@FAST
@given(vw=votes_and_weights(), data=st.data())
def test_permuting_behaviors_changes_nothing(
    vw: tuple[NDArray[np.float64], NDArray[np.float64]], data: st.DataObject
) -> None:
    votes, weights = vw
    perm = np.array(data.draw(st.permutations(range(votes.shape[0]))), dtype=np.intp)
    base = fuse2d(SYM, votes, weights)
    permuted = fuse2d(SYM, votes[perm], weights[perm])
    np.testing.assert_allclose(base.weighted, permuted.weighted, rtol=0, atol=1e-12)
    assume(_clear_winner(base, 1e-6))
    assert permuted.peak_index == base.peak_index
    assert permuted.command == pytest.approx(base.command, abs=1e-9)


@FAST
@given(vw=votes_and_weights(), sx=st.floats(0.0, 3.0), sy=st.floats(0.0, 3.0))
def test_mirrored_votes_give_mirrored_command(
    vw: tuple[NDArray[np.float64], NDArray[np.float64]], sx: float, sy: float
) -> None:
    votes, weights = vw
    sigma = (sx, sy)
    result = fuse2d(SYM, votes, weights, sigma_bins=sigma)
    ix, iy = result.peak_index
    vx, vy = result.command
    flip_x = fuse2d(SYM, votes[:, ::-1, :], weights, sigma_bins=sigma)
    flip_y = fuse2d(SYM, votes[:, :, ::-1], weights, sigma_bins=sigma)
    # the fused arrays are mirrored exactly ...
    np.testing.assert_array_equal(flip_x.smoothed, result.smoothed[::-1, :])
    np.testing.assert_array_equal(flip_y.smoothed, result.smoothed[:, ::-1])
    # ... and, barring exact ties (whose row-major tie-break is not mirror-symmetric),
    # so are the peak and the command
    assume(_clear_winner(result, 0.0))
    assert flip_x.peak_index == (NX - 1 - ix, iy)
    assert flip_y.peak_index == (ix, NY - 1 - iy)
    assert flip_x.command == pytest.approx((-vx, vy), abs=1e-12)
    assert flip_y.command == pytest.approx((vx, -vy), abs=1e-12)


@st.composite
def exact_vertex_case(draw: st.DrawFn) -> tuple[float, float, int, int]:
    """Smoothing sigmas and an option whose smoothing window stays inside the grid (or that
    sits on an edge, where no fit is made), so the fused array is symmetric about it."""
    sx = draw(st.sampled_from([0.0, 0.5, 0.8, 1.0]))
    sy = draw(st.sampled_from([0.0, 0.5, 0.8, 1.0]))
    nx, ny = EXACT.shape
    rx, ry = math.floor(4 * sx), math.floor(4 * sy)
    ix = draw(st.sampled_from([0, nx - 1, *range(1 + rx, nx - 1 - rx)]))
    iy = draw(st.sampled_from([0, ny - 1, *range(1 + ry, ny - 1 - ry)]))
    return sx, sy, ix, iy


@FAST
@given(
    case=exact_vertex_case(),
    wx_bins=st.floats(0.3, 4.0),
    wy_bins=st.floats(0.3, 4.0),
    weight=st.floats(0.01, 10.0),
    noise=arrays(np.float64, EXACT.shape, elements=vote_values),
)
def test_single_bump_at_a_vertex_is_commanded_exactly(
    case: tuple[float, float, int, int],
    wx_bins: float,
    wy_bins: float,
    weight: float,
    noise: NDArray[np.float64],
) -> None:
    sx, sy, ix, iy = case
    desired = EXACT.value_at(ix, iy)
    width = (wx_bins * EXACT.x.step, wy_bins * EXACT.y.step)
    votes = np.stack((bump2d(EXACT, desired, width), noise))  # the noise has weight 0
    result = fuse2d(EXACT, votes, [weight, 0.0], sigma_bins=(sx, sy), interpolate=True)
    assert result.peak_index == (ix, iy)
    assert result.peak_position == (float(ix), float(iy))
    assert result.command == desired == (EXACT.x.values[ix], EXACT.y.values[iy])


@FAST
@given(vw=votes_and_weights(), data=st.data(), sigma=st.floats(0.0, 3.0))
def test_raising_a_vote_never_lowers_that_option(
    vw: tuple[NDArray[np.float64], NDArray[np.float64]], data: st.DataObject, sigma: float
) -> None:
    votes, weights = vw
    row = data.draw(st.integers(0, votes.shape[0] - 1))
    ix = data.draw(st.integers(0, NX - 1))
    iy = data.draw(st.integers(0, NY - 1))
    raised = votes.copy()
    raised[row, ix, iy] = data.draw(st.floats(votes[row, ix, iy], 1.0))
    before = fuse2d(SYM, votes, weights, sigma_bins=sigma)
    after = fuse2d(SYM, raised, weights, sigma_bins=sigma)
    assert after.weighted[ix, iy] >= before.weighted[ix, iy]
    others = np.ones((NX, NY), dtype=bool)
    others[ix, iy] = False
    np.testing.assert_array_equal(after.weighted[others], before.weighted[others])
    # smoothing has a non-negative kernel: no smoothed score goes down either
    assert np.all(after.smoothed >= before.smoothed)
    assert after.score >= before.score


@FAST
@given(
    votes=arrays(np.float64, (3, NX), elements=vote_values),
    weights=arrays(np.float64, (3,), elements=st.floats(0.01, 10.0)),
    sigma=st.floats(0.0, 3.0),
)
def test_votes_indifferent_to_y_fuse_like_1d(
    votes: NDArray[np.float64], weights: NDArray[np.float64], sigma: float
) -> None:
    # CommandSpace needs n >= 2, so a grid cannot have a 1-bin axis; the 1-D reduction is
    # checked instead with votes that are constant along y.
    one = fuse(SYM.x, votes, weights, sigma_bins=sigma)
    result = fuse2d(SYM, np.repeat(votes[:, :, None], NY, axis=2), weights, sigma_bins=sigma)
    np.testing.assert_allclose(result.weighted, np.repeat(one.weighted[:, None], NY, axis=1))
    # middle speed
    assert result.peak_index[1] == (NY - 1) // 2
    assert result.command[1] == 0.0
    smoothed = np.sort(one.smoothed)
    assume(smoothed[-1] - smoothed[-2] > 1e-9)
    assert result.peak_index[0] == one.peak_index
    assert result.command[0] == pytest.approx(one.command, abs=1e-9)
