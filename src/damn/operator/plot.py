"""Pictures of a run, from its recording (layer 6; matplotlib, Agg, headless).

- :func:`load_run` reads what the pictures need from a recording: the vehicle's
  poses (``state/vehicle``), the scans' returns (``sensor/*``), the turn
  arbiter's reports (commands, contributions, votes), the speed arbiter's
  commands and the modes.
- :func:`render_run_png` (``damn plot F.mcap``): the trajectory over what the
  scans saw, the command over time with each behavior's contribution to the
  chosen option and the mode, the speed command, and the vote curves of the
  cycles at chosen instants (``--at 12.5``).
- :func:`render_rearbitration_png` (``damn replay F.mcap --rearbitrate --plot``):
  recorded against re-decided commands over time.

Time is in seconds from the first arbiter report's stamp (simulated time on a
``sim_time`` deployment), as in :mod:`damn.operator.rearbitrate`.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from damn.clock import NS
from damn.extras import extra
from damn.messages import (
    ArbiterReport,
    RangeScan,
    SimStatus,
    SpeedCommand,
    VehicleState,
    unpack_f32,
)
from damn.operator.recording import decoded, split_key
from damn.operator.scene import contributions, options, scan_world

if TYPE_CHECKING:
    from matplotlib.axes import Axes

    from damn.operator.rearbitrate import Rearbitration

__all__ = ["Run", "load_run", "render_rearbitration_png", "render_run_png"]

SCAN_EVERY_S = 0.5
"""The run picture draws the returns of one scan per this much time."""


@dataclass
class Run:
    """What a recording says about a run, for pictures (times in s from ``t0_ns``)."""

    path: Path
    ns: str
    turn: str | None = None
    speed: str | None = None
    t0_ns: int = 0
    poses: list[tuple[float, float, float, float]] = field(default_factory=list)
    scan_points: list[NDArray[np.float64]] = field(default_factory=list)
    reports: list[tuple[float, ArbiterReport]] = field(default_factory=list)
    speeds: list[tuple[float, float]] = field(default_factory=list)
    scenario: str | None = None

    @property
    def span(self) -> tuple[float, float]:
        """The first and last turn cycle (s)."""
        if not self.reports:
            return (0.0, 0.0)
        return (self.reports[0][0], self.reports[-1][0])

    def report_at(self, t: float) -> tuple[float, ArbiterReport]:
        """The last turn cycle at or before ``t`` (the first one before it starts)."""
        times = [r[0] for r in self.reports]
        i = max(0, int(np.searchsorted(times, t, side="right")) - 1)
        return self.reports[i]


def load_run(
    path: Path,
    *,
    ns: str | None = None,
    prefer_ns: str | None = None,
    turn: str | None = None,
    vehicle: str = "vehicle",
) -> Run:
    """Read a recording for :func:`render_run_png`.

    The turn arbiter is ``turn`` or the one arbiter whose reports are over a
    curvature space (the first by name if several); the speed arbiter, the one
    over a speed space. ``ns`` picks a namespace (``prefer_ns``: when the recording
    holds several). ValueError when the recording has no such reports.
    """
    path = Path(path)
    found: dict[str, dict[str, list[tuple[int, Any]]]] = {}  # ns -> what -> [(stamp, msg)]
    for s, msg in decoded(path):
        split = split_key(s.key)
        if split is None or (ns is not None and split[0] != ns):
            continue
        where, rest = split
        bucket = found.setdefault(where, {})
        if isinstance(msg, ArbiterReport) and rest.startswith("report/"):
            bucket.setdefault("report", []).append((msg.stamp_ns, msg))
        elif isinstance(msg, VehicleState) and rest == f"state/{vehicle}":
            bucket.setdefault("state", []).append((msg.stamp_ns, msg))
        elif isinstance(msg, RangeScan):
            bucket.setdefault("scan", []).append((msg.stamp_ns, msg))
        elif isinstance(msg, SpeedCommand) and rest.startswith("cmd/"):
            bucket.setdefault("speed", []).append((msg.stamp_ns, msg))
        elif isinstance(msg, SimStatus):
            bucket.setdefault("sim", []).append((msg.stamp_ns, msg))
    spaces = sorted(n for n, b in found.items() if b.get("report"))
    if not spaces:
        where = f" in namespace {ns!r}" if ns is not None else ""
        raise ValueError(f"{path}: no arbiter reports{where}")
    if len(spaces) > 1 and prefer_ns not in spaces:
        raise ValueError(
            f"{path}: reports of several namespaces {spaces}: choose with damn --ns NAME"
        )
    space = prefer_ns if len(spaces) > 1 and prefer_ns is not None else spaces[0]
    b = found[space]
    run = Run(path, space)
    by_name: dict[str, list[ArbiterReport]] = {}
    for _, rep in b["report"]:
        by_name.setdefault(rep.arbiter, []).append(rep)

    def kind(name: str) -> str | None:
        sp = next((r.space for r in by_name[name] if r.space is not None), None)
        return sp.kind if sp is not None and not by_name[name][0].axes else None

    turns = [n for n in sorted(by_name) if kind(n) == "curvature"]
    if turn is not None and turn not in by_name:
        raise ValueError(
            f"--arbiter {turn!r}: no reports of it in {path} (found {sorted(by_name)})"
        )
    run.turn = turn or (turns[0] if turns else None)
    if run.turn is None:
        raise ValueError(f"{path}: no turn arbiter's reports (over a curvature space)")
    run.speed = next((n for n in sorted(by_name) if kind(n) == "speed"), None)
    reps = sorted(by_name[run.turn], key=lambda r: (r.stamp_ns, r.seq))
    run.t0_ns = min(r.stamp_ns for rs in by_name.values() for r in rs)
    t0 = run.t0_ns
    run.reports = [((r.stamp_ns - t0) / NS, r) for r in reps]
    for stamp, st in sorted(b.get("state", []), key=lambda x: x[0]):
        run.poses.append(((stamp - t0) / NS, st.pose.x, st.pose.y, st.pose.theta))
    if not run.poses:  # no bridge recorded: the simulator's ground truth
        for stamp, ss in sorted(b.get("sim", []), key=lambda x: x[0]):
            run.poses.append(((stamp - t0) / NS, ss.pose.x, ss.pose.y, ss.pose.theta))
    last = -math.inf
    for stamp, scan in sorted(b.get("scan", []), key=lambda x: x[0]):
        if (stamp - t0) / NS - last >= SCAN_EVERY_S:
            last = (stamp - t0) / NS
            run.scan_points.append(scan_world(scan))
    if run.speed is not None:
        run.speeds = sorted(
            ((st - t0) / NS, m.speed) for st, m in b.get("speed", []) if m.source == run.speed
        )
    if b.get("sim"):
        run.scenario = b["sim"][-1][1].scenario
    return run


def _figure(**kw: Any) -> Any:
    with extra("viz", "the pictures of a run"):
        import matplotlib

        matplotlib.use("Agg")
        from matplotlib.figure import Figure
    return Figure(**kw)


def _scenario_shapes(ax: Axes, name: str | None) -> None:
    """The scenario's obstacles and goal, light, when the simulator named a known one."""
    if not name:
        return
    try:
        from damn.sim.world import load_scenario

        sc = load_scenario(name)
    except Exception:  # a recording of a scenario this installation does not have
        return
    from matplotlib.patches import Circle, Polygon

    style = {"facecolor": "0.85", "edgecolor": "0.6", "lw": 0.5, "zorder": 1}
    for c in sc.circles:
        ax.add_patch(Circle((c.x, c.y), c.radius, **style))
    for p in sc.polygons:
        ax.add_patch(Polygon(np.asarray(p.points), closed=True, **style))
    gx, gy = sc.goal
    ax.plot([gx], [gy], "*", color="tab:red", ms=13, label="goal", zorder=5)


def _modes(ax: Axes, run: Run) -> None:
    """Shade the time axis by the turn arbiter's mode; label each span."""
    spans: list[tuple[float, float, str]] = []
    for t, rep in run.reports:
        if spans and spans[-1][2] == rep.mode:
            spans[-1] = (spans[-1][0], t, rep.mode)
        else:
            spans.append((t, t, rep.mode))
    shades = ("0.97", "0.90")
    for i, (a, b, mode) in enumerate(spans):
        ax.axvspan(a, b, color=shades[i % 2], zorder=0)
        if b - a > 0.05 * max(1e-9, run.span[1] - run.span[0]):
            ax.text(
                a,
                1.0,
                f" {mode or '(configured)'}",
                transform=ax.get_xaxis_transform(),
                va="top",
                fontsize=7,
                color="0.35",
            )


def render_run_png(
    run: Run, path: str | os.PathLike[str], *, at: list[float] | None = None
) -> None:
    """The pictures of a run in one PNG (see the module doc). ``at`` are instants (s) whose
    cycles' vote curves are drawn; ValueError for an instant outside the run."""
    at = list(at or [])
    lo, hi = run.span
    for t in at:
        if not (math.isfinite(t) and lo <= t <= hi):
            raise ValueError(f"--at {t:g}: outside the run's cycles ({lo:.2f} .. {hi:.2f} s)")
    fig = _figure(figsize=(14, 13 + (3.4 if at else 0)), dpi=100)
    ratios = [1.5, 1, 1, 0.8] + ([1.3] if at else [])
    gs = fig.add_gridspec(len(ratios), 1, height_ratios=ratios)
    ax_map = fig.add_subplot(gs[0])
    ax_cmd = fig.add_subplot(gs[1])
    ax_con = fig.add_subplot(gs[2], sharex=ax_cmd)
    ax_spd = fig.add_subplot(gs[3], sharex=ax_cmd)

    # -- the map: scans, trajectory, instants
    _scenario_shapes(ax_map, run.scenario)
    if run.scan_points:
        pts = np.vstack(run.scan_points)
        ax_map.plot(
            pts[:, 0],
            pts[:, 1],
            ".",
            color="0.25",
            ms=1.2,
            alpha=0.5,
            label="scan returns",
            zorder=2,
        )
    if run.poses:
        p = np.asarray(run.poses)
        sc = ax_map.scatter(p[:, 1], p[:, 2], c=p[:, 0], s=3, cmap="viridis", zorder=3)
        fig.colorbar(sc, ax=ax_map, shrink=0.8, pad=0.01, label="t (s)")
        ax_map.plot([p[0, 1]], [p[0, 2]], "o", color="tab:green", ms=8, label="start", zorder=4)
        for t in at:
            i = min(len(p) - 1, int(np.searchsorted(p[:, 0], t)))
            ax_map.plot([p[i, 1]], [p[i, 2]], "D", color="tab:red", ms=6, zorder=5)
            ax_map.annotate(
                f"t={t:g}",
                (p[i, 1], p[i, 2]),
                xytext=(4, 4),
                textcoords="offset points",
                fontsize=8,
            )
    _fit(ax_map, run)
    ax_map.set_xlabel("x (m)")
    ax_map.set_ylabel("y (m)")
    ax_map.set_title(
        f"{run.path.name}: trajectory ({run.ns}{', ' + run.scenario if run.scenario else ''})"
    )
    ax_map.grid(alpha=0.3)
    ax_map.legend(loc="best", fontsize=8)

    # -- the command, the contributions, the speed
    ts = np.array([x for x, _ in run.reports])
    k = np.array([np.nan if r.command is None else r.command for _, r in run.reports])
    _modes(ax_cmd, run)
    ax_cmd.step(ts, k, where="post", color="k", lw=1.2, label=f"cmd/{run.turn}")
    ax_cmd.set_ylabel("curvature (1/m)")
    ax_cmd.set_title(f"turn arbiter '{run.turn}': the command, and who chose it")
    names = sorted({b.name for _, r in run.reports for b in r.behaviors})
    shares = {n: np.full(len(ts), np.nan) for n in names}
    for i, (_, r) in enumerate(run.reports):
        for n, c in contributions(r).items():
            shares[n][i] = c
    _modes(ax_con, run)
    for n in names:
        if np.any(np.isfinite(shares[n])):
            ax_con.plot(ts, shares[n], lw=1.0, label=n)
    ax_con.axhline(0, color="0.5", lw=0.6)
    ax_con.set_ylabel("contribution to the chosen option")
    ax_con.legend(fontsize=7, ncol=3, loc="lower left")
    if run.speeds:
        s = np.asarray(run.speeds)
        ax_spd.step(
            s[:, 0], s[:, 1], where="post", color="tab:blue", lw=1.2, label=f"cmd/{run.speed}"
        )
        ax_spd.legend(fontsize=7, loc="lower left")
    ax_spd.set_ylabel("speed (m/s)")
    ax_spd.set_xlabel("t (s)")
    for ax in (ax_cmd, ax_con, ax_spd):
        ax.grid(alpha=0.3)
        for x in at:
            ax.axvline(x, color="tab:red", lw=0.8, ls="--")

    # -- the cycles at the chosen instants
    if at:
        sub = gs[4].subgridspec(1, len(at))
        for j, x in enumerate(at):
            tr, rep = run.report_at(x)
            ax = fig.add_subplot(sub[0, j])
            _votes(
                ax, rep, f"t={x:g} s: cycle {rep.seq} at {tr:.2f} s ({rep.mode or 'configured'})"
            )
    fig.tight_layout()
    fig.savefig(os.fspath(path), format="png")


def _fit(ax: Axes, run: Run) -> None:
    """Equal axes around the trajectory and the returns near it (not the far walls)."""
    pts = [np.asarray([(x, y) for _, x, y, _ in run.poses]).reshape(-1, 2)]
    if run.scan_points:
        pts.append(np.vstack(run.scan_points))
    allp = np.vstack(pts)
    if allp.size == 0:
        return
    traj = pts[0] if pts[0].size else allp
    lo = np.minimum(traj.min(axis=0), np.percentile(allp, 2, axis=0)) - 2.0
    hi = np.maximum(traj.max(axis=0), np.percentile(allp, 98, axis=0)) + 2.0
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal", adjustable="box")


def _votes(ax: Axes, rep: ArbiterReport, title: str) -> None:
    ks = options(rep)
    for b in rep.behaviors:
        if not b.votes or ks.size == 0:
            continue
        style = "-" if b.status == "valid" else ":"
        ax.plot(ks, unpack_f32(b.votes), style, lw=1.0, label=f"{b.name} w={b.weight:g} {b.status}")
    if rep.smoothed and ks.size:
        ax.plot(ks, unpack_f32(rep.smoothed), "k-", lw=2.2, label="fused")
    if rep.command is not None:
        ax.axvline(rep.command, color="tab:red", lw=1.4, label=f"command {rep.command:+.3f}")
    ax.set_ylim(-1.05, 1.05)
    ax.set_xlabel("curvature (1/m, + left)")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=6, loc="lower left")


def render_rearbitration_png(result: Rearbitration, path: str | os.PathLike[str]) -> None:
    """Recorded against re-decided commands over time, one panel per command key
    (``cmd/drive`` repeats the turn and speed commands and is left out)."""
    outs = [o for o in result.outputs.values() if o.t_s and not o.key.endswith("/drive")]
    fig = _figure(figsize=(12, 3.2 * max(1, len(outs)) + 0.6), dpi=100)
    axes = fig.subplots(max(1, len(outs)), 1, squeeze=False, sharex=True)[:, 0]
    what = (
        ", ".join(f"{a}.{k}={v}" for a, kv in result.overrides.items() for k, v in _flat(kv))
        or "as recorded"
    )
    strategies = {g.strategy for g in result.groups if g.strategy != g.recorded_strategy}
    if strategies:
        what += f"; strategy {', '.join(sorted(strategies))}"
    for ax, o in zip(axes, outs, strict=False):
        t = np.asarray(o.t_s)
        rec = np.array([np.nan if v is None else v for v in o.recorded])
        new = np.array([np.nan if v is None else v for v in o.redecided])
        ax.step(t, rec, where="post", color="k", lw=1.4, label="recorded")
        ax.step(t, new, where="post", color="tab:orange", lw=1.2, ls="--", label="re-decided")
        ax.set_ylabel(f"{o.key} {o.value}")
        ax.set_title(
            f"{o.key}: {o.identical}/{o.compared} cycles bit-identical, {o.changed} with another {o.value}",
            fontsize=9,
        )
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="lower left")
    axes[-1].set_xlabel("t (s)")
    fig.suptitle(f"{result.path.name}: recorded vs re-decided ({what})")
    fig.tight_layout()
    fig.savefig(os.fspath(path), format="png")


def _flat(d: dict[str, Any], prefix: str = "") -> list[tuple[str, Any]]:
    out: list[tuple[str, Any]] = []
    for k, v in d.items():
        if isinstance(v, dict):
            out += _flat(v, f"{prefix}{k}.")
        else:
            out.append((f"{prefix}{k}", v))
    return out
