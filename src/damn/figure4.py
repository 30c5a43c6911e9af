"""The paper's Figure 4 ("Field of regard voting"), as a scene, numbers and a picture.

The seed paper shows behaviors voting for field-of-regard polygons on the
ground: don't look toward known obstacles (travel there is impossible), look
toward the goal, look at a region next to what is already mapped. This module
builds that scene around a vehicle at the origin heading +x, with a 1.5 m high
camera of 45° x 35° and a useful range of 15 m, lets the field-of-regard core
(:mod:`damn.arbiters.regard`) decide once, and reports:

- every behavior's regions (world polygons, value) and weight;
- the fused score of every (pan, tilt) candidate, and each behavior's
  contribution to the chosen one;
- the chosen pan and tilt, their ground point, and the chosen footprint.

:func:`render_figure4_png` draws the ground plane (regions colored by behavior
for positive, red for negative votes; a few candidate footprints shaded by their score; the
chosen footprint in bold) beside the score over pan and tilt.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from damn.arbiters.regard import RegardCore
from damn.extras import extra
from damn.messages import PanTiltCommand, Pose2D, Region, RegionVotes, VoteHeader, pack_f32

ORIGIN = Pose2D(x=0.0, y=0.0, theta=0.0)
CAMERA = {"height_m": 1.5, "hfov_deg": 45.0, "vfov_deg": 35.0, "range_max_m": 15.0}


def _box(x0: float, y0: float, x1: float, y1: float) -> NDArray[np.float64]:
    return np.array([(x0, y0), (x1, y0), (x1, y1), (x0, y1)], dtype=np.float64)


def figure4_votes() -> dict[str, tuple[float, list[tuple[NDArray[np.float64], float]]]]:
    """The scene's behaviors: name -> (weight, [(world polygon, value)])."""
    goal = (28.0, 12.0)
    toward = math.atan2(goal[1], goal[0])
    c, s = math.cos(toward), math.sin(toward)
    strip = np.array([(4 * c + 1.5 * s, 4 * s - 1.5 * c), (14 * c + 1.5 * s, 14 * s - 1.5 * c)])
    strip = np.vstack([strip, strip[::-1] + np.array([-3 * s, 3 * c])])
    return {
        "look_goal": (0.5, [(strip, 1.0)]),
        "look_away_from_obstacles": (
            1.0,
            [(_box(6.0, 2.0, 8.0, 4.5), -1.0), (_box(9.0, -5.0, 11.0, -3.0), -1.0)],
        ),
        "look_next_to_mapped": (
            0.3,
            [(_box(x, 5.0, x + 2.0, 7.0), 0.5) for x in (2.0, 4.0, 6.0)]
            + [(_box(x, -7.0, x + 2.0, -5.0), 0.5) for x in (2.0, 4.0, 6.0)],
        ),
        "look_along_route": (1.0, [(_box(5.0, -1.5, 14.0, 1.5), 1.0)]),
    }


@dataclass
class Figure4Result:
    """What the arbiter decided for the scene."""

    core: RegardCore
    votes: dict[str, tuple[float, list[tuple[NDArray[np.float64], float]]]]
    command: PanTiltCommand
    decision: dict[str, float]
    contributions: dict[str, float]
    fused: NDArray[np.float64]

    def as_dict(self) -> dict[str, Any]:
        return {
            "pan_deg": round(math.degrees(self.command.pan), 3),
            "tilt_deg": round(math.degrees(self.command.tilt), 3),
            "target": [round(self.decision["target_x"], 3), round(self.decision["target_y"], 3)]
            if "target_x" in self.decision
            else None,
            "score": round(self.decision["score"], 5),
            "contributions": {k: round(v, 5) for k, v in self.contributions.items()},
            "candidates": int(self.fused.size),
        }


def compute_figure4() -> Figure4Result:
    """Run the field-of-regard core once on the scene."""
    votes = figure4_votes()
    core = RegardCore(
        "regard",
        {**CAMERA, "weights": {name: w for name, (w, _) in votes.items()}},
    )
    for name, (_, regions) in votes.items():
        msg = RegionVotes(
            header=VoteHeader(source=name, seq=1, stamp_ns=0, pose=ORIGIN, ttl_s=10.0),
            regions=[Region(points=pack_f32(p.ravel()), value=v) for p, v in regions],
        )
        core.store.offer(f"damn/figure4/votes/regard/{name}", msg, 0)
    d = core.decide(0, ORIGIN)
    cmd = d.commands["regard"]
    assert isinstance(cmd, PanTiltCommand)
    (rep,) = d.reports
    contributions = {b.name: b.contribution or 0.0 for b in rep.behaviors}
    scores = core.last_scores
    assert scores is not None
    weights = np.array([votes[n][0] for n in core.valid])
    fused = np.tensordot(weights / weights.sum(), scores, axes=1)
    return Figure4Result(core, votes, cmd, dict(rep.decision), contributions, fused)


def format_figure4(r: Figure4Result) -> str:
    d = r.as_dict()
    lines = [
        "Figure 4: field of regard voting",
        f"  camera {CAMERA['height_m']} m up, {CAMERA['hfov_deg']:g} x {CAMERA['vfov_deg']:g} deg, "
        f"useful range {CAMERA['range_max_m']:g} m; {d['candidates']} (pan, tilt) candidates",
    ]
    for name, (w, regions) in r.votes.items():
        lines.append(
            f"  {name:<26} weight {w:<4g} {len(regions)} region(s), "
            f"contribution {r.contributions.get(name, 0.0):+.4f}"
        )
    lines.append(
        f"  chosen: pan {d['pan_deg']:+.1f} deg (left +), tilt {d['tilt_deg']:.1f} deg down, "
        f"score {d['score']:.4f}, looking at {d['target']}"
    )
    return "\n".join(lines)


def render_figure4_png(r: Figure4Result, path: str | os.PathLike[str]) -> None:
    """Draw the ground plane with the votes and footprints, and the pan-tilt scores."""
    with extra("viz", "Figure 4's picture"):
        import matplotlib

        matplotlib.use("Agg")
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
        from matplotlib.patches import Polygon

    core = r.core
    fig = Figure(figsize=(12.0, 5.2), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    ground, space = fig.subplots(1, 2, width_ratios=[1.25, 1.0])
    colors = {"look_goal": "tab:olive", "look_along_route": "tab:green"}
    for name, (_, regions) in r.votes.items():
        for i, (poly, value) in enumerate(regions):
            color = colors.get(name, "tab:cyan") if value > 0 else "tab:red"
            ground.add_patch(
                Polygon(
                    poly,
                    closed=True,
                    facecolor=color,
                    alpha=0.25 + 0.35 * abs(value),
                    edgecolor=color,
                    label=f"{name} ({value:+g})" if i == 0 else None,
                )
            )
    # A few candidates, shaded by their fused score, and the chosen one.
    fused = r.fused
    top = np.argsort(fused.ravel())[::-1][:: max(1, fused.size // 40)][:12]
    lo, hi = float(fused.min()), float(fused.max()) or 1.0
    for k in top:
        ip, it = np.unravel_index(k, fused.shape)
        pan, tilt = float(core.grid.x.values[ip]), float(core.grid.y.values[it])
        fp = core.head.footprint(pan, tilt, samples=6)
        shade = (fused.flat[k] - lo) / (hi - lo) if hi > lo else 0.5
        ground.add_patch(
            Polygon(fp, closed=True, fill=False, edgecolor=(0.2, 0.2, 1.0, 0.15 + 0.5 * shade))
        )
    chosen = core.head.footprint(r.command.pan, r.command.tilt, samples=8)
    ground.add_patch(
        Polygon(chosen, closed=True, fill=False, edgecolor="navy", lw=2.5, label="chosen footprint")
    )
    if "target_x" in r.decision:
        ground.plot([r.decision["target_x"]], [r.decision["target_y"]], "x", color="navy", ms=10)
    ground.plot([0], [0], marker=(3, 0, -90), color="black", ms=14, label="vehicle")
    ground.set_xlim(-3, 18)
    ground.set_ylim(-9, 9)
    ground.set_aspect("equal")
    ground.grid(True, lw=0.3)
    ground.set_xlabel("x forward (m)")
    ground.set_ylabel("y left (m)")
    ground.set_title("votes for field-of-regard regions, and footprints", fontsize=10)
    ground.legend(loc="lower left", fontsize=7)
    pans = np.degrees(core.grid.x.values)
    tilts = np.degrees(core.grid.y.values)
    im = space.imshow(
        fused.T,
        origin="lower",
        aspect="auto",
        extent=(pans[0], pans[-1], tilts[0], tilts[-1]),
        cmap="RdYlGn",
        vmin=-max(abs(lo), abs(hi)),
        vmax=max(abs(lo), abs(hi)),
    )
    space.plot([math.degrees(r.command.pan)], [math.degrees(r.command.tilt)], "x", color="navy")
    space.set_xlim(-120, 120)
    space.set_xlabel("pan (deg, left +)")
    space.set_ylabel("tilt (deg, down +)")
    space.set_title("fused score in pan-tilt space", fontsize=10)
    fig.colorbar(im, ax=space, shrink=0.8)
    fig.savefig(os.fspath(path))
