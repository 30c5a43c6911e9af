"""``damn demo``: the simulated mission, every piece a process over Zenoh (layer 6).

The demo is an ordinary deployment (``deployments/demo.toml``) started by the
supervisor, plus a mission monitor that watches the simulator's ground truth
and the arbiters' reports: live progress while it runs, then a summary, a
trajectory picture, a vote plot and a summary JSON.
"""

from __future__ import annotations

import asyncio
import json
import math
import sys
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from damn.clock import NS
from damn.deploy import (
    Deployment,
    DeploymentError,
    add_project_paths,
    check_wiring,
    parse_deployment,
    project_root,
)
from damn.deploy.supervisor import Supervisor
from damn.extras import extra
from damn.messages import ArbiterReport, ModeState, SimStatus, unpack_f32
from damn.sim.world import load_scenario

ROAD_ENTRIES = (":FollowRoad", ":RoadUtility")
"""Entries (suffixes of ``module:Class``) that follow a road: disabled without one."""


def build_demo_deployment(
    path: Path,
    *,
    scenario: str,
    seed: int,
    speedup: float,
    strategy: str | None = None,
    namespace: str | None = None,
    group: str | None = None,
) -> Deployment:
    """The deployment of a mission template aimed at ``scenario``, checked: what
    ``damn demo`` starts and ``damn bench nav`` runs in lockstep (one way for both).

    The template's ``[vars]`` ``scenario``, ``goal``, ``seed``, ``speedup`` and
    ``strategy`` (turn arbitration: ``fusion``, ``priority`` or ``average``) are
    overridden; where the scenario has no road, road following is disabled and
    dropped from ``[modes]`` (its weights and exclusive groups). ``namespace``
    replaces the file's; ``group`` runs every node in that one group process.
    Raises :class:`~damn.sim.ScenarioError` for an unknown or bad scenario and
    :class:`~damn.deploy.DeploymentError` when the result does not wire up.
    """
    data = tomllib.loads(path.read_text())
    sc = load_scenario(scenario)
    overrides: dict[str, Any] = {
        "scenario": scenario,
        "goal": [float(sc.goal[0]), float(sc.goal[1])],
        "seed": seed,
        "speedup": speedup,
    }
    if strategy is not None:
        overrides["strategy"] = strategy
    if sc.road is None:
        dropped = set()
        for proc in data.get("process", []):
            if str(proc.get("entry", "")).endswith(ROAD_ENTRIES):
                proc["enabled"] = False  # nothing to follow in this scenario
                dropped.add(str(proc.get("name")))
        if isinstance(data.get("modes"), dict):
            data["modes"] = without_behaviors(data["modes"], dropped)
    dep = parse_deployment(data, str(path), overrides)
    if namespace is not None:
        dep = dep.with_namespace(namespace)
    if group is not None:
        dep = dep.grouped(group)
    add_project_paths(path)
    problems = check_wiring(dep, project_root(path))
    if problems:
        raise DeploymentError(
            f"{path} aimed at {scenario!r} does not wire up:\n  " + "\n  ".join(problems)
        )
    return dep


def without_behaviors(modes: dict[str, Any], names: set[str]) -> dict[str, Any]:
    """A ``[modes]`` table (TOML data) without the behaviors ``names``: their weights
    leave every mode's table, and they leave the exclusive groups (a group left with
    fewer than two members constrains nothing and goes)."""
    out = dict(modes)
    if isinstance(modes.get("table"), dict):
        out["table"] = {
            mode: {
                arbiter: {b: w for b, w in weights.items() if b not in names}
                if isinstance(weights, dict)
                else weights
                for arbiter, weights in arbiters.items()
            }
            if isinstance(arbiters, dict)
            else arbiters
            for mode, arbiters in modes["table"].items()
        }
    if isinstance(modes.get("exclusive"), list):
        groups = [
            [b for b in g if b not in names] if isinstance(g, list) else g
            for g in modes["exclusive"]
        ]
        out["exclusive"] = [g for g in groups if not isinstance(g, list) or len(g) > 1]
    return out


def demo_out_dir(namespace: str | None) -> Path:
    """Where ``damn demo`` writes its pictures, summary and logs: ``out/demo``, or
    ``out/<namespace>`` for a namespace given (``--ns``), so side-by-side runs keep apart."""
    return Path("out") / (namespace or "demo")


STUCK_S = 3.0
"""A mission ends when the vehicle stays in contact with an obstacle this long (s)."""


@dataclass
class MissionLog:
    """What the monitor saw."""

    statuses: list[SimStatus] = field(default_factory=list)
    turn_reports: int = 0
    cycles_without_command: int = 0
    last_turn: ArbiterReport | None = None
    last_speed: ArbiterReport | None = None
    curvatures: list[float] = field(default_factory=list)
    modes: list[str] = field(default_factory=list)  # the mode manager's, in the order seen


class MissionMonitor:
    """Follows a running mission and decides when it is over."""

    def __init__(self, sup: Supervisor | None, *, time_limit_s: float, out: TextIO | None) -> None:
        self.sup = sup
        self.time_limit_s = time_limit_s
        self.out = out
        self.log = MissionLog()
        self.t0_ns: int | None = None
        self._stuck_since: float | None = None  # simulated time contact began (s)

    async def run(self) -> str:
        """Until the goal is reached, time runs out, or a process fails; returns why."""
        assert self.sup is not None
        assert self.sup.bus is not None
        t = self.sup.topics
        status_sub = self.sup.bus.subscribe(t.sim_status, SimStatus, capacity=10_000)
        turn_sub = self.sup.bus.subscribe(t.report("turn"), ArbiterReport, capacity=10_000)
        speed_sub = self.sup.bus.subscribe(t.report("speed"), ArbiterReport, delivery="latest")
        mode_sub = self.sup.bus.subscribe(t.mode, ModeState, capacity=1000)
        last_print = 0.0
        wall_start = time.monotonic()
        while True:
            await asyncio.sleep(0.05)
            for _, st in status_sub.drain():
                self.take_status(st)
            for _, rep in turn_sub.drain():
                self.take_report(rep)
            for _, rep in speed_sub.drain():
                self.log.last_speed = rep
            for _, ms in mode_sub.drain():
                self.take_mode(ms)
            failed = [c.spec.name for c in self.sup.children.values() if c.state == "failed"]
            if failed:
                return f"process failed: {', '.join(failed)}"
            if not self.log.statuses:
                if time.monotonic() - wall_start > 60:
                    return "no simulator status within 60 s"
                continue
            st = self.log.statuses[-1]
            if time.monotonic() - last_print >= 1.0:
                last_print = time.monotonic()
                self.progress(st, self.elapsed(st))
            reason = self.verdict()
            if reason is not None:
                return reason

    def take_status(self, st: SimStatus) -> None:
        """Record one simulator status (ground truth)."""
        if self.t0_ns is None:
            self.t0_ns = st.stamp_ns
        self.log.statuses.append(st)
        sim_t = self.elapsed(st)
        if st.in_collision:
            self._stuck_since = self._stuck_since if self._stuck_since is not None else sim_t
        else:
            self._stuck_since = None

    def take_mode(self, ms: ModeState) -> None:
        """Record the mode manager's mode (it repeats it every second)."""
        if not self.log.modes or self.log.modes[-1] != ms.mode:
            self.log.modes.append(ms.mode)
            if self.out is not None and len(self.log.modes) > 1:
                print(f"mode -> {ms.mode}", file=self.out, flush=True)

    def take_report(self, rep: ArbiterReport) -> None:
        """Record one turn-arbiter report."""
        self.log.turn_reports += 1
        if rep.command is None:
            self.log.cycles_without_command += 1
        else:
            self.log.curvatures.append(rep.command)
        self.log.last_turn = rep

    def verdict(self) -> str | None:
        """Why the mission is over (goal, stuck in a collision, time), or None."""
        if not self.log.statuses:
            return None
        st = self.log.statuses[-1]
        sim_t = self.elapsed(st)
        if st.goal_reached:
            return "goal reached"
        if self._stuck_since is not None and sim_t - self._stuck_since > STUCK_S:
            return "collision (stuck in contact)"
        if sim_t > self.time_limit_s:
            return f"time limit ({self.time_limit_s:.0f} s simulated)"
        return None

    def elapsed(self, st: SimStatus) -> float:
        return (st.stamp_ns - (self.t0_ns or st.stamp_ns)) / NS

    def contributing(self) -> str:
        rep = self.log.last_turn
        if rep is None:
            return "-"
        parts = []
        for b in rep.behaviors:
            mark = "" if b.status == "valid" else f"({b.status})"
            parts.append(f"{b.name}{mark}")
        return " ".join(parts) or "-"

    def progress(self, st: SimStatus, sim_t: float) -> None:
        if self.out is None:
            return
        rep = self.log.last_turn
        cmd = f"{rep.command:+.3f}" if rep is not None and rep.command is not None else "  none"
        print(
            f"t={sim_t:6.1f}s  to goal {st.distance_to_goal:6.1f} m  v={st.speed:4.2f} m/s  "
            f"k={cmd} 1/m  clearance {st.clearance:5.2f} m  collisions {st.collisions}  "
            f"| {self.contributing()}",
            file=self.out,
            flush=True,
        )


def steering_smoothness(curvatures: list[float]) -> dict[str, float]:
    """Sign flips of the commanded curvature and its mean absolute jerk (change per cycle)."""
    k = np.asarray(curvatures, dtype=float)
    if k.size < 3:
        return {"sign_flips": 0.0, "mean_abs_dk": 0.0}
    signs = np.sign(k[np.abs(k) > 1e-3])
    flips = float(np.count_nonzero(np.diff(signs))) if signs.size > 1 else 0.0
    return {"sign_flips": flips, "mean_abs_dk": float(np.mean(np.abs(np.diff(k))))}


def summarize(
    monitor: MissionMonitor,
    reason: str,
    scenario: str,
    wall_s: float,
    recovery_mode: str | None = None,
) -> dict[str, Any]:
    log = monitor.log
    last = log.statuses[-1] if log.statuses else None
    traj = [(s.pose.x, s.pose.y) for s in log.statuses]
    length = float(np.sum(np.hypot(*np.diff(np.asarray(traj), axis=0).T))) if len(traj) > 1 else 0.0
    sc = load_scenario(scenario)
    straight = math.hypot(sc.goal[0] - sc.start.x, sc.goal[1] - sc.start.y)
    return {
        "scenario": scenario,
        "reason": reason,
        "reached_goal": bool(last.goal_reached) if last else False,
        "collisions": last.collisions if last else 0,
        "min_clearance_m": round(last.min_clearance, 3) if last else None,
        "duration_s": round(monitor.elapsed(last), 2) if last else None,
        "wall_s": round(wall_s, 2),
        "distance_to_goal_m": round(last.distance_to_goal, 2) if last else None,
        "path_length_m": round(length, 2),
        "path_ratio": round(length / straight, 3) if straight > 0 else None,
        "turn_cycles": log.turn_reports,
        "cycles_without_command": log.cycles_without_command,
        "real_time_factor": last.real_time_factor if last else 0.0,
        "sim_held_s": last.held_s if last else 0.0,
        "modes": log.modes,
        "recoveries": sum(m == recovery_mode for m in log.modes) if recovery_mode else 0,
        **steering_smoothness(log.curvatures),
        **coverage(last),
    }


def coverage(last: SimStatus | None) -> dict[str, Any]:
    """The camera's coverage (simulator ground truth): per camera (``head``: the
    field-of-regard arbiter's; ``forward``: fixed forward; ``sweep``: fixed sweep), the
    fraction of the route seen before the vehicle got there, the mean distance at
    which the obstacles were first seen, and the ground area seen."""
    if last is None or not last.route_seen:
        return {}
    return {
        "route_seen": dict(last.route_seen),
        "obstacles_seen_at_m": dict(last.obstacles_seen_at_m),
        "area_seen_m2": dict(last.area_seen_m2),
    }


def head_footprints(
    dep: Deployment, statuses: list[SimStatus], every_s: float = 2.0
) -> list[np.ndarray]:
    """World footprints of the simulated head, one every ``every_s`` of the run."""
    from damn.sim.head import world_footprint
    from damn.sim.node import head_model

    sim = next((p for p in dep.process if p.entry.endswith(":SimNode")), None)
    if sim is None or not sim.params.get("head"):
        return []
    model = head_model(sim.params["head"])
    out, last_t = [], -math.inf
    for st in statuses:
        t = st.stamp_ns / NS
        if st.head_pan is None or st.head_tilt is None or t - last_t < every_s:
            continue
        last_t = t
        p = st.pose
        out.append(world_footprint(model, st.head_pan, st.head_tilt, p.x, p.y, p.theta))
    return out


def render_votes_png(report: ArbiterReport, path: Path) -> None:
    """One turn-arbiter cycle as a picture: each behavior's votes, the fused curve, the choice."""
    with extra("viz", "the demo's pictures"):
        import matplotlib

        matplotlib.use("Agg")
        from matplotlib.figure import Figure

    assert report.space is not None
    ks = np.linspace(report.space.lo, report.space.hi, report.space.n)
    fig = Figure(figsize=(8, 4.5), dpi=110)
    ax = fig.subplots()
    for b in report.behaviors:
        if not b.votes:
            continue
        style = "-" if b.status == "valid" else ":"
        ax.plot(ks, unpack_f32(b.votes), style, label=f"{b.name} (w={b.weight:g}, {b.status})")
    if report.smoothed:
        ax.plot(ks, unpack_f32(report.smoothed), "k-", lw=2.5, label="fused (smoothed)")
    if report.command is not None:
        ax.axvline(report.command, color="r", lw=1.5, label=f"command {report.command:+.3f} 1/m")
    ax.set_xlabel("curvature (1/m, + = left)")
    ax.set_ylabel("vote")
    ax.set_ylim(-1.05, 1.05)
    ax.set_title(f"turn arbiter, cycle {report.seq} ({report.strategy})")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    fig.savefig(str(path))


async def run_demo(
    template: Path,
    *,
    scenario: str = "default",
    seed: int = 0,
    speedup: float = 4.0,
    strategy: str | None = None,
    out_dir: Path = Path("out/demo"),
    echo_logs: bool = False,
    out: TextIO | None = sys.stdout,
    time_limit_s: float | None = None,
    group: str | None = None,
    namespace: str | None = None,
) -> dict[str, Any]:
    """Run the mission to its end; write the PNGs and summary.json; return the summary.
    ``group``: every process runs as a node of that one group process; ``namespace``
    replaces the template's (two missions side by side on one machine)."""
    dep = build_demo_deployment(
        template,
        scenario=scenario,
        seed=seed,
        speedup=speedup,
        strategy=strategy,
        namespace=namespace,
        group=group,
    )
    sc = load_scenario(scenario)
    out_dir.mkdir(parents=True, exist_ok=True)  # noqa: ASYNC240  start-up, before the mission runs: one local mkdir
    sup = Supervisor(
        dep,
        log_dir=out_dir / "logs",
        echo=out if echo_logs else None,
        root=template.resolve().parent.parent,  # noqa: ASYNC240  start-up, before the mission runs: one local path resolved
    )
    wall0 = time.monotonic()
    if out is not None:
        print(
            f"damn demo: scenario {sc.name!r} (goal {sc.goal[0]:.0f},{sc.goal[1]:.0f}), seed {seed}, "
            f"{speedup:g}x real time; {len(dep.process)} "
            f"{'nodes in one process' if group else 'processes'} over Zenoh on loopback",
            file=out,
            flush=True,
        )
    await sup.start()
    monitor = MissionMonitor(sup, time_limit_s=time_limit_s or sc.time_limit, out=out)
    try:
        reason = await monitor.run()
    finally:
        await sup.shutdown()
    recovery = dep.modes.recovery.mode if dep.modes and dep.modes.recovery else None
    summary = summarize(monitor, reason, scenario, time.monotonic() - wall0, recovery)
    traj = np.asarray([(s.pose.x, s.pose.y) for s in monitor.log.statuses]).reshape(-1, 2)
    from damn.sim.render import render_trajectory_png

    png = out_dir / "trajectory.png"
    render_trajectory_png(
        sc,
        traj,
        png,
        title=f"damn demo: {sc.name} ({reason})",
        footprints=head_footprints(dep, monitor.log.statuses),
    )
    summary["trajectory_png"] = str(png)
    if monitor.log.last_turn is not None and monitor.log.last_turn.space is not None:
        votes_png = out_dir / "votes.png"
        render_votes_png(monitor.log.last_turn, votes_png)
        summary["votes_png"] = str(votes_png)
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    summary["summary_json"] = str(out_dir / "summary.json")
    return summary
