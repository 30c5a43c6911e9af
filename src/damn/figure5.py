"""The paper's Figure 5 ("Map-based path arbiter"), as a scene, numbers and a picture.

Behaviors vote the utility of world locations; the arbiter keeps a local map of
the votes, evaluates the trajectories the vehicle can follow from its current
state, and takes the one of maximum expected utility
(:mod:`damn.arbiters.path`). The scene: a vehicle 1.5 m left of a road's
centerline, heading along it at 5 m/s; road elements (+, per metre), two
obstacles (−, once) ahead on its left, one of them in its way, and the goal (+, once) far down the
road. :func:`render_figure5_png` draws the utility map (the sum of the
elements' fields), the candidates' rollouts colored by expected utility and
the chosen one, beside the expected utility over curvature.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from damn.arbiters.path import PathCore
from damn.extras import extra
from damn.messages import DriveCommand, Pose2D, UtilityVotes, VoteHeader, pack_f32, unpack_f32

POSE = Pose2D(x=0.0, y=1.5, theta=0.0)
CONFIG = {"speed_mps": 5.0, "horizon_s": 4.0, "dt_s": 0.1, "max_curvature": 0.2}


def figure5_votes() -> dict[str, tuple[float, UtilityVotes]]:
    """The scene's behaviors: name -> (weight, vote)."""

    def vote(name: str, xs: Any, ys: Any, u: float, radius: float, kind: str) -> UtilityVotes:
        n = len(xs)
        return UtilityVotes(
            header=VoteHeader(source=name, seq=1, stamp_ns=0, pose=POSE, ttl_s=10.0),
            x=pack_f32(xs),
            y=pack_f32(ys),
            utility=pack_f32([u] * n),
            sigma=pack_f32([0.1] * n),
            radius=radius,
            kind=kind,  # type: ignore[arg-type]
        )

    road_x = np.arange(-2.0, 30.0, 1.0)
    return {
        "road": (0.5, vote("road", road_x, np.zeros_like(road_x), 1.0, 1.0, "path")),
        "obstacles": (1.0, vote("obstacles", [9.0, 17.0], [2.0, 4.0], -1.0, 0.8, "event")),
        "goal": (0.4, vote("goal", [60.0], [0.0], 1.0, 25.0, "event")),
    }


@dataclass
class Figure5Result:
    core: PathCore
    votes: dict[str, tuple[float, UtilityVotes]]
    command: DriveCommand
    decision: dict[str, float]
    contributions: dict[str, float]
    eu: NDArray[np.float64]
    # World xy (m) of every candidate's rollout, arcs then swerves: (candidates, steps, 2).
    candidates: NDArray[np.float64]
    # World xy (m) of the chosen trajectory, the one the picture draws: (steps, 2). A
    # swerve's is the swerve-and-return rollout, not the arc of its first curvature.
    path: NDArray[np.float64]

    def as_dict(self) -> dict[str, Any]:
        return {
            "curvature": round(self.command.curvature, 5),
            "eu": round(self.decision["eu"], 5),
            "swerve": bool(self.decision["swerve"]),
            "contributions": {k: round(v, 5) for k, v in self.contributions.items()},
            "candidates": len(self.eu),
        }


def compute_figure5() -> Figure5Result:
    votes = figure5_votes()
    core = PathCore("path", {**CONFIG, "weights": {n: w for n, (w, _) in votes.items()}})
    for name, (_, v) in votes.items():
        core.store.offer(f"damn/figure5/votes/path/{name}", v, 0)
    d = core.decide(0, POSE)
    cmd = d.commands["path"]
    assert isinstance(cmd, DriveCommand)
    (rep,) = d.reports
    assert core.last_eu is not None
    contributions = {b.name: b.contribution or 0.0 for b in rep.behaviors}
    decision = dict(rep.decision)
    kappa0 = 0.0  # the vehicle drives straight before the decision
    inflight = core._schedule(0, kappa0)
    candidates, _ = core.rollouts(POSE, kappa0, inflight, core.plans(core.arcs, core.swerves))
    chosen = np.array([cmd.curvature])
    plan = (
        core.plans(np.zeros(0), chosen) if decision["swerve"] else core.plans(chosen, np.zeros(0))
    )
    path, _ = core.rollouts(POSE, kappa0, inflight, plan)
    return Figure5Result(
        core, votes, cmd, decision, contributions, core.last_eu, candidates, path[0]
    )


def format_figure5(r: Figure5Result) -> str:
    d = r.as_dict()
    lines = [
        "Figure 5: map-based path arbiter",
        f"  vehicle at ({POSE.x:g}, {POSE.y:g}) m heading +x at {CONFIG['speed_mps']:g} m/s; "
        f"{d['candidates']} candidates (arcs and swerve-and-return)",
    ]
    for name, (w, v) in r.votes.items():
        lines.append(
            f"  {name:<10} weight {w:<4g} {len(v.x) // 4} {v.kind} element(s), "
            f"contribution {r.contributions.get(name, 0.0):+.4f}"
        )
    lines.append(
        f"  chosen: curvature {d['curvature']:+.4f} 1/m"
        f"{' (a swerve)' if d['swerve'] else ''}, expected utility {d['eu']:.4f}"
    )
    return "\n".join(lines)


def render_figure5_png(r: Figure5Result, path: str | os.PathLike[str]) -> None:
    with extra("viz", "Figure 5's picture"):
        import matplotlib

        matplotlib.use("Agg")
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

    core = r.core
    fig = Figure(figsize=(12.0, 5.0), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    ground, curve = fig.subplots(1, 2, width_ratios=[1.6, 1.0])
    gx, gy = np.meshgrid(np.linspace(-3, 25, 281), np.linspace(-9, 9, 181))
    field = np.zeros_like(gx)
    for w, v in r.votes.values():
        mx, my, u = unpack_f32(v.x), unpack_f32(v.y), unpack_f32(v.utility)
        s2 = v.radius**2 + unpack_f32(v.sigma) ** 2
        for x, y, ui, si in zip(mx, my, u, s2, strict=True):
            field += w * ui * np.exp(-((gx - x) ** 2 + (gy - y) ** 2) / (2 * si))
    lim = float(np.abs(field).max()) or 1.0
    im = ground.imshow(
        field,
        origin="lower",
        extent=(-3, 25, -9, 9),
        cmap="RdYlGn",
        vmin=-lim,
        vmax=lim,
        aspect="equal",
    )
    lo, hi = float(r.eu.min()), float(r.eu.max())
    from matplotlib import colormaps

    cmap = colormaps["viridis"]
    for k, xy in enumerate(r.candidates):
        shade = (r.eu[k] - lo) / (hi - lo) if hi > lo else 0.5
        ground.plot(xy[:, 0], xy[:, 1], color=cmap(shade), lw=0.8, alpha=0.8)
    chosen = "chosen (swerve and return)" if r.decision["swerve"] else "chosen"
    ground.plot(r.path[:, 0], r.path[:, 1], color="black", lw=2.5, label=chosen)
    ground.plot([POSE.x], [POSE.y], marker=(3, 0, -90), color="black", ms=14)
    ground.set_xlim(-3, 25)
    ground.set_ylim(-9, 9)
    ground.set_xlabel("x (m)")
    ground.set_ylabel("y (m)")
    ground.set_title(
        "utility map (road +, obstacles −) and candidate trajectories by expected utility",
        fontsize=9,
    )
    ground.legend(loc="lower left", fontsize=8)
    fig.colorbar(im, ax=ground, shrink=0.7, label="weighted utility")
    n = len(core.arcs)
    curve.plot(core.arcs, r.eu[:n], "o-", ms=3, label="arcs")
    if len(core.swerves):
        curve.plot(core.swerves, r.eu[n:], "s", ms=4, label="swerve and return")
    curve.axvline(r.command.curvature, color="black", ls="--", lw=1)
    curve.set_xlabel("curvature (1/m, left +)")
    curve.set_ylabel("expected utility")
    curve.set_title("expected utility of the candidates", fontsize=9)
    curve.legend(fontsize=8)
    fig.savefig(os.fspath(path))
