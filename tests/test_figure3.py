"""Tests for damn.figure3: the paper's Figure 3 numbers, text and PNG."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from damn.figure3 import compute_figure3, format_figure3, render_figure3_png
from damn.spaces import bump, curvature_space


def _continuous_weighted_max() -> float:
    """Grid-independent maximum of 0.8*bump(0.04) + 0.2*bump(0.0), on a very fine grid."""
    fine = curvature_space(n=250_001)
    curve = 0.8 * bump(fine, 0.04, 0.055) + 0.2 * bump(fine, 0.0, 0.055)
    return float(fine.values[int(np.argmax(curve))])


def test_figure3_default_numbers_match_the_paper() -> None:
    result = compute_figure3()
    d = result.as_dict()
    assert d["bins"] == 51
    assert d["vote_width"] == 0.055
    assert d["smoothing_sigma_bins"] == 1.0
    assert abs(d["weighted_sum_peak"] - 0.035) < 1e-9
    assert round(d["interpolated_peak"], 4) == 0.0330
    assert d["smoothed_peak_bin"] == 32
    b1, b2 = d["behaviors"]
    assert (b1["weight"], b1["desired_curvature"]) == (0.8, 0.04)
    assert (b2["weight"], b2["desired_curvature"]) == (0.2, 0.0)
    assert b1["peak_curvature"] == pytest.approx(0.04, abs=1e-12)
    assert b2["peak_curvature"] == pytest.approx(0.0, abs=1e-12)
    # JSON-ready: round-trips through json with plain types
    assert json.loads(json.dumps(d)) == d


def test_figure3_interpolation_removes_grid_bias() -> None:
    coarse = compute_figure3(bins=51)
    fine = compute_figure3(bins=101)
    target = _continuous_weighted_max()
    assert target == pytest.approx(0.03305, abs=1e-4)
    # max curvature stays 0.125 whatever the bin count
    assert fine.space.hi == 0.125
    assert fine.space.step == pytest.approx(0.0025)
    # the raw weighted-sum maximum is the grid bin nearest the continuous maximum ...
    assert fine.weighted_sum_peak == pytest.approx(
        float(fine.space.values[fine.space.nearest_index(target)]), abs=1e-12
    )
    assert coarse.weighted_sum_peak == pytest.approx(
        float(coarse.space.values[coarse.space.nearest_index(target)]), abs=1e-12
    )
    # ... so it moves with the grid (0.035 vs 0.0325), while the interpolated command does not
    assert abs(coarse.weighted_sum_peak - fine.weighted_sum_peak) > 2e-3
    assert abs(fine.interpolated_peak - 0.0330) < 5e-4
    assert abs(fine.interpolated_peak - coarse.interpolated_peak) < 5e-4
    assert abs(fine.interpolated_peak - target) < abs(fine.weighted_sum_peak - target)
    assert abs(coarse.interpolated_peak - target) < abs(coarse.weighted_sum_peak - target)


def test_figure3_parameters_are_used() -> None:
    base = compute_figure3()
    wide = compute_figure3(vote_width=0.2)
    assert wide.as_dict()["vote_width"] == 0.2
    assert not np.allclose(wide.behavior1_votes, base.behavior1_votes)
    unsmoothed = compute_figure3(smoothing=0.0)
    np.testing.assert_array_equal(unsmoothed.fusion.smoothed, unsmoothed.fusion.weighted)
    assert compute_figure3(bins=21).as_dict()["bins"] == 21


def test_format_figure3_mirrors_captions() -> None:
    text = format_figure3(compute_figure3())
    assert "a) Behavior 1, weight = 0.8, desired curvature = 0.04" in text
    assert "b) Behavior 2, weight = 0.2, desired curvature = 0.0" in text
    assert "c) Weighted Sum, max vote curvature = 0.035" in text
    assert "d) Smoothed & Interpolated, peak curvature = 0.0330" in text


def test_render_figure3_png(tmp_path: Path) -> None:
    out = tmp_path / "figure3.png"
    render_figure3_png(compute_figure3(), out)
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(data) > 10_000
