"""The peer chains of the benchmark suite: their shared logic, and dora-rs for real.

The logic tests check that the middleware-neutral pieces the ROS 2 and dora-rs chains
are built from compute what damn's chain computes. The integration tests run each
peer chain for real (ROS 2 rclpy nodes, or ``dora run`` with Python nodes; a private
network namespace) in a tiny configuration from its own venv, which ``make test``
creates; no timing is asserted, only that fused commands reach the actuator and
decode to probe levels and that nothing is left running.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

import pytest
from benchmarks import children
from benchmarks.chain import (
    LEVELS,
    MODES,
    PROBE,
    SPEED_BEHAVIOR,
    ChainScale,
    background_desired,
    background_names,
    expected_curvatures,
)
from benchmarks.peer_common import (
    MIN_INTERVAL_NS,
    ArbiterLogic,
    BridgeLogic,
    Feed,
    ProbeSchedule,
    RecorderLogic,
    VoteSender,
)
from benchmarks.peer_dora import dataflow
from benchmarks.peer_ros import RosContainer
from benchmarks.peers import (
    PEERS,
    VARIANTS,
    NetNS,
    best,
    best_ratios,
    markdown,
    peer_skip_reason,
    peer_variants,
    ratios,
    summary_rows,
)

from damn.messages import Codec, DriveCommand


def _drive(out: list[tuple[str, bytes]]) -> DriveCommand:
    [data] = [d for name, d in out if name == "drive"]
    return Codec(DriveCommand).decode(data)


@pytest.mark.parametrize("n", [1, 4])
def test_arbiter_logic_fuses_to_the_expected_levels(n: int) -> None:
    expected = expected_curvatures(n)
    logic = ArbiterLogic(n, "rate")
    probe = ProbeSchedule(VoteSender(PROBE), seed=3)
    background = [VoteSender(name) for name in background_names(n)]
    speed = VoteSender(SPEED_BEHAVIOR)
    for level in range(len(LEVELS)):
        logic.offer(0, PROBE, probe.next_vote())
        for i, s in enumerate(background, start=1):
            logic.offer(0, s.name, s.turn(s.bump(background_desired(i))))
        logic.offer(1, SPEED_BEHAVIOR, speed.speed())
        out = list(logic.cycle())
        assert {name for name, _ in out} == set(ArbiterLogic.OUTPUTS)
        cmd = _drive(out)
        assert cmd.curvature == pytest.approx(expected[level], abs=1e-9)
        assert cmd.speed == pytest.approx(1.0)


def test_arbiter_logic_on_arrival_defers_early_votes() -> None:
    now = [1_800_000_000 * 10**9]  # the test's clock (ns): no wall time in the assertions
    logic = ArbiterLogic(1, "arrival", clock=lambda: now[0])
    sender = VoteSender(PROBE)
    assert logic.offer(0, PROBE, sender.turn(sender.bump(0.0))) == 0.0  # idle: cycle now
    list(logic.cycle())
    now[0] += 500_000  # a vote 0.5 ms after the cycle: deferred for the rest of the interval
    delay = logic.offer(0, PROBE, sender.turn(sender.bump(0.0)))
    assert delay == pytest.approx((MIN_INTERVAL_NS - 500_000) / 1e9)
    assert not logic.tick_due()  # the fallback timer waits for a full period
    now[0] += MIN_INTERVAL_NS  # past the interval: cycle now
    assert logic.offer(0, PROBE, sender.turn(sender.bump(0.0))) == 0.0
    assert ArbiterLogic(1, "rate").offer(0, PROBE, sender.turn(sender.bump(0.0))) is None


def test_bridge_logic_passes_fresh_commands_and_stops_on_stale_ones() -> None:
    bridge = BridgeLogic()
    codec: Codec[DriveCommand] = Codec(DriveCommand)
    cmd = DriveCommand(source="drive", seq=1, stamp_ns=time.time_ns(), curvature=0.05, speed=1.0)
    bridge.on_drive(codec.encode(cmd))
    out = codec.decode(bridge.cycle())
    assert (out.curvature, out.speed) == (pytest.approx(0.05), pytest.approx(1.0))
    bridge.arrival -= 2 * bridge.deadline_ns  # the command stream went quiet
    stopped = codec.decode(bridge.cycle())
    assert stopped.speed == 0.0
    assert stopped.seq == out.seq + 1
    assert bridge.on_drive(codec.encode(cmd)) is None  # fixed rate: written on the cycle only


def test_bridge_logic_forward_writes_on_arrival() -> None:
    bridge = BridgeLogic("forward")
    codec: Codec[DriveCommand] = Codec(DriveCommand)
    cmd = DriveCommand(source="drive", seq=1, stamp_ns=time.time_ns(), curvature=-0.05, speed=1.0)
    now = bridge.on_drive(codec.encode(cmd))
    assert now is not None
    out = codec.decode(now)
    assert (out.curvature, out.speed, out.seq) == (pytest.approx(-0.05), pytest.approx(1.0), 1)
    assert codec.decode(bridge.cycle()).seq == 2  # the cycle goes on (the watchdog's)


def test_recorder_lines_parse_back() -> None:
    rec, feed = RecorderLogic(), Feed()
    codec: Codec[DriveCommand] = Codec(DriveCommand)
    cmd = DriveCommand(source="bridge", seq=1, stamp_ns=123, curvature=-0.025, speed=1.0)
    probe = ProbeSchedule(VoteSender(PROBE), seed=1)
    for line in (rec.command("a", codec.encode(cmd)), rec.command("d", codec.encode(cmd))):
        feed.line(line.encode())
    feed.line(rec.probe(probe.next_vote()).encode())
    feed.line(b"garbage")
    feed.line(b"")
    assert [a[0] for a in feed.act] == [123]
    assert feed.act[0][2] == -0.025
    assert len(feed.drive) == 1
    assert len(feed.probe) == 1
    assert feed.probe[0][1] == 0  # the first level


@pytest.mark.parametrize("n", [1, 3])
def test_dora_dataflow_is_wired(n: int) -> None:
    flow = dataflow(n, "arrival", "/venv/bin/python")
    nodes = {node["id"]: node for node in flow["nodes"]}
    assert len(nodes) == len(flow["nodes"])  # unique ids
    outputs = {f"{node['id']}/{o}" for node in nodes.values() for o in node.get("outputs", [])}
    for node in nodes.values():
        for source in node.get("inputs", {}).values():
            assert source.startswith("dora/timer/") or source in outputs, (node["id"], source)
    voters = {PROBE, SPEED_BEHAVIOR, *background_names(n)}
    assert {s.split("/")[0] for s in nodes["drive"]["inputs"].values()} - {"dora"} == voters
    assert "--mode arrival" in nodes["drive"]["args"]


def _run(n: int, mode: str, p50: float, cpu: dict[str, float]) -> dict[str, Any]:
    return {
        "n_behaviors": n,
        "mode": mode,
        "arbiter": {"p50_ms": p50 / 2, "p99_ms": p50, "max_ms": p50},
        "actuator": {"p50_ms": p50, "p99_ms": 2 * p50, "max_ms": 3 * p50},
        "changes": 10,
        "missed_actuator": 0,
        "arbiter_cycles_per_s": 50.0,
        "cpu_cores": cpu,
    }


def _result() -> dict[str, Any]:
    parts = {"arbiter": 0.1, "bridge": 0.1, "behaviors": 0.2}
    return {
        "versions": {},
        "damn": [_run(1, "rate", 10.0, {**parts, "bench": 0.5}), _run(1, "forward", 1.0, parts)],
        "ros2": [_run(1, "rate", 20.0, parts), _run(1, "forward", 4.0, parts)],
        "ros2-container": [
            _run(1, "rate", 25.0, {"container": 0.2, "recorder": 0.1}),
            _run(1, "forward", 2.5, {"container": 0.2, "recorder": 0.1}),
        ],
        "dora": [_run(1, "rate", 5.0, parts), {"n_behaviors": 1, "mode": "forward", "error": "x"}],
    }


def test_best_configuration_is_the_variant_with_the_lower_p50() -> None:
    result = _result()
    assert best(result, "ros2") == ["ros2", "ros2-container"]
    assert best(result, "dora") == ["dora", None]  # a failed run is no configuration
    assert best(result, "damn") == ["damn", "damn"]
    rows = best_ratios(result, "ros2")
    assert [(r["mode"], r["peer"], r["actuator_p50_ms"]) for r in rows] == [
        ("rate", "ros2", pytest.approx(0.5)),
        ("forward", "ros2-container", pytest.approx(0.4)),
    ]
    # CPU of the chain only: the bench process and the recorder do not count
    assert rows[1]["cpu_total"] == pytest.approx(0.4 / 0.2)
    assert [r["mode"] for r in best_ratios(result, "dora")] == ["rate"]


def test_ratios_skip_failed_runs_and_split_cpu_only_where_the_peer_does() -> None:
    result = _result()
    [row] = ratios(result["damn"], result["dora"])
    assert row["mode"] == "rate"
    assert row["actuator_p50_ms"] == pytest.approx(2.0)
    rows = ratios(result["damn"], result["ros2-container"])
    assert rows[1]["cpu_arbiter"] is None  # one process holds every part
    assert rows[1]["cpu_total"] == pytest.approx(2.0)


def test_peers_tables_and_summary_name_the_variants_and_the_target() -> None:
    result = _result()
    result["ratios_best"] = {s: best_ratios(result, s) for s in PEERS}
    for v in peer_variants():
        result[f"ratios_damn_over_{v}"] = ratios(result["damn"], result[v])
    md = "\n".join(markdown(result))
    assert "| 1 | on arrival, bridge on arrival | ROS 2 container | 10 |" in md
    assert "| 0.20 in one process |" in md  # the container, without its recorder
    assert "Best configurations, damn / ROS 2" in md
    assert "| damn | 1.00 | ROS 2 container | 2.50 | 0.40 |" in md
    rows = summary_rows(result, 0.5)
    forward = [r for r in rows if "ROS 2" in r[0] and "bridge on arrival" in r[0]]
    assert forward == [
        (
            "vote -> actuator p50 damn/ROS 2, best configurations (damn / ROS 2 container), "
            "1 behaviors, arbiter on arrival, bridge on arrival",
            "0.40x (p99 0.40x)",
            "<= 0.5x: met",
        )
    ]
    rate = [r for r in rows if "ROS 2" in r[0] and r[0].endswith("arbiter 50 Hz")]
    assert [r[2] for r in rate] == ["<= 0.5x: met"]  # 0.50x: at the line counts
    assert not [r for r in rows if "dora" in r[0] and "bridge on arrival" in r[0]]  # it failed


def test_every_peer_variant_needs_a_peer_venv() -> None:
    assert set(peer_variants()) == {"ros2", "ros2-container", "dora"}
    assert {VARIANTS[v].stack for v in peer_variants()} == set(PEERS)
    assert next(iter(VARIANTS)) == "damn"  # runs first: every table is aligned on its runs


def _check_run(r: dict[str, Any], what: str) -> None:
    assert r["changes"] > 0, what
    assert r["actuator"]["n"] > 0, what
    # the marker holds
    assert r["unknown_actuator"] == 0, what
    assert r["unknown_drive"] == 0, what
    assert r["actuator"]["p50_ms"] > 0, what
    assert r["arbiter_cycles_per_s"] > 0, what


@pytest.mark.peers
@pytest.mark.timeout(240)
@pytest.mark.parametrize("variant", peer_variants())
def test_peer_chain_runs_tiny(variant: str, tmp_path: Path) -> None:
    peer = VARIANTS[variant].stack
    why = peer_skip_reason(peer)
    assert why is None, f"{why} (`make test` creates {PEERS[peer][1].name})"
    # A relative log directory, as `--out out/bench-peers` gives: the peers' own
    # working directories must not matter.
    logs = Path(os.path.relpath(tmp_path / "logs"))
    with children(logs) as kids:
        netns = NetNS()
        try:
            runs = VARIANTS[variant].side(kids, netns, ChainScale((2,), 1.0))
        finally:
            netns.close()
        leftover = [p.pid for p in kids.procs if p.poll() is None]
        n_procs = len(kids.procs)
    assert not leftover
    assert [(r["n_behaviors"], r["mode"]) for r in runs] == [(2, m) for m in MODES]
    groups = {"arbiter", "bridge", "behaviors", "recorder"}
    if variant == "ros2-container":
        groups = {"container", "recorder"}  # every node but the recorder in one process
        assert n_procs == len(MODES) + 1  # one process per mode, and the recorder
    for r in runs:
        _check_run(r, f"{variant} N=2 {r['mode']}")
        assert set(r["cpu_cores"]) == groups
        assert all(v > 0 for v in r["cpu_cores"].values()), r["cpu_cores"]
    if peer == "dora":  # every dora node wrote its pid; none is left running
        pids = (tmp_path / "logs" / "dora-2-arrival.pids").read_text().split()[1::2]
        assert len(pids) == 6  # probe, speed, one background behavior, arbiter, bridge, recorder
        assert all(_zombie_or_gone(int(pid)) for pid in pids), pids


@pytest.mark.peers
@pytest.mark.timeout(120)
def test_ros_container_with_the_recorder_inside(tmp_path: Path) -> None:
    why = peer_skip_reason("ros2")
    assert why is None, f"{why} (`make test` creates {PEERS['ros2'][1].name})"
    with children(tmp_path / "logs") as kids:
        netns = NetNS()
        try:
            ros = RosContainer(kids, netns, recorder_inside=True)
            try:
                r = ros.measure(2, "forward", 1.0)
            finally:
                ros.close()
        finally:
            netns.close()
        assert len(kids.procs) == 1  # the recorder too is a node of the one process
        leftover = [p.pid for p in kids.procs if p.poll() is None]
    assert not leftover
    _check_run(r, "ros2 container, recorder inside")
    assert set(r["cpu_cores"]) == {"container"}


def _zombie_or_gone(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] == "Z"
    except FileNotFoundError:
        return True
