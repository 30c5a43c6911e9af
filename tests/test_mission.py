"""The simulated mission end to end: every piece a process over Zenoh on loopback."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from damn.demo import build_demo_deployment
from damn.deploy.supervisor import Supervisor
from damn.messages import ArbiterReport, DriveCommand, EStop, ModeState, SimStatus, encode

from .harness import Collector

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parent.parent
SPEEDUP = "5"


def demo(tmp: Path, *args: str) -> dict[str, object]:
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "damn",
            "demo",
            "--json",
            "--speedup",
            SPEEDUP,
            "--out",
            str(tmp),
            *args,
        ],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    summary: dict[str, object] = json.loads(r.stdout.strip().splitlines()[-1])
    return summary


def test_default_demo_reaches_the_goal_without_collision(tmp_path: Path) -> None:
    s = demo(tmp_path)
    why = json.dumps(s)  # in full: the logs and pictures are in tmp_path
    assert s["reached_goal"] is True, why
    assert s["collisions"] == 0, why
    assert isinstance(s["min_clearance_m"], float)
    assert s["min_clearance_m"] > 0
    for key in ("trajectory_png", "votes_png"):
        png = Path(str(s[key]))
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert json.loads((tmp_path / "summary.json").read_text())["reached_goal"] is True
    # The camera head ran: coverage of the arbiter's head against the fixed cameras.
    seen, area = s["route_seen"], s["area_seen_m2"]
    assert isinstance(seen, dict), why
    assert isinstance(area, dict), why
    assert set(seen) == set(area) == {"head", "forward", "sweep"}, why
    assert all(0.0 <= v <= 1.0 for v in seen.values()), why
    assert seen["head"] > 0.5, why
    assert area["head"] > area["forward"] > 0, why


def test_the_south_branch_reaches_the_goal_through_recovery(tmp_path: Path) -> None:
    """The default mission's hard moment, forced: started just before the crate, the
    vehicle stops in front of it; the mode manager's recovery backs it out."""
    s = demo(tmp_path, "--scenario", "south_branch")
    why = json.dumps(s)
    assert s["reached_goal"] is True, why
    assert s["collisions"] == 0, why
    assert isinstance(s["recoveries"], int), why
    assert s["recoveries"] >= 1, why
    modes = s["modes"]
    assert isinstance(modes, list), why
    assert modes[0] == "road", why
    assert "recovery" in modes, why
    assert modes[modes.index("recovery") + 1] == "road", why  # handed back


def test_averaging_collides_where_fusion_does_not(tmp_path: Path) -> None:
    args = ["--deployment", "deployments/dilemma.toml", "--scenario", "average_trap"]
    fused = demo(tmp_path / "fusion", *args, "--strategy", "fusion")
    averaged = demo(tmp_path / "average", *args, "--strategy", "average")
    assert fused["reached_goal"] is True, fused
    assert fused["collisions"] == 0, fused
    assert averaged["collisions"] >= 1, averaged  # type: ignore[operator]


async def _mission(tmp: Path) -> Supervisor:
    dep = build_demo_deployment(
        ROOT / "deployments" / "demo.toml", scenario="default", seed=1, speedup=2.0
    )
    sup = Supervisor(dep, log_dir=tmp / "logs", echo=None, root=ROOT)
    await sup.start()
    return sup


async def test_killed_arbiter_stops_the_vehicle_and_a_restart_resumes(tmp_path: Path) -> None:
    sup = await _mission(tmp_path)
    try:
        assert sup.bus is not None
        t = sup.topics
        status = Collector(sup.bus, t.sim_status, SimStatus)
        hw = Collector(sup.bus, t.hw("vehicle", "cmd"), DriveCommand)
        await status.wait(lambda s: s.speed > 0.5, timeout=60, what="vehicle moving")
        deadline_s = float(sup.dep.by_name("bridge").params["deadline_s"])
        killed_at = status.last().stamp_ns
        await sup.stop_child("arbiter")
        stop = await hw.wait(lambda c: c.speed == 0.0, timeout=30, what="bridge commands stop")
        # On the simulated clock: the stop comes within the deadline (plus one bridge cycle).
        assert (stop.stamp_ns - killed_at) / 1e9 <= deadline_s + 0.1 + 0.05
        await status.wait(lambda s: s.speed < 0.05, timeout=30, what="vehicle stopped")
        # ...and keeps commanding the stop.
        n = len(hw.items)
        await hw.wait(lambda c: len(hw.items) > n + 10, timeout=30, what="more stop commands")
        assert all(c.speed == 0.0 for c in hw.messages[n:])
        before = status.last().distance_to_goal
        await sup.start_child("arbiter")
        await status.wait(lambda s: s.speed > 0.5, timeout=60, what="mission resumed")
        await status.wait(lambda s: s.distance_to_goal < before - 1.0, timeout=60, what="progress")
        status.close()
        hw.close()
    finally:
        await sup.shutdown()


async def test_estop_latches_until_released(tmp_path: Path) -> None:
    sup = await _mission(tmp_path)
    try:
        assert sup.bus is not None
        assert sup.transport is not None
        t = sup.topics
        status = Collector(sup.bus, t.sim_status, SimStatus)
        hw = Collector(sup.bus, t.hw("vehicle", "cmd"), DriveCommand)
        await status.wait(lambda s: s.speed > 0.5, timeout=60, what="vehicle moving")
        estop = sup.transport.publisher(t.estop, kind="command")
        estop.put(encode(EStop(engaged=True, source="test", stamp_ns=0, reason="test")))
        await status.wait(lambda s: s.speed < 0.05, timeout=30, what="stopped by e-stop")
        n = len(hw.items)
        await hw.wait(lambda c: len(hw.items) > n + 20, timeout=30, what="commands while latched")
        assert all(c.speed == 0.0 for c in hw.messages[n:])  # drive commands keep coming: ignored
        # A bridge that starts while the e-stop is latched learns of it and stays stopped.
        await sup.stop_child("bridge")
        await sup.start_child("bridge")
        n = len(hw.items)
        await hw.wait(lambda c: len(hw.items) > n + 20, timeout=30, what="restarted bridge")
        assert all(c.speed == 0.0 for c in hw.messages[n:])
        estop.put(encode(EStop(engaged=False, source="test", stamp_ns=0, reason="release")))
        await status.wait(lambda s: s.speed > 0.5, timeout=60, what="moving after release")
        status.close()
        hw.close()
    finally:
        await sup.shutdown()


def test_cli_rejects_unknown_strategy() -> None:
    r = subprocess.run(
        [sys.executable, "-m", "damn", "demo", "--strategy", "vote"],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    assert r.returncode == 2
    assert "--strategy must be" in r.stderr


async def test_the_readme_mode_commands_switch_the_running_mission(tmp_path: Path) -> None:
    """README: `damn up deployments/demo.toml`, then `damn mode set offroad`; the
    mode manager switches and the drive arbiter takes the new table."""
    sup = await _mission(tmp_path)
    try:
        assert sup.bus is not None
        modes = Collector(sup.bus, sup.topics.mode, ModeState)
        reports = Collector(sup.bus, sup.topics.report("turn"), ArbiterReport)
        await modes.wait(lambda m: m.mode == "road", timeout=60, what="mode road")

        # `damn up` writes a run file that tells these commands the hub; the in-process
        # supervisor does not, so they are told it.
        conn = ["--connect", str(sup.hub_endpoint), "--no-multicast", "--ns", "demo"]

        def damn(*args: str) -> subprocess.CompletedProcess[str]:
            return subprocess.run(
                [sys.executable, "-m", "damn", *conn, *args],
                capture_output=True,
                text=True,
                cwd=ROOT,
                timeout=60,
            )

        r = damn("mode", "set", "offroad")
        assert r.returncode == 0, r.stderr
        assert r.stdout.startswith("mode offroad"), r.stderr
        await modes.wait(lambda m: m.mode == "offroad", timeout=30, what="mode offroad")
        rep = await reports.wait(
            lambda m: {b.name: b.weight for b in m.behaviors}.get("planner") == 0.8,
            timeout=30,
            what="the offroad table in the turn arbiter",
        )
        weights = {b.name: b.weight for b in rep.behaviors}
        assert weights.get("follow_road", 0.0) == 0.0
        assert weights["avoid"] == 1.0
        shown = damn("mode", "show")
        assert shown.returncode == 0, shown.stderr
        # `mode show` tells the current mode: offroad, unless the vehicle stalled since
        # (the machine is slow) and the manager went to recovery from there.
        after = [m.mode for m in modes.messages][-20:]
        now = json.loads(shown.stdout)["mode"]
        assert now == "offroad" or (now == "recovery" and "recovery" in after), (now, after)
        bad = damn("mode", "set", "flying")
        assert bad.returncode == 1, bad.stderr
        assert "unknown mode 'flying'" in bad.stderr, bad.stderr
        modes.close()
        reports.close()
    finally:
        await sup.shutdown()
