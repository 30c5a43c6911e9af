"""Static trajectory plots of simulation runs (PNG, matplotlib Agg; no display needed)."""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from damn.extras import extra as needs_extra
from damn.geometry import offset_polyline
from damn.sim.scenario import Scenario

__all__ = ["render_trajectory_png"]

_EXTRA_COLORS = ("tab:orange", "tab:green", "tab:purple", "tab:brown", "tab:pink", "tab:olive")


def _xy(name: str, data: ArrayLike) -> NDArray[np.float64]:
    """Validate an ``(N, >=2)`` array of world points (m) and return its x, y columns."""
    a = np.asarray(data, dtype=np.float64)
    if a.size == 0:
        return np.zeros((0, 2))
    if a.ndim != 2 or a.shape[1] < 2:
        raise ValueError(f"{name} must have shape (N, 2) (x, y in m), got {a.shape}")
    return a[:, :2]


def render_trajectory_png(
    scenario: Scenario,
    trajectory_xy: ArrayLike,
    path: str | os.PathLike[str],
    *,
    title: str | None = None,
    extra: Mapping[str, ArrayLike] | None = None,
    collision_points: ArrayLike | None = None,
    footprints: Sequence[ArrayLike] = (),
    dpi: int = 110,
) -> None:
    """Draw ``scenario`` with a driven trajectory and write it as a PNG to ``path``.

    ``trajectory_xy`` is an ``(N, 2)`` array of world positions (m); wider arrays such as
    :attr:`World.trajectory` (x, y, t) are accepted and only x, y are used. ``extra`` maps
    legend labels to further ``(N, 2)`` paths (e.g. other arbiters' runs) and
    ``collision_points`` marks where contacts happened; ``footprints`` are camera
    fields of regard (world polygons) drawn translucent along the way. The plot uses equal axes in the
    world frame (x east, y north, m), shows the road as a band, obstacles filled, walls,
    start (with heading) and goal (with its tolerance circle). Call it after a run; it
    uses the non-interactive Agg backend and never opens a window.
    """
    with needs_extra("viz", "trajectory plots"):
        import matplotlib

        matplotlib.use("Agg")
        from matplotlib.figure import Figure
        from matplotlib.patches import Circle, Polygon, Rectangle

    traj = _xy("trajectory_xy", trajectory_xy)
    xmin, ymin, xmax, ymax = scenario.bounds
    w, h = xmax - xmin, ymax - ymin
    fig_w = 10.0
    fig_h = min(max(fig_w * h / w + 0.8, 3.0), 12.0)
    fig = Figure(figsize=(fig_w, fig_h))
    ax = fig.add_subplot(1, 1, 1)

    if scenario.road is not None:
        pts = np.asarray(scenario.road.points, dtype=np.float64)
        half = 0.5 * scenario.road.width
        band = np.vstack((offset_polyline(pts, half), offset_polyline(pts, -half)[::-1]))
        ax.add_patch(
            Polygon(
                band, closed=True, facecolor="0.88", edgecolor="0.7", lw=0.8, label="road", zorder=1
            )
        )
        ax.plot(pts[:, 0], pts[:, 1], ls="--", color="0.6", lw=0.8, zorder=1.5)

    obstacle_style = {"facecolor": "0.35", "edgecolor": "0.1", "lw": 0.6, "zorder": 2}
    labelled = False
    for c in scenario.circles:
        ax.add_patch(
            Circle((c.x, c.y), c.radius, label=None if labelled else "obstacle", **obstacle_style)
        )
        labelled = True
    for p in scenario.polygons:
        ax.add_patch(
            Polygon(
                np.asarray(p.points),
                closed=True,
                label=None if labelled else "obstacle",
                **obstacle_style,
            )
        )
        labelled = True
    if scenario.bounds_are_walls:
        ax.add_patch(Rectangle((xmin, ymin), w, h, fill=False, edgecolor="0.1", lw=2.5, zorder=2))

    s = scenario.start
    arrow = max(0.04 * max(w, h), 0.8)  # heading arrow length (m)
    ax.annotate(
        "",
        xy=(s.x + arrow * math.cos(s.theta), s.y + arrow * math.sin(s.theta)),
        xytext=(s.x, s.y),
        arrowprops={"arrowstyle": "->", "color": "tab:green", "lw": 1.5},
        zorder=5,
    )
    ax.plot([s.x], [s.y], "o", color="tab:green", ms=8, label="start", zorder=5)
    gx, gy = scenario.goal
    ax.add_patch(
        Circle(
            (gx, gy),
            scenario.goal_tolerance,
            fill=False,
            edgecolor="tab:red",
            ls=":",
            lw=1.2,
            zorder=4,
        )
    )
    ax.plot([gx], [gy], "*", color="tab:red", ms=14, label="goal", zorder=5)

    for i, fp in enumerate(footprints):
        ax.add_patch(
            Polygon(
                _xy("footprint", fp),
                closed=True,
                facecolor="tab:orange",
                edgecolor="tab:orange",
                alpha=0.15,
                lw=0.6,
                label="camera footprint" if i == 0 else None,
                zorder=3,
            )
        )
    if traj.shape[0]:
        ax.plot(traj[:, 0], traj[:, 1], "-", color="tab:blue", lw=1.8, label="trajectory", zorder=4)
    for i, (label, data) in enumerate((extra or {}).items()):
        other = _xy(f"extra[{label!r}]", data)
        if other.shape[0]:
            color = _EXTRA_COLORS[i % len(_EXTRA_COLORS)]
            ax.plot(other[:, 0], other[:, 1], "-", color=color, lw=1.4, label=label, zorder=3.5)
    if collision_points is not None:
        hits = _xy("collision_points", collision_points)
        if hits.shape[0]:
            ax.plot(
                hits[:, 0],
                hits[:, 1],
                "x",
                color="red",
                ms=10,
                mew=2.5,
                label="collision",
                zorder=6,
            )

    pad = 0.5
    ax.set_xlim(xmin - pad, xmax + pad)
    ax.set_ylim(ymin - pad, ymax + pad)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    ax.set_title(title if title is not None else scenario.name)
    ax.grid(True, lw=0.3, alpha=0.5)
    ax.legend(loc="upper left", fontsize=8, framealpha=0.85)
    fig.tight_layout()
    fig.savefig(os.fspath(path), dpi=dpi, format="png")
