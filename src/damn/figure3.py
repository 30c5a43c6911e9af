"""The paper's Figure 3 ("Command fusion process"), reproduced as numbers (and a PNG).

Rosenblatt's Figure 3 shows the turn arbiter fusing two behaviors' curvature votes:

(a) Behavior 1, weight = 0.8, desired curvature = 0.04
(b) Behavior 2, weight = 0.2, desired curvature = 0.0
(c) Weighted Sum, max vote curvature = 0.035
(d) Smoothed & Interpolated, peak curvature = 0.033

With 51 curvature bins over [-0.125, +0.125] 1/m (step 0.005), Gaussian-shaped votes of
width 0.055 1/m, Gaussian smoothing of 1 bin and three-point parabolic interpolation, the
implementation in :mod:`damn.fusion` gives exactly those numbers. Use
:func:`compute_figure3` to get them, :func:`format_figure3` to print them, and
:func:`render_figure3_png` to draw the four panels.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

from damn.extras import extra
from damn.fusion import FusionResult, fuse
from damn.spaces import CommandSpace, bump, curvature_space

__all__ = [
    "FIGURE3_DESIRED",
    "FIGURE3_MAX_CURVATURE",
    "FIGURE3_NAMES",
    "FIGURE3_WEIGHTS",
    "Figure3Result",
    "compute_figure3",
    "format_figure3",
    "render_figure3_png",
]

#: Curvature bound of the figure's turn command space (1/m); independent of the bin count.
FIGURE3_MAX_CURVATURE: Final[float] = 0.125
#: The two behaviors' weights, as captioned in panels (a) and (b).
FIGURE3_WEIGHTS: Final[tuple[float, float]] = (0.8, 0.2)
#: The two behaviors' desired curvatures (1/m), as captioned in panels (a) and (b).
FIGURE3_DESIRED: Final[tuple[float, float]] = (0.04, 0.0)
#: Display names of the two behaviors.
FIGURE3_NAMES: Final[tuple[str, str]] = ("Behavior 1", "Behavior 2")


@dataclass(frozen=True, eq=False)
class Figure3Result:
    """Inputs and outputs of the Figure 3 fusion example.

    ``space`` is the curvature space (1/m); ``behavior1_votes``/``behavior2_votes`` are the
    (n,) vote arrays of panels (a) and (b); ``weights`` and ``desired_curvatures`` (1/m) are
    the captions' numbers; ``fusion`` holds panels (c) (``fusion.weighted``) and (d)
    (``fusion.smoothed``, ``fusion.command``). ``vote_width`` (1/m) and
    ``smoothing_sigma_bins`` record the parameters used. Use :meth:`as_dict` for JSON.
    """

    space: CommandSpace
    behavior1_votes: NDArray[np.float64]
    behavior2_votes: NDArray[np.float64]
    weights: tuple[float, float]
    desired_curvatures: tuple[float, float]
    fusion: FusionResult
    vote_width: float
    smoothing_sigma_bins: float

    @property
    def behavior_votes(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Both behaviors' votes, in panel order (a), (b)."""
        return (self.behavior1_votes, self.behavior2_votes)

    @property
    def behavior_peaks(self) -> tuple[float, float]:
        """Curvature (1/m) of each behavior's highest vote bin."""
        vals = self.space.values
        return (
            float(vals[int(np.argmax(self.behavior1_votes))]),
            float(vals[int(np.argmax(self.behavior2_votes))]),
        )

    @property
    def weighted_sum_peak(self) -> float:
        """Curvature (1/m) of the weighted sum's maximum bin -- panel (c)'s caption."""
        return float(self.space.values[int(np.argmax(self.fusion.weighted))])

    @property
    def interpolated_peak(self) -> float:
        """Commanded curvature (1/m) after smoothing and interpolation -- panel (d)'s caption."""
        return self.fusion.command

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready summary (plain floats, ints, strings and lists only).

        Keys: ``bins``, ``max_curvature``, ``vote_width``, ``smoothing_sigma_bins``,
        ``curvatures``, ``behaviors`` (each with ``name``, ``weight``, ``desired_curvature``,
        ``peak_curvature``, ``votes``), ``weighted_sum``, ``weighted_sum_peak``, ``smoothed``,
        ``smoothed_peak_bin``, ``smoothed_peak_bin_curvature``, ``interpolated_position``,
        ``interpolated_peak`` and ``score``.
        """
        peaks = self.behavior_peaks
        behaviors = [
            {
                "name": FIGURE3_NAMES[i],
                "weight": float(self.weights[i]),
                "desired_curvature": float(self.desired_curvatures[i]),
                "peak_curvature": peaks[i],
                "votes": [float(x) for x in self.behavior_votes[i]],
            }
            for i in range(2)
        ]
        return {
            "bins": int(self.space.n),
            "max_curvature": float(self.space.hi),
            "vote_width": float(self.vote_width),
            "smoothing_sigma_bins": float(self.smoothing_sigma_bins),
            "curvatures": [float(x) for x in self.space.values],
            "behaviors": behaviors,
            "weighted_sum": [float(x) for x in self.fusion.weighted],
            "weighted_sum_peak": self.weighted_sum_peak,
            "smoothed": [float(x) for x in self.fusion.smoothed],
            "smoothed_peak_bin": int(self.fusion.peak_index),
            "smoothed_peak_bin_curvature": float(self.space.values[self.fusion.peak_index]),
            "interpolated_position": float(self.fusion.peak_position),
            "interpolated_peak": self.interpolated_peak,
            "score": float(self.fusion.score),
        }


def compute_figure3(
    bins: int = 51, vote_width: float = 0.055, smoothing: float = 1.0
) -> Figure3Result:
    """Recompute Figure 3: two bump-shaped voters fused by the turn arbiter.

    ``bins`` curvature options span [-0.125, +0.125] 1/m whatever their number (51 gives the
    paper's 0.005 1/m step); ``vote_width`` (1/m) is the width of each behavior's
    :func:`damn.spaces.bump`; ``smoothing`` is the Gaussian sigma in bins. With the defaults
    the weighted-sum peak is 0.035 and the interpolated command 0.0330 (1/m), as in the paper.
    """
    space = curvature_space(bins, FIGURE3_MAX_CURVATURE)
    v1 = bump(space, FIGURE3_DESIRED[0], vote_width)
    v2 = bump(space, FIGURE3_DESIRED[1], vote_width)
    fusion = fuse(space, np.stack((v1, v2)), np.asarray(FIGURE3_WEIGHTS), sigma_bins=smoothing)
    v1.flags.writeable = False
    v2.flags.writeable = False
    return Figure3Result(
        space=space,
        behavior1_votes=v1,
        behavior2_votes=v2,
        weights=FIGURE3_WEIGHTS,
        desired_curvatures=FIGURE3_DESIRED,
        fusion=fusion,
        vote_width=float(vote_width),
        smoothing_sigma_bins=float(smoothing),
    )


def _captions(result: Figure3Result) -> tuple[str, str, str, str]:
    """The four panel captions, worded like the paper's (values in 1/m)."""
    w, d = result.weights, result.desired_curvatures
    return (
        f"a) {FIGURE3_NAMES[0]}, weight = {float(w[0])}, desired curvature = {float(d[0])}",
        f"b) {FIGURE3_NAMES[1]}, weight = {float(w[1])}, desired curvature = {float(d[1])}",
        f"c) Weighted Sum, max vote curvature = {result.weighted_sum_peak:.4g}",
        f"d) Smoothed & Interpolated, peak curvature = {result.interpolated_peak:.4f}",
    )


def format_figure3(result: Figure3Result) -> str:
    """Human-readable text of Figure 3's four panels, mirroring the paper's captions.

    Each panel line is followed by the numbers behind it (peak bins, curvatures in 1/m). Use
    it for a CLI or a report; the values are those of :meth:`Figure3Result.as_dict`.
    """
    space = result.space
    peaks = result.behavior_peaks
    cap = _captions(result)
    fusion = result.fusion
    lines = [
        "Figure 3: Command fusion process",
        f"  {space.n} curvature bins from {space.lo:+g} to {space.hi:+g} 1/m "
        f"(step {space.step:g} 1/m); vote width {result.vote_width:g} 1/m; "
        f"smoothing sigma {result.smoothing_sigma_bins:g} bin(s)",
        cap[0],
        f"     peak vote at curvature {peaks[0]:.4f} 1/m",
        cap[1],
        f"     peak vote at curvature {peaks[1]:.4f} 1/m",
        cap[2],
        f"     max weighted vote {float(np.max(fusion.weighted)):.4f} "
        f"at bin {int(np.argmax(fusion.weighted))}",
        cap[3],
        f"     smoothed peak bin {fusion.peak_index} "
        f"(curvature {float(space.values[fusion.peak_index]):.4f} 1/m), "
        f"interpolated position {fusion.peak_position:.4f}, "
        f"command {fusion.command:.6f} 1/m, score {fusion.score:.4f}",
    ]
    return "\n".join(lines)


def render_figure3_png(result: Figure3Result, path: str | os.PathLike[str]) -> None:
    """Draw Figure 3 as four stacked panels (a)-(d) of votes vs. curvature into a PNG file.

    Panels (a) and (b) show each behavior's votes, (c) the weighted sum, (d) the smoothed sum;
    each panel marks its peak and is titled with the paper's caption. Uses matplotlib's
    non-interactive Agg backend (imported here, so importing this module does not need
    matplotlib) and writes ``path``, overwriting it.
    """
    with extra("viz", "Figure 3's picture"):
        import matplotlib

        matplotlib.use("Agg")
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

    space = result.space
    x = space.values
    fusion = result.fusion
    curves = (result.behavior1_votes, result.behavior2_votes, fusion.weighted, fusion.smoothed)
    peaks = (*result.behavior_peaks, result.weighted_sum_peak, result.interpolated_peak)
    captions = _captions(result)
    colors = ("tab:blue", "tab:orange", "tab:green", "tab:purple")

    fig = Figure(figsize=(7.0, 9.0), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(4, 1, sharex=True)
    for ax, curve, peak, caption, color in zip(axes, curves, peaks, captions, colors, strict=True):
        ax.bar(x, curve, width=space.step * 0.8, color=color, alpha=0.75)
        ax.axhline(0.0, color="black", linewidth=0.6)
        ax.axvline(peak, color="red", linestyle="--", linewidth=1.0)
        ax.annotate(
            f"{peak:.4g}",
            xy=(peak, 1.0),
            xytext=(4, -12),
            textcoords="offset points",
            color="red",
            fontsize=8,
            bbox={"boxstyle": "round,pad=0.2", "facecolor": "white", "alpha": 0.8, "linewidth": 0},
        )
        ax.set_ylim(-1.05, 1.05)
        ax.set_ylabel("vote")
        ax.set_title(caption, fontsize=10, loc="left")
        ax.grid(True, axis="y", alpha=0.3)
    axes[-1].set_xlabel("curvature (1/m), positive = left")
    fig.suptitle("Figure 3: Command fusion process")
    fig.savefig(os.fspath(path), format="png")
