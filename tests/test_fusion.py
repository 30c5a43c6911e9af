"""Tests for damn.fusion: weighted sum, smoothing, peak interpolation and baselines."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from numpy.typing import NDArray

from damn.fusion import (
    Fuser,
    FusionResult,
    NoValidVotes,
    Peak,
    fuse,
    interpolate_peak,
    min_of_max,
    preferred_commands,
    priority_select,
    smooth,
    weighted_average_command,
    weighted_sum,
)
from damn.spaces import CommandSpace, bump, curvature_space, speed_space

FAST = settings(max_examples=100, deadline=None)

K = 15  # options in the small spaces used by the property tests
SPACE = curvature_space(n=K, max_curvature=0.1)

vote_values = st.floats(-1.0, 1.0, allow_nan=False, width=64)
weight_values = st.floats(0.0, 10.0, allow_nan=False)


@st.composite
def votes_and_weights(
    draw: st.DrawFn, min_rows: int = 1, max_rows: int = 5
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(N, K) votes in [-1, 1] and (N,) non-negative weights with at least one positive."""
    n = draw(st.integers(min_rows, max_rows))
    votes = draw(arrays(np.float64, (n, K), elements=vote_values))
    weights = draw(arrays(np.float64, (n,), elements=weight_values))
    i = draw(st.integers(0, n - 1))
    weights[i] = draw(st.floats(0.01, 10.0))
    return votes, weights


# --- weighted_sum -------------------------------------------------------------------------


def test_weighted_sum_basic() -> None:
    votes = [[1.0, 0.0, -1.0], [-1.0, 1.0, 1.0]]
    out = weighted_sum(votes, [3.0, 1.0])
    np.testing.assert_allclose(out, [0.5, 0.25, -0.5])
    # renormalized over the rows given: a single behavior passes through unchanged
    np.testing.assert_allclose(weighted_sum([[0.2, -0.4]], [0.3]), [0.2, -0.4])


def test_weighted_sum_errors() -> None:
    votes = np.zeros((2, 4))
    with pytest.raises(ValueError, match=r"\(3,\).*\(2, 4\)"):
        weighted_sum(votes, [1.0, 1.0, 1.0])
    with pytest.raises(ValueError, match="2-D"):
        weighted_sum(np.zeros(4), [1.0])
    with pytest.raises(ValueError, match=">= 0"):
        weighted_sum(votes, [1.0, -0.5])
    with pytest.raises(ValueError, match="finite"):
        weighted_sum(votes, [1.0, math.inf])
    with pytest.raises(ValueError, match="finite"):
        weighted_sum(votes, [1.0, math.nan])
    with pytest.raises(ValueError, match="finite"):
        weighted_sum([[0.0, math.nan]], [1.0])
    with pytest.raises(NoValidVotes):
        weighted_sum(votes, [0.0, 0.0])
    with pytest.raises(NoValidVotes):
        weighted_sum(np.zeros((0, 4)), np.zeros(0))
    # NoValidVotes is a ValueError, so generic handlers catch it too
    assert issubclass(NoValidVotes, ValueError)


def test_weighted_sum_ignores_nan_votes_of_zero_weight_rows() -> None:
    out = weighted_sum([[0.5, 0.5], [math.nan, math.nan]], [1.0, 0.0])
    np.testing.assert_array_equal(out, [0.5, 0.5])


def test_weighted_sum_huge_weights_do_not_overflow() -> None:
    out = weighted_sum([[1.0, 0.0], [0.0, 1.0]], [1e308, 1e308])
    np.testing.assert_allclose(out, [0.5, 0.5])


@FAST
@given(vw=votes_and_weights(), extra=arrays(np.float64, (2, K), elements=vote_values))
def test_zero_weight_behaviors_change_nothing(
    vw: tuple[NDArray[np.float64], NDArray[np.float64]], extra: NDArray[np.float64]
) -> None:
    votes, weights = vw
    base = weighted_sum(votes, weights)
    more = weighted_sum(np.vstack((votes, extra)), np.concatenate((weights, [0.0, 0.0])))
    np.testing.assert_array_equal(base, more)
    assert (
        fuse(SPACE, votes, weights).command
        == fuse(SPACE, np.vstack((extra[:1], votes)), np.concatenate(([0.0], weights))).command
    )


@FAST
@given(vw=votes_and_weights(), c=st.floats(1e-3, 1e3))
def test_scaling_weights_changes_nothing(
    vw: tuple[NDArray[np.float64], NDArray[np.float64]], c: float
) -> None:
    votes, weights = vw
    np.testing.assert_allclose(
        weighted_sum(votes, weights), weighted_sum(votes, weights * c), rtol=0, atol=1e-12
    )


@FAST
@given(vw=votes_and_weights(), data=st.data())
def test_permuting_behaviors_changes_nothing(
    vw: tuple[NDArray[np.float64], NDArray[np.float64]], data: st.DataObject
) -> None:
    votes, weights = vw
    perm = np.array(data.draw(st.permutations(range(votes.shape[0]))), dtype=np.intp)
    np.testing.assert_allclose(
        weighted_sum(votes, weights), weighted_sum(votes[perm], weights[perm]), rtol=0, atol=1e-12
    )


@FAST
@given(vw=votes_and_weights(), data=st.data())
def test_raising_a_vote_never_lowers_that_option(
    vw: tuple[NDArray[np.float64], NDArray[np.float64]], data: st.DataObject
) -> None:
    votes, weights = vw
    row = data.draw(st.integers(0, votes.shape[0] - 1))
    col = data.draw(st.integers(0, K - 1))
    new = data.draw(st.floats(votes[row, col], 1.0))
    raised = votes.copy()
    raised[row, col] = new
    before = weighted_sum(votes, weights)
    after = weighted_sum(raised, weights)
    assert after[col] >= before[col]
    # and no other option moves
    others = np.arange(K) != col
    np.testing.assert_array_equal(after[others], before[others])


@FAST
@given(vw=votes_and_weights())
def test_weighted_sum_stays_in_vote_range(
    vw: tuple[NDArray[np.float64], NDArray[np.float64]],
) -> None:
    out = weighted_sum(*vw)
    assert out.shape == (K,)
    assert np.all(out >= -1.0 - 1e-12)
    assert np.all(out <= 1.0 + 1e-12)


# --- smooth ---------------------------------------------------------------------------------


def test_smooth_zero_sigma_is_a_copy() -> None:
    curve = np.array([0.1, 0.9, -0.3])
    out = smooth(curve, 0.0)
    np.testing.assert_array_equal(out, curve)
    out[0] = 5.0
    assert curve[0] == 0.1


def test_smooth_impulse_gives_normalized_truncated_gaussian() -> None:
    curve = np.zeros(21)
    curve[10] = 1.0
    out = smooth(curve, 1.0)
    x = np.arange(-4, 5)
    kernel = np.exp(-0.5 * x**2)
    kernel /= kernel.sum()
    np.testing.assert_allclose(out[6:15], kernel, atol=1e-15)
    # truncated at 4 sigma: nothing beyond 4 bins from the impulse
    assert np.all(out[:6] == 0.0)
    assert np.all(out[15:] == 0.0)
    assert out.sum() == pytest.approx(1.0)


def test_smooth_edges_replicate_nearest_value() -> None:
    # a constant curve is unchanged, including at the ends (no shrinkage toward 0)
    np.testing.assert_allclose(smooth(np.full(9, 0.7), 1.5), np.full(9, 0.7), atol=1e-15)
    # a ramp stays linear in the interior and flattens at the ends (edge replication)
    ramp = np.arange(20, dtype=np.float64)
    out = smooth(ramp, 1.0)
    np.testing.assert_allclose(out[4:16], ramp[4:16], atol=1e-12)
    assert out[0] > ramp[0]
    assert out[-1] < ramp[-1]
    # explicit check of the first output against a hand-made edge-padded convolution
    x = np.arange(-4, 5)
    kernel = np.exp(-0.5 * x**2)
    kernel /= kernel.sum()
    padded = np.concatenate((np.zeros(4), ramp[:5]))
    assert out[0] == pytest.approx(float(kernel @ padded))


def test_smooth_errors() -> None:
    with pytest.raises(ValueError, match=r"sigma_bins must be finite and >= 0, got -1\.0"):
        smooth(np.zeros(5), -1.0)
    with pytest.raises(ValueError, match="sigma_bins must be finite and >= 0, got nan"):
        smooth(np.zeros(5), math.nan)
    with pytest.raises(
        ValueError, match=r"curve must be a non-empty 1-D array, got shape \(2, 2\)"
    ):
        smooth(np.zeros((2, 2)), 1.0)
    with pytest.raises(ValueError, match=r"curve must be a non-empty 1-D array, got shape \(0,\)"):
        smooth(np.zeros(0), 1.0)


@FAST
@given(
    curve=arrays(np.float64, (K,), elements=vote_values),
    sigma=st.floats(0.0, 5.0),
)
def test_smooth_is_bounded_and_mirror_symmetric(curve: NDArray[np.float64], sigma: float) -> None:
    out = smooth(curve, sigma)
    assert out.shape == curve.shape
    assert np.all(out >= curve.min() - 1e-12)
    assert np.all(out <= curve.max() + 1e-12)
    np.testing.assert_allclose(smooth(curve[::-1], sigma)[::-1], out, atol=1e-12)


# --- interpolate_peak -------------------------------------------------------------------------


def test_interpolate_peak_simple_cases() -> None:
    assert interpolate_peak([0.0, 1.0, 0.0]) == Peak(index=1, position=1.0, value=1.0)
    # exact ties go to the maximum nearest the middle: a flat top means its center
    assert interpolate_peak([0.0, 1.0, 1.0, 1.0, 0.0]) == Peak(2, 2.0, 1.0)
    assert interpolate_peak([1.0, 1.0, 1.0]) == Peak(1, 1.0, 1.0)
    assert interpolate_peak([1.0, 1.0, 1.0, 1.0, 1.0, 0.0]) == Peak(2, 2.0, 1.0)
    # edges: no fit
    assert interpolate_peak([3.0, 2.0, 0.0]).position == 0.0
    assert interpolate_peak([0.0, 2.0, 3.0]).position == 2.0
    assert interpolate_peak([5.0]) == Peak(0, 0.0, 5.0)
    # a tie between two neighbors puts the peak halfway
    assert interpolate_peak([0.0, 1.0, 1.0, 0.0]).position == pytest.approx(1.5)
    with pytest.raises(ValueError, match=r"curve must be a non-empty 1-D array, got shape \(0,\)"):
        interpolate_peak([])
    with pytest.raises(ValueError, match="curve must be finite"):
        interpolate_peak([0.0, math.nan, 1.0])


@FAST
@given(
    n=st.integers(3, 60),
    frac=st.floats(0.0, 1.0),
    curvature=st.floats(0.01, 100.0),
    height=st.floats(-10.0, 10.0),
)
def test_interpolate_peak_returns_vertex_of_sampled_parabola(
    n: int, frac: float, curvature: float, height: float
) -> None:
    # vertex strictly inside (1, n - 2): its nearest sample is an interior bin
    vertex = 1.0 + frac * (n - 3)
    x = np.arange(n, dtype=np.float64)
    curve = height - curvature * (x - vertex) ** 2
    peak = interpolate_peak(curve)
    assert peak.position == pytest.approx(vertex, abs=1e-9)
    assert abs(peak.position - peak.index) <= 0.5
    assert peak.value == float(curve.max())


@FAST
@given(curve=arrays(np.float64, (K,), elements=vote_values))
def test_interpolate_peak_stays_within_half_a_bin(curve: NDArray[np.float64]) -> None:
    peak = interpolate_peak(curve)
    assert curve[peak.index] == curve.max()
    ties = np.flatnonzero(curve == curve.max())
    assert abs(peak.index - (K - 1) / 2) == np.abs(ties - (K - 1) / 2).min()  # nearest the middle
    assert abs(peak.position - peak.index) <= 0.5
    assert 0.0 <= peak.position <= K - 1


# --- fuse --------------------------------------------------------------------------------------


def test_fuse_example_and_interpolate_flag() -> None:
    space = curvature_space()
    votes = np.stack((bump(space, 0.04, 0.055), bump(space, 0.0, 0.055)))
    result = fuse(space, votes, [0.8, 0.2])
    assert isinstance(result, FusionResult)
    assert result.weighted.shape == (51,)
    assert result.smoothed.shape == (51,)
    assert result.peak_index == 32
    assert result.command == pytest.approx(0.0330, abs=5e-5)
    assert result.score == pytest.approx(float(result.smoothed[32]))
    assert not result.weighted.flags.writeable
    snapped = fuse(space, votes, [0.8, 0.2], interpolate=False)
    assert snapped.command == float(space.values[snapped.peak_index])
    assert snapped.peak_position == float(snapped.peak_index)
    raw = fuse(space, votes, [0.8, 0.2], sigma_bins=0.0, interpolate=False)
    np.testing.assert_array_equal(raw.smoothed, raw.weighted)
    assert raw.command == pytest.approx(0.035)


def test_fuse_shape_errors() -> None:
    with pytest.raises(ValueError, match=r"\(2, 14\)"):
        fuse(SPACE, np.zeros((2, K - 1)), [1.0, 1.0])
    with pytest.raises(NoValidVotes):
        fuse(SPACE, np.zeros((2, K)), [0.0, 0.0])


@FAST
@given(vw=votes_and_weights(), sigma=st.floats(0.0, 3.0), interp=st.booleans())
def test_fuse_output_within_space(
    vw: tuple[NDArray[np.float64], NDArray[np.float64]], sigma: float, interp: bool
) -> None:
    result = fuse(SPACE, *vw, sigma_bins=sigma, interpolate=interp)
    assert SPACE.contains_value(result.command)
    assert 0 <= result.peak_index < K
    assert abs(result.peak_position - result.peak_index) <= 0.5


@FAST
@given(vw=votes_and_weights(), sigma=st.floats(0.0, 3.0))
def test_mirrored_votes_give_mirrored_command(
    vw: tuple[NDArray[np.float64], NDArray[np.float64]], sigma: float
) -> None:
    votes, weights = vw
    result = fuse(SPACE, votes, weights, sigma_bins=sigma)
    # argmax takes the first maximum on ties, which is not mirror-symmetric: require a
    # clear winner so that the mirrored problem has the mirrored peak bin.
    ordered = np.sort(result.smoothed)
    assume(ordered[-1] - ordered[-2] > 1e-9)
    mirrored = fuse(SPACE, votes[:, ::-1], weights, sigma_bins=sigma)
    assert mirrored.peak_index == K - 1 - result.peak_index
    assert mirrored.command == pytest.approx(-result.command, abs=1e-9)


def test_fuse_speed_space() -> None:
    space = speed_space()
    votes = np.stack((bump(space, 1.2, 0.3), bump(space, 0.6, 0.3)))
    result = fuse(space, votes, [1.0, 1.0])
    assert result.command == pytest.approx(0.9, abs=0.05)


# --- baselines --------------------------------------------------------------------------------


def test_min_of_max() -> None:
    assert min_of_max([]) is None
    assert min_of_max([2.0, 0.7, 1.5]) == 0.7
    assert min_of_max([math.inf, 1.2]) == 1.2
    with pytest.raises(ValueError, match="maximum speeds must not be NaN"):
        min_of_max([1.0, math.nan])


def test_preferred_commands() -> None:
    space = CommandSpace("curvature", -0.1, 0.1, 5)
    votes = [[0.0, 1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0, 0.9], [0.5, 0.5, 0, 0, 0]]
    # Ties go to the option nearest the middle: -0.05 beats -0.1 in the third row.
    np.testing.assert_allclose(preferred_commands(space, votes), [-0.05, 0.1, -0.05])
    flat = [[1.0, 1.0, 1.0, 1.0, 1.0], [1.0, 1.0, 0.0, 1.0, 1.0]]
    np.testing.assert_allclose(preferred_commands(space, flat), [0.0, -0.05])
    assert preferred_commands(space, np.zeros((0, 5))).shape == (0,)
    with pytest.raises(ValueError, match=r"votes shape \(2, 4\) does not match the command space"):
        preferred_commands(space, np.zeros((2, 4)))


def test_weighted_average_command_can_satisfy_nobody() -> None:
    # Two behaviors want to swerve around an obstacle dead ahead, one left, one right: the
    # average goes straight into it, while DAMN fusion picks one of the wanted turns.
    space = curvature_space(n=21, max_curvature=0.1)
    left = bump(space, 0.08, 0.02)
    right = bump(space, -0.08, 0.02)
    left[space.nearest_index(0.0)] = right[space.nearest_index(0.0)] = -1.0
    votes = np.stack((left, right))
    avg = weighted_average_command(preferred_commands(space, votes), [0.55, 0.45])
    assert avg == pytest.approx(0.55 * 0.08 - 0.45 * 0.08)
    assert abs(avg) < 0.01
    fused = fuse(space, votes, [0.55, 0.45])
    assert fused.command == pytest.approx(0.08, abs=0.01)


def test_weighted_average_command_errors() -> None:
    assert weighted_average_command([1.0, 3.0], [1.0, 0.0]) == 1.0
    assert weighted_average_command([1.0, 3.0], [1.0, 1.0]) == pytest.approx(2.0)
    with pytest.raises(NoValidVotes):
        weighted_average_command([1.0, 3.0], [0.0, 0.0])
    with pytest.raises(NoValidVotes):
        weighted_average_command([], [])
    with pytest.raises(
        ValueError, match=r"weights must have shape \(2,\) to match the votes, got \(1,\)"
    ):
        weighted_average_command([1.0, 3.0], [1.0])
    with pytest.raises(ValueError, match="weights must be >= 0"):
        weighted_average_command([1.0, 3.0], [1.0, -1.0])


def test_priority_select() -> None:
    assert priority_select([0.1, 5.0, 2.0]) == 1
    assert priority_select([3.0, 1.0, 3.0]) == 0
    assert priority_select([-math.inf]) == 0
    with pytest.raises(NoValidVotes):
        priority_select([])
    with pytest.raises(ValueError, match="priorities must not be NaN"):
        priority_select([1.0, math.nan])


# --- Fuser: the arbiter's per-cycle fusion, against the reference pipeline -----------------


def _reference_fuse(
    space: CommandSpace,
    votes: NDArray[np.float64],
    weights: NDArray[np.float64],
    sigma: float = 1.0,
    interpolate: bool = True,
) -> tuple[NDArray[np.float64], NDArray[np.float64], int, float]:
    """The fusion as first written (row-by-row sum, np.pad-style edges, np.convolve, the
    tie-break by search): (weighted, smoothed, peak index, command)."""
    w = np.asarray(weights, dtype=np.float64)
    rows = np.flatnonzero(w > 0)
    if rows.size == 0:
        raise NoValidVotes("none")
    wp = w[rows] / w[rows].max()
    wp = wp / wp.sum()
    weighted = (wp[:, None] * np.asarray(votes, dtype=np.float64)[rows]).sum(axis=0)
    if sigma == 0.0:
        smoothed = weighted.copy()
    else:
        r = math.floor(4.0 * sigma)
        x = np.arange(-r, r + 1, dtype=np.float64)
        k = np.exp(-0.5 * (x / sigma) ** 2)
        k /= k.sum()
        padded = np.concatenate((np.full(r, weighted[0]), weighted, np.full(r, weighted[-1])))
        smoothed = np.convolve(padded, k, mode="valid")
    top = np.flatnonzero(smoothed == smoothed.max())
    i = int(top[np.argmin(np.abs(top - (smoothed.size - 1) / 2))])
    pos = float(i)
    if interpolate and 0 < i < smoothed.size - 1:
        a, b, c = smoothed[i - 1], smoothed[i], smoothed[i + 1]
        d = a - 2.0 * b + c
        if d != 0.0:
            pos = i + min(max(0.5 * (a - c) / d, -0.5), 0.5)
    return weighted, smoothed, i, space.value_at(pos)


@FAST
@given(
    n=st.integers(1, 40),
    k=st.sampled_from([3, 5, 15, 51, 201]),
    sigma=st.sampled_from([0.0, 0.2, 0.7, 1.0, 2.5]),
    interp=st.booleans(),
    seed=st.integers(0, 2**32 - 1),
    zeros=st.integers(0, 3),
)
def test_fuser_matches_the_reference_pipeline(
    n: int, k: int, sigma: float, interp: bool, seed: int, zeros: int
) -> None:
    rng = np.random.default_rng(seed)
    space = curvature_space(n=k, max_curvature=0.2)
    votes = rng.uniform(-1.0, 1.0, (n, k))
    weights = rng.uniform(0.01, 5.0, n)
    weights[rng.integers(0, n, size=min(zeros, n - 1))] = 0.0  # some behaviors have no say
    ref_w, ref_s, ref_i, ref_cmd = _reference_fuse(space, votes, weights, sigma, interp)
    fuser = Fuser(space, sigma_bins=sigma, interpolate=interp)
    for got in (
        fuser(votes, weights),
        fuse(space, votes, weights, sigma_bins=sigma, interpolate=interp),
    ):
        np.testing.assert_allclose(got.weighted, ref_w, rtol=0, atol=1e-12)
        np.testing.assert_allclose(got.smoothed, ref_s, rtol=0, atol=1e-12)
        ordered = np.sort(ref_s)
        if ordered[-1] - ordered[-2] > 1e-9:  # a clear winner: the same bin
            assert got.peak_index == ref_i
            assert got.command == pytest.approx(ref_cmd, abs=1e-9)
        assert got.score == float(got.smoothed[got.peak_index])
        assert not got.weighted.flags.writeable
        assert not got.smoothed.flags.writeable


@FAST
@given(vw=votes_and_weights(), sigma=st.sampled_from([0.0, 0.5, 1.0, 3.0]), interp=st.booleans())
def test_fuse_is_the_step_by_step_pipeline_bit_for_bit(
    vw: tuple[NDArray[np.float64], NDArray[np.float64]], sigma: float, interp: bool
) -> None:
    votes, weights = vw
    result = fuse(SPACE, votes, weights, sigma_bins=sigma, interpolate=interp)
    weighted = weighted_sum(votes, weights)
    np.testing.assert_array_equal(result.weighted, weighted)
    np.testing.assert_array_equal(result.smoothed, smooth(weighted, sigma))
    peak = interpolate_peak(result.smoothed)
    assert result.peak_index == peak.index
    assert result.score == peak.value
    if interp:
        assert result.peak_position == peak.position
        assert result.command == SPACE.value_at(peak.position)
    else:
        assert result.command == float(SPACE.values[peak.index])


@FAST
@given(vw=votes_and_weights(max_rows=8), sigma=st.sampled_from([0.0, 1.0, 2.0]))
def test_fuse_valid_gives_the_same_bits_as_the_checked_call(
    vw: tuple[NDArray[np.float64], NDArray[np.float64]], sigma: float
) -> None:
    votes, weights = vw
    fuser = Fuser(SPACE, sigma_bins=sigma)
    rows = weights > 0
    checked = fuser(votes, weights)
    unchecked = fuser.fuse_valid(np.ascontiguousarray(votes[rows]), weights[rows].tolist())
    np.testing.assert_array_equal(unchecked.weighted, checked.weighted)
    np.testing.assert_array_equal(unchecked.smoothed, checked.smoothed)
    assert (unchecked.peak_index, unchecked.peak_position, unchecked.command) == (
        checked.peak_index,
        checked.peak_position,
        checked.command,
    )


def test_fuser_edge_cases() -> None:
    fuser = Fuser(SPACE)
    votes = np.random.default_rng(3).uniform(-1, 1, (3, K))
    with pytest.raises(NoValidVotes):  # zero weights only
        fuser(votes, [0.0, 0.0, 0.0])
    with pytest.raises(NoValidVotes):  # no behavior at all
        fuser(np.zeros((0, K)), np.zeros(0))
    bad = votes.copy()
    bad[1, 4] = math.nan
    with pytest.raises(ValueError, match="finite"):  # a NaN vote of a counted behavior
        fuser(bad, [1.0, 1.0, 1.0])
    for value in (math.inf, -math.inf):  # an infinite vote, of either sign
        bad = votes.copy()
        bad[0, 0] = value
        with pytest.raises(ValueError, match="finite"):
            fuser(bad, [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="finite"):  # a NaN weight
        fuser(votes, [1.0, math.nan, 1.0])
    with pytest.raises(ValueError, match=">= 0"):
        fuser(votes, [1.0, -1.0, 1.0])
    with pytest.raises(ValueError, match=r"\(2,\)"):
        fuser(votes, [1.0, 1.0])
    with pytest.raises(ValueError, match=r"expected \(N, 15\)"):
        fuser(votes[:, :-1], [1.0, 1.0, 1.0])
    with pytest.raises(ValueError, match="sigma_bins"):
        Fuser(SPACE, sigma_bins=-1.0)
    with pytest.raises(ValueError, match="sigma_bins"):
        fuse(SPACE, votes, [1.0, 1.0, 1.0], sigma_bins=math.nan)
    # a NaN vote of a behavior without a say is ignored, as weighted_sum does
    ignored = votes.copy()
    ignored[2] = math.nan
    np.testing.assert_array_equal(
        fuser(ignored, [1.0, 2.0, 0.0]).weighted, fuser(votes[:2], [1.0, 2.0]).weighted
    )
    # huge weights: normalized without overflow
    assert np.isfinite(fuser(votes, [1e308, 1e308, 1e308]).weighted).all()
    # a flat curve: straight ahead (the middle), with no sub-bin offset
    flat = fuser(np.full((2, K), 0.3), [1.0, 1.0])
    assert (flat.peak_index, flat.peak_position, flat.command) == (K // 2, K // 2, 0.0)
    # mirrored twin peaks tie: the one nearest the middle, the lower on a tie in distance
    twin = np.zeros((1, K))
    twin[0, [3, K - 4]] = 1.0
    assert Fuser(SPACE, sigma_bins=0.0)(twin, [1.0]).peak_index == 3
    # a maximum at an edge: no parabola fit, the space's bound exactly
    edge = Fuser(SPACE)(np.linspace(-1, 1, K)[None, :], [1.0])
    assert (edge.peak_index, edge.command) == (K - 1, SPACE.hi)


def test_fuse_keeps_one_fuser_per_space_and_setting() -> None:
    from damn.fusion.line import _fuser

    space = curvature_space(n=K, max_curvature=0.1)
    assert _fuser(space, 1.0, True) is _fuser(space, 1.0, True)
    assert _fuser(space, 1.0, True) is not _fuser(space, 2.0, True)
    assert _fuser(space, 1.0, True) is not _fuser(space, 1.0, False)
    twin = curvature_space(n=K, max_curvature=0.1)  # equal, another object: its own
    assert _fuser(twin, 1.0, True).space is twin
    other = curvature_space(n=K, max_curvature=0.3)
    votes = np.random.default_rng(4).uniform(-1, 1, (2, K))
    assert fuse(other, votes, [1.0, 1.0]).command == Fuser(other)(votes, [1.0, 1.0]).command


def test_the_2d_weighted_sum_treats_every_option_alike() -> None:
    # Every column equal: every output equal, bit for bit (a BLAS product rounds its SIMD
    # blocks and tail columns differently, which would break fuse2d's exact mirror).
    from damn.fusion.line import _weighted_sum

    rng = np.random.default_rng(5)
    for n in (1, 2, 3, 5, 8, 13, 32, 100):
        for k in (7, 35, 201):
            column = rng.uniform(-1, 1, (n, 1))
            out = _weighted_sum(np.repeat(column, k, axis=1), rng.uniform(0.1, 2, n), uniform=True)
            assert np.all(out == out[0]), (n, k)


def test_fuse_valid_still_refuses_invalid_weights() -> None:
    fuser = Fuser(SPACE)
    votes = np.random.default_rng(6).uniform(-1, 1, (2, K))
    for bad in ([1.0, math.nan], [1.0, math.inf], [1.0, -1.0]):
        with pytest.raises(ValueError, match="weights must"):
            fuser.fuse_valid(votes, bad)
    with pytest.raises(NoValidVotes):
        fuser.fuse_valid(votes, [0.0, 0.0])
    # a zero weight or huge weights: the checked path, the same result as the call
    for w in ([0.0, 1.0], [1e308, 1e308]):
        np.testing.assert_array_equal(fuser.fuse_valid(votes, w).weighted, fuser(votes, w).weighted)
    many = np.random.default_rng(7).uniform(-1, 1, (300, K))  # past the list fast path
    ones = np.ones(300)
    np.testing.assert_array_equal(fuser.fuse_valid(many, ones).smoothed, fuser(many, ones).smoothed)
