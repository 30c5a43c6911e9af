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
    ArbiterLogic,
    BridgeLogic,
    Feed,
    ProbeSchedule,
    RecorderLogic,
    VoteSender,
)
from benchmarks.peer_dora import dataflow
from benchmarks.peers import PEERS, SIDES, NetNS, peer_skip_reason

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
    logic = ArbiterLogic(1, "arrival")
    sender = VoteSender(PROBE)
    assert logic.offer(0, PROBE, sender.turn(sender.bump(0.0))) == 0.0  # idle: cycle now
    list(logic.cycle())
    delay = logic.offer(0, PROBE, sender.turn(sender.bump(0.0)))
    assert delay is not None and 0.0 < delay <= 0.002  # within 2 ms of the last cycle
    assert not logic.tick_due()  # the fallback timer waits for a full period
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
    assert stopped.speed == 0.0 and stopped.seq == out.seq + 1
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
    assert [a[0] for a in feed.act] == [123] and feed.act[0][2] == -0.025
    assert len(feed.drive) == 1
    assert len(feed.probe) == 1 and feed.probe[0][1] == 0  # the first level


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


@pytest.mark.integration
@pytest.mark.timeout(240)
@pytest.mark.parametrize("peer", sorted(PEERS))
def test_peer_chain_runs_tiny(peer: str, tmp_path: Path) -> None:
    why = peer_skip_reason(peer)
    assert why is None, f"{why} (`make test` creates {PEERS[peer][1].name})"
    # A relative log directory, as `--out out/bench-peers` gives: the peers' own
    # working directories must not matter.
    logs = Path(os.path.relpath(tmp_path / "logs"))
    with children(logs) as kids:
        netns = NetNS()
        try:
            runs = SIDES[peer](kids, netns, ChainScale((2,), 1.0))
        finally:
            netns.close()
        leftover = [p.pid for p in kids.procs if p.poll() is None]
    assert not leftover
    assert [(r["n_behaviors"], r["mode"]) for r in runs] == [(2, m) for m in MODES]
    for r in runs:
        what = f"{peer} N=2 {r['mode']}"
        assert r["changes"] > 0 and r["actuator"]["n"] > 0, what
        assert r["unknown_actuator"] == 0 and r["unknown_drive"] == 0, what  # the marker holds
        assert r["actuator"]["p50_ms"] > 0 and r["arbiter_cycles_per_s"] > 0, what
        assert set(r["cpu_cores"]) == {"arbiter", "bridge", "behaviors", "recorder"}
    if peer == "dora":  # every dora node wrote its pid; none is left running
        pids = (tmp_path / "logs" / "dora-2-arrival.pids").read_text().split()[1::2]
        assert len(pids) == 6  # probe, speed, one background behavior, arbiter, bridge, recorder
        assert all(_zombie_or_gone(int(pid)) for pid in pids), pids


def _zombie_or_gone(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] == "Z"
    except FileNotFoundError:
        return True
