"""Peers: the vote-to-actuator chain on ROS 2 (rclpy) and on dora-rs next to damn's, in one run.

Each peer runs when its virtual environment exists (``make bench-peers`` creates both:
``.venv-peers-ros2`` with ROS 2 Kilted from PyPI, ``ros-kilted-rclpy[fastrtps]`` +
std_msgs + geometry_msgs; ``.venv-peers-dora`` with ``dora-rs`` and ``dora-rs-cli``;
damn installed editable in each, for its codecs and fusion cores) and this process may
create a network namespace (root); otherwise its part records why it was skipped.

The peers are what a ROS or dora developer would write for the same system, one
process per node (and, for ROS 2, also all in one process), with the application logic
shared with damn (:mod:`benchmarks.peer_common`) so that only the runtime and the
middleware differ:

- the same nodes: N turn behaviors (the :class:`benchmarks.chain.Probe` schedule
  and levels, N - 1 fixed bumps at 10 Hz), one speed behavior at 10 Hz, one drive
  arbiter, one bridge at 100 Hz, one recorder standing in for the actuator;
- the same bytes: every message is the damn wire message (msgspec, float32 vote
  arrays), decoded and checked with damn's codecs; one topic or output per behavior;
- the same math: the arbiter runs damn's pure :class:`~damn.arbiter.TurnCore` and
  :class:`~damn.arbiter.SpeedCore` (validity, :mod:`damn.fusion`), decodes only the
  newest vote per behavior per cycle, and publishes what ``ArbiterNode`` publishes
  (turn and speed commands, two reports, the drive command); the bridge applies
  :class:`damn.bridge.Limits` and the same watchdog.

The runtimes: :mod:`benchmarks.peer_ros` (EventsExecutor, ROS default QoS, Fast DDS)
and :mod:`benchmarks.peer_dora` (``dora run``, default input queues, timer inputs).

Each stack may run in several configurations, the chain *variants* of
:data:`VARIANTS`: ROS 2 one process per node (``ros2``) and the whole chain in one
process on one executor (``ros2-container``, rclpy's equivalent of a component
container with intra-process communication). A stack's *best configuration* for an
(N, mode) is its variant with the lowest vote -> actuator p50 in the run; the
``ratios_best`` figures compare damn's best with each peer's best.

Each peer runs inside a private network namespace with only loopback; the damn chain
runs just before, as in :mod:`benchmarks.chain` (loopback TCP, multicast scouting off).
Latency attribution is :mod:`benchmarks.chain`'s marker method on every side. Ratios
are damn / peer (below 1: damn is faster or lighter).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from benchmarks import Children, Scale, children, free_port
from benchmarks.chain import MODE_TITLES, MODES, Chain, ChainScale, GroupChain
from benchmarks.peer_dora import DORA_VENV, DoraChain
from benchmarks.peer_ros import ROS_VENV, RosChain, RosContainer

PEER_SCALES: dict[str, ChainScale] = {
    "full": ChainScale((1, 10, 50), 8.0),
    "quick": ChainScale((1, 10), 3.0),
    "tiny": ChainScale((1, 2), 1.0),
}
# peer stack -> (title, venv, packages whose versions are reported)
PEERS: dict[str, tuple[str, Path, tuple[str, ...]]] = {
    "ros2": ("ROS 2", ROS_VENV, ("ros-kilted-rclpy",)),
    "dora": ("dora-rs", DORA_VENV, ("dora-rs", "dora-rs-cli")),
}


class NetNS:
    """A private network namespace with only loopback (multicast routed on ``lo``)."""

    def __init__(self) -> None:
        self.name = f"damnbench{os.getpid()}"
        self._ip("netns", "add", self.name)
        try:
            self.exec_ip("link", "set", "lo", "up")
            self.exec_ip("link", "set", "lo", "multicast", "on")
            self.exec_ip("route", "add", "224.0.0.0/4", "dev", "lo")
        except Exception:
            self.close()
            raise

    def _ip(self, *args: str) -> None:
        subprocess.run(["ip", *args], check=True, capture_output=True, timeout=10)

    def exec_ip(self, *args: str) -> None:
        self._ip("netns", "exec", self.name, "ip", *args)

    def argv(self, *cmd: str) -> list[str]:
        return ["ip", "netns", "exec", self.name, *cmd]

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._ip("netns", "del", self.name)


def peer_skip_reason(peer: str) -> str | None:
    venv = PEERS[peer][1]
    if not (venv / "bin" / "python").exists():
        return f"{venv.name} does not exist (run `make bench-peers` to create it)"
    if os.geteuid() != 0 or shutil.which("ip") is None:
        return "needs root and iproute2 for a private network namespace"
    return None


def skip_reason() -> str | None:
    """Why no peer can run (None: at least one can)."""
    reasons = [peer_skip_reason(p) for p in PEERS]
    if all(reasons):
        return "; ".join(sorted({r for r in reasons if r}))
    return None


def _damn_side(kids: Children, _netns: NetNS | None, cs: ChainScale) -> list[dict[str, Any]]:
    return _damn_chain(Chain(kids, free_port()), cs)


def _damn_group_side(kids: Children, _netns: NetNS | None, cs: ChainScale) -> list[dict[str, Any]]:
    """The damn chain with every node in one group process (``damn up --group``)."""
    return _damn_chain(GroupChain(kids, free_port()), cs)


def _damn_chain(chain: Chain, cs: ChainScale) -> list[dict[str, Any]]:
    runs = []
    try:
        chain.start_fixed()
        for n in cs.ns:
            chain.grow(n)
            for mode in MODES:
                r = chain.measure(n, mode, cs.window_s)
                r.pop("samples_actuator_ms", None)
                r.pop("expected_curvatures", None)
                runs.append(r)
    finally:
        chain.close()
    return runs


def _ros_side(kids: Children, netns: NetNS | None, cs: ChainScale) -> list[dict[str, Any]]:
    runs = []
    ros = RosChain(kids, netns)
    try:
        ros.start_fixed()
        for n in cs.ns:
            ros.grow(n)
            for mode in MODES:
                runs.append(ros.measure(n, mode, cs.window_s))
    finally:
        ros.close()
    return runs


def _ros_container_side(
    kids: Children, netns: NetNS | None, cs: ChainScale
) -> list[dict[str, Any]]:
    """One process with every node of the chain, on one EventsExecutor, per (N, mode);
    the recorder is a process of its own (see :class:`benchmarks.peer_ros.RosContainer`)."""
    runs = []
    ros = RosContainer(kids, netns, executor="events", recorder_inside=False)
    try:
        for n in cs.ns:
            for mode in MODES:
                runs.append(ros.measure(n, mode, cs.window_s))
    finally:
        ros.close()
    return runs


def _dora_side(kids: Children, netns: NetNS | None, cs: ChainScale) -> list[dict[str, Any]]:
    """One ``dora run`` per (N, mode); a run that never delivers fused commands (a
    stalled dataflow) is recorded as failed and the others go on."""
    dora = DoraChain(kids, netns)
    runs = []
    for n in cs.ns:
        for mode in MODES:
            try:
                runs.append(dora.measure(n, mode, cs.window_s))
            except RuntimeError as e:
                runs.append({"n_behaviors": n, "mode": mode, "error": str(e)})
    return runs


Side = Callable[[Children, NetNS | None, ChainScale], list[dict[str, Any]]]


@dataclass(frozen=True)
class Variant:
    """One configuration of one stack's chain: its runs are one list per (N, mode), in
    the order of ``ns`` x :data:`~benchmarks.chain.MODES`."""

    title: str  # in tables and plots
    stack: str  # "damn" or a key of PEERS (its venv; it runs in a network namespace)
    side: Side


# The chain variants, in the order they run and are shown. A damn variant runs in this
# process's network namespace on loopback TCP; a peer's in a namespace of its own.
# Each stack's best configuration (the lower p50) is what the ratios compare.
VARIANTS: dict[str, Variant] = {
    "damn": Variant("damn", "damn", _damn_side),
    "damn-group": Variant("damn group", "damn", _damn_group_side),
    "ros2": Variant("ROS 2", "ros2", _ros_side),
    "ros2-container": Variant("ROS 2 container", "ros2", _ros_container_side),
    "dora": Variant("dora-rs", "dora", _dora_side),
}


def peer_variants() -> list[str]:
    return [v for v, x in VARIANTS.items() if x.stack != "damn"]


def _ratio(a: float | None, b: float | None) -> float | None:
    return a / b if a is not None and b else None


CPU_PARTS = ("arbiter", "bridge", "behaviors")


def cpu_total(run: dict[str, Any]) -> float:
    """The chain's CPU (cores) without the recorder or the bench process: arbiter, bridge
    and behaviors, or the one process that holds them all (``container``)."""
    return sum(v for k, v in run["cpu_cores"].items() if k not in ("recorder", "bench"))


def ratios(ours: list[dict[str, Any]], theirs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """damn / peer per (N, mode), for the runs of both that did not fail."""
    rows = []
    for d, r in zip(ours, theirs, strict=True):
        if "error" in r or "error" in d:
            continue
        row: dict[str, Any] = {"n_behaviors": d["n_behaviors"], "mode": d["mode"]}
        for stage in ("arbiter", "actuator"):
            for stat in ("p50_ms", "p99_ms", "max_ms"):
                row[f"{stage}_{stat}"] = _ratio(d[stage].get(stat), r[stage].get(stat))
        for part in CPU_PARTS:
            row[f"cpu_{part}"] = _ratio(
                d["cpu_cores"].get(part), r["cpu_cores"].get(part)
            )  # None: a process holds several parts
        row["cpu_total"] = _ratio(cpu_total(d), cpu_total(r))
        rows.append(row)
    return rows


def _p50(run: dict[str, Any]) -> float | None:
    return None if "error" in run else run["actuator"].get("p50_ms")


def best(result: dict[str, Any], stack: str) -> list[str | None]:
    """Per (N, mode): the variant of ``stack`` with the lowest vote -> actuator p50."""
    ran = [v for v, x in VARIANTS.items() if x.stack == stack and isinstance(result.get(v), list)]
    out: list[str | None] = []
    for i in range(len(result["damn"])):
        timed = [(p, v) for v in ran if (p := _p50(result[v][i])) is not None]
        out.append(min(timed)[1] if timed else None)
    return out


def best_ratios(result: dict[str, Any], stack: str) -> list[dict[str, Any]]:
    """damn's best / ``stack``'s best per (N, mode): the like-with-like figure of #16."""
    ours, theirs = best(result, "damn"), best(result, stack)
    rows = []
    for i, (d, p) in enumerate(zip(ours, theirs, strict=True)):
        if d is None or p is None:
            continue
        dr, pr = result[d][i], result[p][i]
        rows.append(
            {
                "n_behaviors": dr["n_behaviors"],
                "mode": dr["mode"],
                "damn": d,
                "peer": p,
                "damn_p50_ms": dr["actuator"]["p50_ms"],
                "peer_p50_ms": pr["actuator"]["p50_ms"],
                "actuator_p50_ms": _ratio(dr["actuator"]["p50_ms"], pr["actuator"]["p50_ms"]),
                "actuator_p99_ms": _ratio(
                    dr["actuator"].get("p99_ms"), pr["actuator"].get("p99_ms")
                ),
                "cpu_total": _ratio(cpu_total(dr), cpu_total(pr)),
            }
        )
    return rows


def _versions(venv: Path, packages: tuple[str, ...]) -> dict[str, str]:
    versions = {}
    for pkg in packages:
        with contextlib.suppress(Exception):
            shown = subprocess.run(
                [str(venv / "bin" / "python"), "-m", "pip", "show", pkg],
                capture_output=True,
                text=True,
                timeout=60,
            )
            for line in shown.stdout.splitlines():
                if line.startswith("Version:"):
                    versions[pkg] = line.split(":", 1)[1].strip()
    return versions


def run(scale: Scale, out: Path) -> dict[str, Any]:
    why = skip_reason()
    if why is not None:
        return {"skipped": why}
    from importlib import metadata

    cs = PEER_SCALES[scale.name]
    t0 = time.monotonic()
    result: dict[str, Any] = {
        "versions": {"eclipse-zenoh": metadata.version("eclipse-zenoh")},
        "variants": {v: {"title": x.title, "stack": x.stack} for v, x in VARIANTS.items()},
    }
    with children(out / "logs") as kids:
        for name, variant in VARIANTS.items():
            if variant.stack == "damn":
                result[name] = variant.side(kids, None, cs)
                continue
            reason = peer_skip_reason(variant.stack)
            if reason is not None:
                result[name] = {"skipped": reason}
                continue
            netns = NetNS()
            try:
                result[name] = variant.side(kids, netns, cs)
            except Exception as e:  # one peer failing must not lose the others' figures
                result[name] = {"error": f"{type(e).__name__}: {e}"}
                continue
            finally:
                netns.close()
            result[f"ratios_damn_over_{name}"] = ratios(result["damn"], result[name])
            _title, venv, packages = PEERS[variant.stack]
            result["versions"].update(_versions(venv, packages))
    for stack in PEERS:
        result.setdefault("ratios_best", {})[stack] = best_ratios(result, stack)
    result["seconds"] = time.monotonic() - t0
    result["plots"] = plot(result, out)
    return result


def summary_rows(result: dict[str, Any], target: float) -> list[tuple[str, str, str]]:
    """For the suite's summary: damn's best / each peer's best, vote -> actuator p50, at
    N = 1 with arbiter and bridge on arrival (the target of #16) and at the largest N."""
    rows = []
    for stack, (title, _venv, _packages) in PEERS.items():
        table = result.get("ratios_best", {}).get(stack, [])
        if not table:
            continue
        top = max(x["n_behaviors"] for x in table)
        for row in table:
            n, mode = row["n_behaviors"], row["mode"]
            if not (n == top or (n == 1 and mode == "forward")):
                continue
            ratio = row["actuator_p50_ms"]
            rows.append(
                (
                    f"vote -> actuator p50 damn/{title}, best configurations "
                    f"({VARIANTS[row['damn']].title} / {VARIANTS[row['peer']].title}), "
                    f"{n} behaviors, arbiter {MODE_TITLES[mode]}",
                    f"{ratio:.2f}x (p99 {_f(row['actuator_p99_ms'], '{:.2f}')}x)",
                    f"<= {target}x: " + ("met" if ratio <= target else "missed"),
                )
            )
    return rows


def plot(result: dict[str, Any], out: Path) -> list[str]:
    """Vote -> actuator p50 (bars) and p99 (ticks) per stack, for every (N, mode)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    stacks = [(x.title, result[v]) for v, x in VARIANTS.items() if isinstance(result.get(v), list)]
    labels = [f"N={r['n_behaviors']}\n{MODE_TITLES[r['mode']]}" for r in result["damn"]]
    x = np.arange(len(labels))
    width = 0.8 / len(stacks)
    fig, ax = plt.subplots(figsize=(max(8, 1.3 * len(labels)), 4.5))
    for i, (name, runs) in enumerate(stacks):
        p50 = [r.get("actuator", {}).get("p50_ms", np.nan) for r in runs]
        p99 = [r.get("actuator", {}).get("p99_ms", np.nan) for r in runs]
        pos = x - 0.4 + width * (i + 0.5)
        ax.bar(pos, p50, width, label=f"{name} p50")
        ax.scatter(pos, p99, marker="_", s=200, color="black", zorder=3)
    ax.set_xticks(x, labels, fontsize=7)
    ax.set_ylabel("vote stamp -> actuator write (ms)")
    ax.set_yscale("log")
    ax.set_title("the same chain on each stack (black ticks: p99)")
    ax.grid(True, axis="y", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "peers_latency.png", dpi=100)
    plt.close(fig)
    return ["peers_latency.png"]


def _f(v: Any, fmt: str = "{:.1f}") -> str:
    return fmt.format(v) if isinstance(v, int | float) else "-"


def _mode(x: dict[str, Any]) -> str:
    return MODE_TITLES[x["mode"]]


def _cpu(x: dict[str, Any]) -> str:
    cpu = x["cpu_cores"]
    if all(part in cpu for part in CPU_PARTS):
        return " / ".join(f"{cpu[part]:.2f}" for part in CPU_PARTS)
    return f"{cpu_total(x):.2f} in one process"


def markdown(result: dict[str, Any]) -> list[str]:
    lines = ["## Peers: the same chain on ROS 2 (rclpy + Fast DDS) and dora-rs", ""]
    if "skipped" in result:
        return [*lines, f"Skipped: {result['skipped']}.", ""]
    ran = [v for v in VARIANTS if isinstance(result.get(v), list)]
    lines += [
        "Vote stamp -> actuator write, ms (same processes, bytes, math; see "
        "`benchmarks/peers.py`). Versions: "
        + ", ".join(f"{k} {v}" for k, v in result["versions"].items())
        + ".",
        "",
    ]
    lines += [
        f"{VARIANTS[v].title}: "
        + (f"skipped ({x['skipped']})." if "skipped" in x else f"FAILED: {x.get('error')}")
        for v in VARIANTS
        if isinstance(x := result.get(v), dict)
    ]
    lines += [
        "",
        "| N | arbiter | stack | changes | vote->arbiter p50 / p99 | vote->actuator p50 | p99 | "
        "max | missed | cycles/s | CPU cores arbiter / bridge / behaviors |",
        "|---:|---|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for i in range(len(result["damn"])):
        for v in ran:
            x, stack = result[v][i], VARIANTS[v].title
            if "error" in x:
                lines.append(
                    f"| {x['n_behaviors']} | {_mode(x)} | {stack} | - | failed: {x['error']} "
                    "| - | - | - | - | - | - |"
                )
                continue
            a, e = x["arbiter"], x["actuator"]
            lines.append(
                f"| {x['n_behaviors']} | {_mode(x)} | "
                f"{stack} | {x['changes']} | {_f(a.get('p50_ms'))} / {_f(a.get('p99_ms'))} | "
                f"{_f(e.get('p50_ms'))} | {_f(e.get('p99_ms'))} | {_f(e.get('max_ms'))} | "
                f"{x['missed_actuator']} | {x['arbiter_cycles_per_s']:.0f} | {_cpu(x)} |"
            )
    for v in ran:
        if VARIANTS[v].stack == "damn" or f"ratios_damn_over_{v}" not in result:
            continue
        lines += [
            "",
            f"Ratios damn / {VARIANTS[v].title} (below 1: damn faster or lighter):",
            "",
            "| N | arbiter | vote->arbiter p50 | vote->actuator p50 | p99 | CPU arbiter | "
            "CPU bridge | CPU behaviors | CPU all |",
            "|---:|---|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for row in result[f"ratios_damn_over_{v}"]:
            lines.append(
                f"| {row['n_behaviors']} | {_mode(row)} | "
                f"{_f(row['arbiter_p50_ms'], '{:.2f}')} | {_f(row['actuator_p50_ms'], '{:.2f}')} | "
                f"{_f(row['actuator_p99_ms'], '{:.2f}')} | {_f(row['cpu_arbiter'], '{:.2f}')} | "
                f"{_f(row['cpu_bridge'], '{:.2f}')} | {_f(row['cpu_behaviors'], '{:.2f}')} | "
                f"{_f(row['cpu_total'], '{:.2f}')} |"
            )
    for stack, rows in result.get("ratios_best", {}).items():
        if not rows:
            continue
        lines += [
            "",
            f"Best configurations, damn / {PEERS[stack][0]} (each stack's variant with the "
            "lower vote->actuator p50 in this run):",
            "",
            "| N | arbiter | damn | p50 | peer | p50 | damn / peer p50 | p99 | CPU all |",
            "|---:|---|---|---:|---|---:|---:|---:|---:|",
        ]
        for row in rows:
            lines.append(
                f"| {row['n_behaviors']} | {_mode(row)} | {VARIANTS[row['damn']].title} | "
                f"{_f(row['damn_p50_ms'], '{:.2f}')} | {VARIANTS[row['peer']].title} | "
                f"{_f(row['peer_p50_ms'], '{:.2f}')} | {_f(row['actuator_p50_ms'], '{:.2f}')} | "
                f"{_f(row['actuator_p99_ms'], '{:.2f}')} | {_f(row['cpu_total'], '{:.2f}')} |"
            )
    return [*lines, ""]
