"""Navigation benchmark: the demo mission, many seeded runs, in one process, in lockstep.

``damn demo`` runs every piece of a mission as its own process over Zenoh. For a
benchmark of many seeded runs that is slow and not repeatable (processes start in
any order, messages race). :func:`run_lockstep` runs the *same components* in one
process on one simulated clock instead:

- the mission template is read with :func:`damn.demo.build_demo_deployment`, the one
  function ``damn demo`` builds its deployment with (``[vars]``, the strategy override,
  FollowRoad disabled and dropped from ``[modes]`` without a road, the wiring checked);
- every process is instantiated from the deployment with :func:`damn.node.make_node`
  and its own parameters: the simulator (:class:`damn.sim.node.SimNode`, its
  :class:`~damn.sim.world.World`), the vehicle bridge (its watchdog, limits and
  rate limits, with its ``sim`` driver), the arbiter (:class:`~damn.arbiter.ArbiterNode`
  and its :class:`~damn.arbiter.TurnCore` / :class:`~damn.arbiter.SpeedCore`) and the
  behaviors (their ``vote``, called by the runtime's own ``step``, which stamps the
  :class:`~damn.messages.VoteHeader`);
- the nodes run on :class:`damn.testing.Lockstep`: each on its own in-memory session
  (the same encoded messages on the same keys as the processes, decoded and checked by
  the same code), all on one :class:`~damn.clock.ManualClock`; each node's own
  ``setup`` runs and its reader tasks keep running, and the lockstep loop calls what
  the node's rate loops would call (``VehicleBridge.cycle``, ``Behavior.step``,
  ``ArbiterNode.cycle``) and steps the simulator as ``SimNode.run`` does, letting every
  message be delivered after each call;
- the run is scored by :func:`damn.demo.summarize` from the simulator's
  :class:`~damn.messages.SimStatus` messages, as the demo's monitor scores it.

What differs from the process-based demo: no network latency, no asynchrony. Every
node runs exactly when its rate is due on the simulated clock, all rate loops start in
phase at t = 0 (a rate above 1 / dt runs once per step), and within one instant the
order is fixed (bridge, behaviors in deployment order, arbiter, then the simulator
steps). A drive command therefore reaches the simulator at the bridge's next cycle (up
to 1 / bridge rate later), never sooner and never later. Results are deterministic for
a given scenario and seed. Mode managers and other process kinds are not supported.

CAMERA: the camera head's chain (the field-of-regard arbiter, the behaviors voting
for it, the pan-tilt bridge, the simulator's head) does not steer the vehicle, so it is
left out: the benchmark runs the drive arbiter, its behaviors and the vehicle bridge,
and its results are those of the same mission without a camera.

:func:`run_suite` runs a list of scenarios under several arbitration strategies and
writes ``results.json``, a Markdown table and PNG plots; :func:`bench_nav` is what
``damn bench nav`` (and ``python -m benchmarks.navbench``) calls.
"""

from __future__ import annotations

import asyncio
import json
import math
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from damn.arbiters import ArbiterNode
from damn.arbiters.path import PathCore
from damn.behavior import Behavior
from damn.bridge import VehicleBridge
from damn.clock import NS, ManualClock
from damn.demo import MissionMonitor, build_demo_deployment, summarize
from damn.deploy import Deployment, ProcessSpec, add_project_paths
from damn.messages import ArbiterReport, ModeState, SimStatus
from damn.modes import ModeManager
from damn.node import Node, make_node
from damn.pantilt import PanTiltBridge
from damn.sim.generate import HARD_KINDS
from damn.sim.node import SimNode
from damn.sim.world import SCENARIO_KINDS, Scenario, load_scenario
from damn.testing import Lockstep

__all__ = [
    "STRATEGIES",
    "RunConfig",
    "bench_nav",
    "default_scenarios",
    "main",
    "quick_scenarios",
    "run_lockstep",
    "run_suite",
]

STRATEGIES: tuple[str, ...] = ("fusion", "priority", "average")
#: Simulated time of the first instant (ns): an ordinary date, like the simulator's epoch.
EPOCH_NS = 1_700_000_000 * NS


# =============================================================================== nodes


def _with_interpolate(params: dict[str, Any], interpolate: bool) -> dict[str, Any]:
    out = dict(params)
    turn = out.get("turn")
    if turn is None:
        turn = {}
    elif not isinstance(turn, dict):
        raise ValueError("the arbiter's turn config must be a table to override interpolate")
    out["turn"] = {**turn, "interpolate": bool(interpolate)}
    return out


def _nodes(
    dep: Deployment,
    interpolate: bool | None,
    dt: float,
    disable: Sequence[str] = (),
    params: Mapping[str, Mapping[str, Any]] | None = None,
) -> tuple[SimNode, VehicleBridge, ArbiterNode, list[Behavior[Any]], ModeManager | None]:
    names = {p.name for p in dep.process}
    unknown = (set(disable) | set(params or {})) - names
    if unknown:
        raise ValueError(f"{dep.name}: no process named {sorted(unknown)}")
    sim: SimNode | None = None
    bridge: VehicleBridge | None = None
    arbiter: ArbiterNode | None = None
    modes: ModeManager | None = None
    behaviors: list[Behavior[Any]] = []
    for spec in dep.process:
        if not spec.enabled or spec.name in disable:
            continue
        node = _make(dep, spec, interpolate, dt, (params or {}).get(spec.name, {}))
        if isinstance(node, SimNode):
            sim = _only(sim, node, "simulator")
        elif isinstance(node, VehicleBridge):
            bridge = _only(bridge, node, "vehicle bridge")
        elif isinstance(node, PanTiltBridge) or (
            isinstance(node, ArbiterNode) and not _drives(node)
        ):
            continue  # the camera head's chain does not steer (see CAMERA below)
        elif isinstance(node, ArbiterNode):
            arbiter = _only(arbiter, node, "arbiter")
        elif isinstance(node, Behavior):
            behaviors.append(node)
        elif isinstance(node, ModeManager):
            modes = _only(modes, node, "mode manager")
        else:
            raise ValueError(
                f"process {spec.name!r} ({spec.entry}) is a {node.role}; the lockstep runner "
                "runs a simulator, a bridge, one arbiter, a mode manager and behaviors only"
            )
    if sim is None or bridge is None or arbiter is None:
        raise ValueError(f"{dep.name}: needs a simulator, a vehicle bridge and an arbiter")
    mine = {s.arbiter for s in arbiter.stores}
    behaviors = [b for b in behaviors if b.arbiter in mine]  # the others vote elsewhere
    if not any(p.key == arbiter.topics.cmd("drive") for p in arbiter.wiring().publishes):
        raise ValueError(f"arbiter {arbiter.name!r} must publish cmd/drive (it feeds the bridge)")
    if arbiter.on_arrival:
        raise ValueError(f"arbiter {arbiter.name!r}: on_arrival cycling is not modelled")
    return sim, bridge, arbiter, behaviors, modes


def _drives(node: ArbiterNode) -> bool:
    return any(p.key == node.topics.cmd("drive") for p in node.wiring().publishes)


def _only(prev: Any, node: Node, what: str) -> Any:
    if prev is not None:
        raise ValueError(f"more than one {what} ({prev.name!r}, {node.name!r})")
    return node


def _make(
    dep: Deployment,
    spec: ProcessSpec,
    interpolate: bool | None,
    dt: float,
    extra: Mapping[str, Any],
) -> Node:
    params: dict[str, Any] = {"ns": dep.namespace, **spec.params, **extra}
    cls = _entry_class(spec.entry)
    if issubclass(cls, SimNode):
        params["dt"] = dt
        params["head"] = None  # CAMERA: the head and its coverage are not modelled here
    elif issubclass(cls, ArbiterNode) and interpolate is not None:
        params = _with_interpolate(params, interpolate)
    return make_node(spec.entry, spec.name, params)


def _entry_class(entry: str) -> type:
    from damn.node import load_entry

    cls = load_entry(entry)
    if not isinstance(cls, type):
        raise ValueError(f"{entry!r} is not a class")
    return cls


# =============================================================================== one run


@dataclass(frozen=True)
class RunConfig:
    """One benchmark run."""

    scenario: str
    strategy: str
    interpolate: bool
    seed: int = 0
    phase_seed: int | None = None


def run_lockstep(
    deployment_path: str | Path,
    *,
    scenario: str,
    seed: int,
    strategy: str,
    interpolate: bool,
    time_limit_s: float | None = None,
    dt: float = 0.02,
    disable: Sequence[str] = (),
    phase_seed: int | None = None,
    params: Mapping[str, Mapping[str, Any]] | None = None,
) -> dict[str, Any]:
    """Run the mission of ``deployment_path`` on ``scenario`` to its end, in lockstep.

    Ends like the demo's monitor: goal reached, stuck in contact for more than 3 s, or
    the time limit (``time_limit_s``, default the scenario's) of simulated time.
    ``disable`` names processes of the deployment not to run, and ``params`` overrides
    some parameters of some processes (``{"planner": {"rate_hz": 2.0}}``): ablations.

    By default every node's rate loop starts at t = 0. With ``phase_seed`` each loop
    (bridge, behaviors, arbiter) starts instead at a random whole number of steps within
    its first period, drawn from ``numpy.random.default_rng(phase_seed)``: processes of
    the real system start at arbitrary times, and which vote reaches which arbiter
    cycle, and which command which bridge cycle, depends on these phases. Still
    deterministic for a given ``phase_seed``.

    Returns
    :func:`damn.demo.summarize`'s fields plus ``trajectory`` (``[[x, y], ...]`` at the
    simulator's status rate), ``strategy``, ``interpolate``, ``seed``, ``deployment``
    and lockstep counters.
    """
    if strategy not in (*STRATEGIES, "path"):
        raise ValueError(f"strategy must be one of {(*STRATEGIES, 'path')}, got {strategy!r}")
    path = Path(deployment_path)
    add_project_paths(path)
    sc = load_scenario(scenario)
    limit = time_limit_s if time_limit_s is not None else sc.time_limit
    wall0 = time.monotonic()
    # "path": the deployment's path arbiter (maximum expected utility) has no strategy.
    turn_strategy = None if strategy == "path" else strategy
    dep = build_demo_deployment(
        path, scenario=scenario, seed=seed, speedup=1.0, strategy=turn_strategy
    )
    sim, bridge, arbiter, behaviors, modes = _nodes(dep, interpolate, dt, disable, params)
    if (strategy == "path") != any(isinstance(c, PathCore) for c in arbiter.cores):
        raise ValueError(f"strategy {strategy!r} does not match {path.name}'s arbiter")

    async def go() -> tuple[_Outcome, int]:
        async with Lockstep(ManualClock(EPOCH_NS)) as ls:
            outcome = await _run(sim, bridge, arbiter, behaviors, modes, ls, limit, phase_seed)
            bad = sum(sum(n.stats.decode_errors.values()) for n in ls.nodes)
            return outcome, bad

    # The lockstep runner needs asyncio's own loop (it watches its ready queue).
    with asyncio.Runner(loop_factory=asyncio.SelectorEventLoop) as runner:
        monitor, bad_messages = runner.run(go())
    reason = monitor.reason
    recovery = dep.modes.recovery.mode if dep.modes and dep.modes.recovery else None
    summary = summarize(monitor.monitor, reason, scenario, time.monotonic() - wall0, recovery)
    statuses = monitor.monitor.log.statuses
    summary.update(
        outcome=_classify(summary, reason, statuses),
        strategy=strategy,
        interpolate=bool(interpolate),
        seed=seed,
        deployment=str(deployment_path),
        disabled=sorted(disable),
        overrides={k: dict(v) for k, v in (params or {}).items()},
        phase_seed=phase_seed,
        scenario_name=sc.name,
        runner="lockstep",
        sim_time_s=round(sim.world.t, 3),
        watchdog_stops=bridge.counters.stops_by_watchdog,
        bad_messages=bad_messages,
        trajectory=[[round(s.pose.x, 3), round(s.pose.y, 3)] for s in monitor.monitor.log.statuses],
    )
    return summary


#: A run that ran out of time having moved less than this (m) over its last
#: ``STALL_WINDOW_S`` is ``stalled`` (stopped in front of something), else ``wandering``.
STALL_DISTANCE_M = 0.5
STALL_WINDOW_S = 10.0


def _classify(summary: dict[str, Any], reason: str, statuses: Sequence[SimStatus]) -> str:
    """``goal``, ``collision`` (stuck in contact), ``stalled`` or ``wandering``."""
    if summary["reached_goal"]:
        return "goal"
    if reason.startswith("collision"):
        return "collision"
    if not statuses:
        return "stalled"
    t_end = statuses[-1].stamp_ns
    recent = [s for s in statuses if t_end - s.stamp_ns <= STALL_WINDOW_S * NS]
    moved = recent[-1].distance_travelled - recent[0].distance_travelled
    return "stalled" if moved < STALL_DISTANCE_M else "wandering"


@dataclass
class _Outcome:
    monitor: MissionMonitor
    reason: str


async def _run(
    sim: SimNode,
    bridge: VehicleBridge,
    arbiter: ArbiterNode,
    behaviors: list[Behavior[Any]],
    modes: ModeManager | None,
    ls: Lockstep,
    limit_s: float,
    phase_seed: int | None = None,
) -> _Outcome:
    # --- every node brought up on the lockstep runner: its own session and setup
    for node in (sim, bridge, arbiter, *behaviors, *([modes] if modes else [])):
        await ls.add(node)
    sim.epoch_ns = EPOCH_NS  # deterministic stamps (the process takes the wall clock)
    t = sim.topics
    bus = ls.bus()
    status_sub = bus.subscribe(t.sim_status, SimStatus, capacity=1 << 20)
    report_sub = bus.subscribe(t.report(arbiter.stores[0].arbiter), ArbiterReport, capacity=1 << 20)
    mode_sub = bus.subscribe(t.mode, ModeState, capacity=1 << 16)

    step_ns = round(sim.dt * NS)
    rng = np.random.default_rng(phase_seed) if phase_seed is not None else None

    def offset(hz: float) -> int:
        period = int(NS / hz)
        return int(rng.integers(0, max(1, period // step_ns))) * step_ns if rng is not None else 0

    # What the nodes' run loops call, in this order within an instant: the bridge, the
    # behaviors, the arbiter (whose drive command the bridge's reader takes at once).
    ls.every(bridge.rate_hz, bridge.cycle, offset_ns=offset(bridge.rate_hz))
    for b in behaviors:
        ls.every(b.rate_hz, b.step, offset_ns=offset(b.rate_hz))
    ls.every(arbiter.rate_hz, arbiter.cycle, offset_ns=offset(arbiter.rate_hz))
    if modes is not None:  # ModeManager.run: the tables at once, then its two loops
        modes.publish()
        ls.every(modes.publish_hz, modes.publish)
        if modes.watching:
            ls.every(modes.watch_hz, modes.watch_tick, offset_ns=offset(modes.watch_hz))

    monitor = MissionMonitor(None, time_limit_s=limit_s, out=None)
    # The simulator's run loop (damn.sim.node.SimNode.run), one step per instant.
    while True:
        await ls.run_due()
        status_due = await ls.call(sim.tick)  # the simulator's own step (SimNode.tick)
        ls.clock.set(sim.sim_ns())
        if not status_due:
            continue
        # --- the demo's mission monitor, on every status
        for _, rep in report_sub.drain():
            monitor.take_report(rep)
        for _, st in status_sub.drain():
            monitor.take_status(st)
        for _, ms in mode_sub.drain():
            monitor.take_mode(ms)
        reason = monitor.verdict()
        if reason is not None:
            return _Outcome(monitor, reason)


# =============================================================================== suites


def default_scenarios() -> list[str]:
    """4 seeds of every generated kind, plus the bundled ``default`` and ``average_trap``."""
    return [f"gen:{kind}:{seed}" for kind in SCENARIO_KINDS for seed in range(4)] + [
        "default",
        "average_trap",
    ]


def hard_scenarios() -> list[str]:
    """5 seeds of each harder kind (:data:`~damn.sim.generate.HARD_KINDS`): dead ends and
    gaps a 2 m turning radius reaches only by reversing."""
    return [f"gen:{kind}:{seed}" for kind in HARD_KINDS for seed in range(5)]


def quick_scenarios() -> list[str]:
    """One seed of every generated kind, plus ``default`` and ``average_trap``."""
    return [f"gen:{kind}:0" for kind in SCENARIO_KINDS] + ["default", "average_trap"]


def _kind(spec: str) -> str:
    return spec.split(":")[1] if spec.startswith("gen:") else spec


def _configs(
    scenarios: Sequence[str],
    strategies: Sequence[str],
    interpolate: Sequence[bool],
    seed: int,
    phase_seeds: Sequence[int | None] = (None,),
) -> list[RunConfig]:
    """Every scenario x strategy x interpolation; ``interpolate`` only changes ``fusion``
    (priority and average pick a bin or average preferred bins), so the other strategies
    run once, with the first value."""
    out: list[RunConfig] = []
    for sc in scenarios:
        for strategy in strategies:
            values = list(interpolate) if strategy == "fusion" else list(interpolate)[:1]
            for interp in values:
                for ps in phase_seeds:
                    out.append(RunConfig(sc, strategy, interp, seed, ps))
    return out


def config_label(
    strategy: str,
    interpolate: bool,
    disabled: Sequence[str] = (),
    overrides: Mapping[str, Mapping[str, Any]] | None = None,
) -> str:
    """A row label: ``fusion`` / ``fusion (no interp.)`` / ``priority`` / ``average``,
    with ``w/o NAME`` for disabled processes and ``NAME.PARAM=VALUE`` for overrides."""
    label = strategy
    if strategy == "fusion" and not interpolate:
        label = "fusion (no interp.)"
    if disabled:
        label += " w/o " + "+".join(disabled)
    for name, kv in (overrides or {}).items():
        label += "".join(f", {name}.{k}={v}" for k, v in kv.items())
    return label


def _label(r: dict[str, Any]) -> str:
    return config_label(r["strategy"], r["interpolate"], r.get("disabled", ()), r.get("overrides"))


def run_suite(
    deployment_path: str | Path,
    scenarios: list[str],
    strategies: Sequence[str] = STRATEGIES,
    interpolate: Sequence[bool] = (True, False),
    out_dir: str | Path = Path("out/navbench"),
    *,
    seed: int = 0,
    time_limit_s: float | None = None,
    title: str = "Navigation benchmark",
    trajectory_scenarios: Sequence[str] | None = None,
    progress: bool = True,
    disable: Sequence[str] = (),
    phase_seeds: Sequence[int | None] = (None,),
    params: Mapping[str, Mapping[str, Any]] | None = None,
) -> list[dict[str, Any]]:
    """Run every configuration sequentially; write ``results.json``, ``results.md``,
    ``success.png`` and ``trajectories.png`` into ``out_dir``; return the results.

    ``interpolate`` only matters to ``fusion``: the other strategies run once (see
    :func:`_configs`). ``disable`` and ``params`` are passed to every run (ablations).
    Every configuration runs once per entry of ``phase_seeds`` (``None``: all rate loops
    in phase; see :func:`run_lockstep`).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    configs = _configs(scenarios, strategies, interpolate, seed, phase_seeds)
    results: list[dict[str, Any]] = []
    wall0 = time.monotonic()
    for i, cfg in enumerate(configs, 1):
        r = run_lockstep(
            deployment_path,
            scenario=cfg.scenario,
            seed=cfg.seed,
            strategy=cfg.strategy,
            interpolate=cfg.interpolate,
            time_limit_s=time_limit_s,
            disable=disable,
            phase_seed=cfg.phase_seed,
            params=params,
        )
        results.append(r)
        if progress:
            phase = "" if cfg.phase_seed is None else f"phase {cfg.phase_seed:<3d} "
            print(
                f"[{i:3d}/{len(configs)}] {cfg.scenario:<18} {phase}"
                f"{_label(r):<22} {r['outcome']:<9} "
                f"t={r['duration_s']:6.1f}s coll={r['collisions']} "
                f"clear={r['min_clearance_m']:+.2f}m flips={r['sign_flips']:.0f} "
                f"({r['wall_s']:.1f}s wall)",
                flush=True,
            )
    total_wall = time.monotonic() - wall0
    (out / "results.json").write_text(json.dumps(results, indent=1))
    md = markdown_report(results, title=title, deployment=str(deployment_path), wall_s=total_wall)
    (out / "results.md").write_text(md)
    plot_rates(results, out / "success.png")
    traj = list(trajectory_scenarios) if trajectory_scenarios is not None else _pick(scenarios)
    plot_trajectories(results, traj, out / "trajectories.png")
    return results


def _pick(scenarios: Sequence[str], n: int = 6) -> list[str]:
    """A few scenarios for the trajectory grid: the first of each kind."""
    seen: dict[str, str] = {}
    for sc in scenarios:
        seen.setdefault(_kind(sc), sc)
    return list(seen.values())[:n]


# =============================================================================== reporting


def _mean(values: Sequence[float | None]) -> float | None:
    vs = [float(v) for v in values if v is not None and math.isfinite(float(v))]
    return sum(vs) / len(vs) if vs else None


def _fmt(v: float | None, spec: str) -> str:
    return "–" if v is None else format(v, spec)


def _groups(results: Sequence[dict[str, Any]]) -> dict[str, list[dict[str, Any]]]:
    groups: dict[str, list[dict[str, Any]]] = {}
    for r in results:
        groups.setdefault(_label(r), []).append(r)
    return groups


def aggregate(results: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per configuration: rates and means over its runs.

    ``collision_rate`` is the share of runs with at least one contact; ``stalled_rate``
    and ``wandering_rate`` the shares of runs that timed out stopped or still moving
    (see :data:`STALL_DISTANCE_M`); the means of
    path ratio and time are over the runs that reached the goal (a failed run's path
    says little); clearance, sign flips and |dk| are over all runs.
    """
    rows: list[dict[str, Any]] = []
    for label, rs in _groups(results).items():
        ok = [r for r in rs if r["reached_goal"]]
        rows.append(
            {
                "config": label,
                "runs": len(rs),
                "success_rate": len(ok) / len(rs),
                "collision_rate": sum(1 for r in rs if r["collisions"] > 0) / len(rs),
                "stalled_rate": sum(1 for r in rs if r["outcome"] == "stalled") / len(rs),
                "wandering_rate": sum(1 for r in rs if r["outcome"] == "wandering") / len(rs),
                "collisions": sum(int(r["collisions"]) for r in rs),
                "recovery_runs": sum(1 for r in rs if r.get("recoveries")),
                "mean_min_clearance_m": _mean([r["min_clearance_m"] for r in rs]),
                "mean_path_ratio": _mean([r["path_ratio"] for r in ok]),
                "mean_time_s": _mean([r["duration_s"] for r in ok]),
                "mean_sign_flips": _mean([r["sign_flips"] for r in rs]),
                "mean_abs_dk": _mean([r["mean_abs_dk"] for r in rs]),
            }
        )
    return rows


def _outcome_mark(r: dict[str, Any], *, bold: bool = True) -> str:
    """``goal``, ``collision``, ``stalled`` or ``wandering`` (failures in bold), with
    ``(Nc)`` for N contacts."""
    out = str(r["outcome"])
    if out == "collision" or r["collisions"] > 1:
        contacts = ""
    else:
        contacts = f" ({r['collisions']}c)" if r["collisions"] else ""
    if out != "goal" and bold:
        out = f"**{out}**"
    return out + contacts


def markdown_report(
    results: Sequence[dict[str, Any]],
    *,
    title: str = "Navigation benchmark",
    deployment: str = "",
    wall_s: float | None = None,
) -> str:
    """The summary table, a success table per scenario kind and every run's outcome."""
    lines = [f"## {title}", ""]
    scen = sorted(
        {r["scenario"] for r in results},
        key=list(dict.fromkeys(r["scenario"] for r in results)).index,
    )
    meta = f"{len(results)} lockstep runs, {len(scen)} scenarios"
    if deployment:
        meta += f", mission `{deployment}`"
    if wall_s is not None:
        meta += f", {wall_s:.0f} s wall"
    lines += [meta + ".", ""]
    lines += [
        "| configuration | runs | goal reached | collided | stalled | wandering | contacts "
        "| runs with recovery | mean min clearance (m) | mean path ratio* | mean time* (s) "
        "| mean sign flips | mean abs(dk) (1/m) |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for row in aggregate(results):
        lines.append(
            f"| {row['config']} | {row['runs']} | {row['success_rate']:.0%} "
            f"| {row['collision_rate']:.0%} | {row['stalled_rate']:.0%} "
            f"| {row['wandering_rate']:.0%} | {row['collisions']} | {row['recovery_runs']} "
            f"| {_fmt(row['mean_min_clearance_m'], '.2f')} | {_fmt(row['mean_path_ratio'], '.2f')} "
            f"| {_fmt(row['mean_time_s'], '.1f')} | {_fmt(row['mean_sign_flips'], '.1f')} "
            f"| {_fmt(row['mean_abs_dk'], '.4f')} |"
        )
    lines += [
        "",
        "\\* over the runs that reached the goal. *collided*: runs with at least one contact "
        "(min clearance <= 0); *stalled*: out of time, stopped (moved < "
        f"{STALL_DISTANCE_M:g} m in the last {STALL_WINDOW_S:g} s); *wandering*: out of time, "
        "still moving. Sign flips: changes of sign of the commanded curvature (|k| > 0.001 1/m) "
        "over the run; abs(dk): mean change of the commanded curvature per arbiter cycle. "
        "*Runs with recovery*: runs in which the mode manager switched to its recovery mode "
        "at least once.",
        "",
    ]
    groups = _groups(results)
    labels = list(groups)
    kinds = list(dict.fromkeys(_kind(s) for s in scen))
    lines += ["### Goal reached, by scenario kind", ""]
    lines += ["| kind | " + " | ".join(labels) + " |", "|---|" + "---:|" * len(labels)]
    for kind in kinds:
        cells = []
        for label in labels:
            rs = [r for r in groups[label] if _kind(r["scenario"]) == kind]
            ok = sum(1 for r in rs if r["reached_goal"])
            coll = sum(1 for r in rs if r["collisions"] > 0)
            cells.append(f"{ok}/{len(rs)}" + (f" ({coll} coll.)" if coll else ""))
        lines.append(f"| {kind} | " + " | ".join(cells) + " |")
    lines += ["", "### Every run", ""]
    lines += ["| scenario | " + " | ".join(labels) + " |", "|---|" + "---|" * len(labels)]
    for s in scen:
        cells = []
        for label in labels:
            rs = [r for r in groups[label] if r["scenario"] == s]
            cells.append(
                ", ".join(
                    f"{_outcome_mark(r)} {r['duration_s']:.0f}s"
                    + (f" ({r['recoveries']}r)" if r.get("recoveries") else "")
                    for r in rs
                )
                or "–"
            )
        lines.append(f"| `{s}` | " + " | ".join(cells) + " |")
    lines.append("")
    return "\n".join(lines)


def plot_rates(results: Sequence[dict[str, Any]], path: Path, *, dpi: int = 80) -> None:
    """Bar chart per configuration: share of runs that reached the goal, collided, stalled."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    rows = aggregate(results)
    labels = [r["config"] for r in rows]
    x = np.arange(len(rows))
    bars = (
        ("success_rate", "goal reached", "tab:green"),
        ("collision_rate", "collided", "tab:red"),
        ("stalled_rate", "stalled (timeout, stopped)", "tab:orange"),
        ("wandering_rate", "wandering (timeout, moving)", "tab:purple"),
    )
    w = 0.8 / len(bars)
    fig = Figure(figsize=(1.9 * len(rows) + 2.0, 3.6), dpi=dpi)
    ax = fig.subplots()
    for i, (key, name, color) in enumerate(bars):
        ax.bar(x + (i - 1.5) * w, [r[key] for r in rows], w, label=name, color=color)
    ax.set_xticks(x, labels, fontsize=8)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("share of runs")
    ax.set_title(f"{len({r['scenario'] for r in results})} scenarios, lockstep runs", fontsize=10)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    fig.savefig(str(path))


def _draw_scenario(ax: Any, sc: Scenario) -> None:
    from matplotlib.patches import Circle, Polygon, Rectangle

    xmin, ymin, xmax, ymax = sc.bounds
    ax.add_patch(Rectangle((xmin, ymin), xmax - xmin, ymax - ymin, fill=False, ec="k", lw=1.0))
    if sc.road is not None:
        pts = np.asarray(sc.road.points, dtype=float)
        ax.plot(pts[:, 0], pts[:, 1], color="0.85", lw=6, solid_capstyle="round", zorder=0)
    for c in sc.circles:
        ax.add_patch(Circle((c.x, c.y), c.radius, color="0.35"))
    for p in sc.polygons:
        ax.add_patch(Polygon(np.asarray(p.points, dtype=float), closed=True, color="0.35"))
    ax.plot([sc.start.x], [sc.start.y], "o", color="tab:blue", ms=4)
    ax.add_patch(Circle(sc.goal, sc.goal_tolerance, fill=False, ec="tab:green", lw=1.2))
    ax.set_xlim(xmin, xmax)
    ax.set_ylim(ymin, ymax)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])


def plot_trajectories(
    results: Sequence[dict[str, Any]], scenarios: Sequence[str], path: Path, *, dpi: int = 80
) -> None:
    """A grid of trajectories: one row per scenario, one column per configuration (with a
    single configuration, the scenarios side by side, three per row). Blue: reached the
    goal; red: did not."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    groups = _groups(results)
    labels = list(groups)
    rows = [s for s in scenarios if any(r["scenario"] == s for r in results)]
    if not rows or not labels:
        return
    cells = [(s, label) for s in rows for label in labels]
    ncols = len(labels) if len(labels) > 1 else min(3, len(rows))
    nrows = math.ceil(len(cells) / ncols)
    fig = Figure(figsize=(3.0 * ncols, 2.2 * nrows), dpi=dpi)
    axes = np.asarray(fig.subplots(nrows, ncols, squeeze=False)).ravel()
    for ax in axes[len(cells) :]:
        ax.set_axis_off()
    for k, (s, label) in enumerate(cells):
        ax = axes[k]
        _draw_scenario(ax, load_scenario(s))
        for r in groups[label]:
            if r["scenario"] != s:
                continue
            xy = np.asarray(r["trajectory"], dtype=float).reshape(-1, 2)
            color = "tab:blue" if r["reached_goal"] else "tab:red"
            ax.plot(xy[:, 0], xy[:, 1], "-", color=color, lw=1.3)
            ax.set_xlabel(_outcome_mark(r, bold=False), fontsize=8)
        name = _kind(s) if s.startswith("gen:") else s
        if len(labels) == 1:
            ax.set_title(f"{name} ({label})", fontsize=9)
            continue
        if k < ncols:
            ax.set_title(label, fontsize=9)
        if k % ncols == 0:
            ax.set_ylabel(name, fontsize=8)
    fig.tight_layout()
    fig.savefig(str(path))


# =============================================================================== CLI


def bench_nav(
    out_dir: Path,
    *,
    quick: bool,
    deployment: Path,
    dilemma: Path | None = None,
) -> Path:
    """``damn bench nav``: the default (or ``--quick``) suite on ``deployment`` under every
    strategy; fusion again with the rate loops out of phase (3 phase seeds, see
    :func:`run_lockstep`); when the deployment has a ``planner`` process, fusion without
    it (a purely reactive mission) and with it voting at 0.5 Hz; without the recovery
    behaviors; the harder scenarios (:func:`hard_scenarios`) by every strategy and by
    fusion without recovery; the path arbiter
    (``path.toml`` next to ``deployment``, when present) on the same scenarios; and the
    averaging dilemma
    (``dilemma.toml`` next to ``deployment``, when present) on ``average_trap``.

    Each part goes into its own folder of ``out_dir`` (``results.json``, ``results.md``,
    ``success.png``, ``trajectories.png``); ``out_dir/navigation.md`` collects the
    tables. Prints a line per run; returns the path of ``navigation.md``.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    scenarios = quick_scenarios() if quick else default_scenarios()
    print(
        f"damn bench nav: {len(scenarios)} scenarios on {deployment} "
        f"(lockstep, one process) -> {out_dir}",
        flush=True,
    )
    wall0 = time.monotonic()
    sections: list[tuple[str, str]] = []
    n_runs = 0

    def part(name: str, path: Path, scen: list[str], **kw: Any) -> None:
        nonlocal n_runs
        print(f"--- {name}", flush=True)
        res = run_suite(path, scen, out_dir=out_dir / name, **kw)
        n_runs += len(res)
        sections.append((name, (out_dir / name / "results.md").read_text()))

    part("mission", deployment, scenarios, title=f"Mission suite ({deployment.name})")
    part(
        "phases",
        deployment,
        scenarios,
        strategies=("fusion",),
        interpolate=(True,),
        phase_seeds=(1, 2, 3),
        title="Fusion with the rate loops out of phase (3 phase seeds per scenario)",
    )
    names = {
        p.name
        for p in build_demo_deployment(deployment, scenario="default", seed=0, speedup=1.0).process
    }
    if "planner" in names:
        part(
            "reactive",
            deployment,
            scenarios,
            strategies=("fusion",),
            interpolate=(True,),
            disable=("planner",),
            title="Ablation: fusion without the planner (reactive behaviors only)",
        )
        part(
            "planner05hz",
            deployment,
            scenarios,
            strategies=("fusion",),
            interpolate=(True,),
            params={"planner": {"rate_hz": 0.5}},
            phase_seeds=(None, 1, 2, 3),
            title="Ablation: fusion with the planner voting at 0.5 Hz instead of 2 Hz "
            "(in phase, and 3 phase seeds)",
        )
    if {"back_out", "reverse"} <= names:
        part(
            "norecovery",
            deployment,
            scenarios,
            strategies=("fusion",),
            interpolate=(True,),
            disable=("back_out", "reverse"),
            title="Ablation: fusion without the recovery behaviors (the mode manager still "
            "switches, nothing backs out)",
        )
    hard = hard_scenarios()[:: 5 if quick else 1]
    part("hard", deployment, hard, title="Harder scenarios: dead ends and tight gaps")
    if {"back_out", "reverse"} <= names:
        part(
            "hard_norecovery",
            deployment,
            hard,
            strategies=("fusion",),
            interpolate=(True,),
            disable=("back_out", "reverse"),
            title="Harder scenarios, fusion without the recovery behaviors",
        )
    path_dep = deployment.parent / "path.toml"
    if path_dep.is_file() and path_dep.resolve() != deployment.resolve():
        part(
            "path",
            path_dep,
            scenarios,
            strategies=("path",),
            interpolate=(True,),
            title=f"The path arbiter ({path_dep.name}: maximum expected utility over utility "
            "votes, same scenarios)",
        )
    dil = dilemma if dilemma is not None else deployment.parent / "dilemma.toml"
    if dil.is_file() and dil.resolve() != deployment.resolve():
        part(
            "dilemma",
            dil,
            ["average_trap"],
            title=f"Dilemma mission ({dil.name}: two route advisors, left vs right)",
        )
    wall = time.monotonic() - wall0
    md = out_dir / "navigation.md"
    plots = ", ".join(f"`{n}/success.png`, `{n}/trajectories.png`" for n, _ in sections)
    header = f"# damn bench nav\n\n{n_runs} lockstep runs in {wall:.0f} s wall. Plots: {plots}.\n\n"
    md.write_text(header + "\n".join(text for _, text in sections))
    print(f"{n_runs} runs in {wall:.0f} s; wrote {md}", flush=True)
    return md


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m benchmarks.navbench [--quick] [--out DIR] [--deployment PATH]``."""
    import argparse

    ap = argparse.ArgumentParser(prog="damn-navbench", description=(__doc__ or "").split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="one seed per scenario kind")
    ap.add_argument("--out", type=Path, default=Path("out/bench-nav"))
    ap.add_argument("--deployment", type=Path, default=Path("deployments/demo.toml"))
    args = ap.parse_args(list(argv) if argv is not None else sys.argv[1:])
    bench_nav(args.out, quick=args.quick, deployment=args.deployment)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
