"""Hot swap during a running mission: no cycle without a command or without the behavior.

The demo deployment runs under `damn up` (real processes over Zenoh on loopback, at
real time) while the test swaps its obstacle-avoidance behavior with the README's
example, with parameters that put it on the wrong command space, with a parameter
the behavior refuses, and twice at once. Every arbiter report is recorded, and each
swap's own account (`damn swap --json`) is checked against it. At the end `damn down`
must leave no process of the deployment behind.
"""

from __future__ import annotations

import asyncio
import itertools
import json
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import pytest

from damn.messages import ArbiterReport, DriveCommand, NodeStatus

from .conftest import wait_for
from .harness import Collector, Up, damn_up, processes_with, statuses

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parent.parent


def mission(tmp: Path) -> Path:
    """The demo deployment at real time (speed-up 1), so the swaps happen while it drives."""
    text = (
        (ROOT / "deployments" / "demo.toml").read_text().replace("speedup = 4.0", "speedup = 1.0")
    )
    d = tmp / "deployments"
    d.mkdir()
    (d / "demo.toml").write_text(text)
    return d / "demo.toml"


async def swap(up: Up, *args: str) -> tuple[int, dict[str, Any], str]:
    """`damn swap ARGS --json`: exit code, the result, stderr."""
    r = await asyncio.to_thread(up.damn, "swap", *args, "--json")
    out = json.loads(r.stdout) if r.returncode == 0 else {}
    return r.returncode, out, r.stderr


@pytest.fixture
async def demo(tmp_path: Path) -> AsyncIterator[Up]:
    async with damn_up(mission(tmp_path), tmp_path, "demo") as up:
        yield up


async def down_leaves_nothing(demo: Up, tmp_path: Path) -> None:
    """`damn down`, then no process of this deployment is left."""
    r = await asyncio.to_thread(demo.damn, "down")
    assert r.returncode == 0, r.stderr
    await asyncio.to_thread(demo.proc.wait, 30)
    for _ in range(100):
        if not processes_with(str(tmp_path / "run")):
            break
        await asyncio.sleep(0.1)
    assert processes_with(str(tmp_path / "run")) == []


def window(reports: Collector, first: int, last: int) -> list[ArbiterReport]:
    return [r for r in reports.messages if first < r.seq <= last]


async def test_swaps_during_a_mission_never_leave_avoid_out(demo: Up, tmp_path: Path) -> None:
    reports = Collector(demo.bus, "damn/demo/report/turn", ArbiterReport)
    await reports.wait(lambda r: statuses(r).get("avoid") == "valid", timeout=60, what="avoid")
    old_pid = json.loads(demo.damn("ps", "--json").stdout)

    # 1. The README's example: only safe_distance changes, the space stays the arbiter's.
    mark = reports.last().seq
    code, r, err = await swap(demo, "avoid", "--params", '{"safe_distance": 4}')
    assert code == 0, err
    assert r["params"]["safe_distance"] == 4
    assert r["params"]["max_curvature"] == 0.5
    assert r["cycles"] > 0
    assert r["handover_cycle"] is not None
    assert r["cycles_without_command"] == 0, r
    assert r["cycles_without_behavior"] == 0, r
    seen = window(reports, mark, reports.last().seq)
    bad = [(r.seq, r.status, statuses(r).get("avoid")) for r in seen]
    assert all(r.status == "ok" and statuses(r).get("avoid") == "valid" for r in seen), [
        b for b in bad if b[1:] != ("ok", "valid")
    ]

    # 2. Parameters that replace all of them: the new avoid votes over the default space
    #    (+-0.125 1/m), not the arbiter's (+-0.5). It never counts; the old one does throughout.
    mark = reports.last().seq
    code, _, err = await swap(
        demo, "avoid", "--params", '{"safe_distance": 4}', "--replace-params", "--timeout", "10"
    )  # the window includes the new process's start-up: 4 s under load was not enough
    assert code == 1, err
    assert "old one keeps running" in err, err
    assert "=space" in err, err
    seen = window(reports, mark, reports.last().seq)
    assert seen
    assert all(statuses(r).get("avoid") == "valid" for r in seen)
    assert any(c.name == "avoid" and c.status == "space" for r in seen for c in r.candidates)
    assert all(r.status == "ok" for r in seen)

    # 3. A parameter the behavior refuses: the replacement exits, the old one stays.
    mark = reports.last().seq
    code, _, err = await swap(demo, "avoid", "--params", '{"stop_distance": -1}')
    assert code == 1, err
    assert "exited" in err, err
    seen = window(reports, mark, reports.last().seq)
    assert all(r.status == "ok" and statuses(r).get("avoid") == "valid" for r in seen)

    # 4. Two swaps of the same behavior at once: one is done, the other refused; one avoid.
    mark = reports.last().seq
    both = await asyncio.gather(
        swap(demo, "avoid", "--params", '{"safe_distance": 5}'),
        swap(demo, "avoid", "--params", '{"safe_distance": 6}'),
    )
    codes = sorted(code for code, _, _ in both)
    assert codes == [0, 1], both
    assert any("already in progress" in err for code, _, err in both if code == 1)
    seen = window(reports, mark, reports.last().seq)
    assert all(r.status == "ok" and statuses(r).get("avoid") == "valid" for r in seen)
    rows = {row["name"]: row for row in json.loads(demo.damn("ps", "--json").stdout)}
    avoid_pids = [
        p
        for p in processes_with(str(tmp_path / "run"))
        if b"--name\x00avoid\x00" in Path(f"/proc/{p}/cmdline").read_bytes()  # noqa: ASYNC240  /proc is in memory: a read of a few bytes
    ]
    assert avoid_pids == [rows["avoid"]["pid"]], (avoid_pids, rows["avoid"])
    assert rows["avoid"]["pid"] not in [row["pid"] for row in old_pid]
    reports.close()

    await down_leaves_nothing(demo, tmp_path)  # nothing outlives `damn down`


async def test_an_arbiter_swap_never_stops_the_vehicle(demo: Up, tmp_path: Path) -> None:
    hw = Collector(demo.bus, "damn/demo/hw/vehicle/cmd", DriveCommand)
    await hw.wait(lambda c: c.speed > 0.5, timeout=60, what="the rover drives")
    mark = len(hw.messages)
    code, r, err = await swap(demo, "arbiter", "--params", '{"rate_hz": 20}')
    assert code == 0, err
    assert r["bridges_following"] == 1, r
    assert r["watchdog_stops"] == 0, r
    assert r["params"]["rate_hz"] == 20
    assert r["params"]["kind"] == "drive"
    sent = hw.messages[mark:]
    assert len(sent) > 10, [c.speed for c in sent]
    assert all(c.speed > 0 for c in sent), [c.speed for c in sent]
    bridges = {st.name: st for st in await demo.bus.query("damn/demo/node/bridge/*", NodeStatus)}
    assert set(bridges) == {"bridge", "head_bridge"}  # the vehicle's and the camera head's
    assert bridges["bridge"].info["following_instance"].endswith(f":{r['pid']}")
    # Issue #26: a behavior weighted 0 in this mode (back_out outside "recovery") swaps;
    # the reply says its votes arrive, unweighted.
    code, r, err = await swap(demo, "back_out", "--params", '{"rate_hz": 4}')
    assert code == 0, err
    assert r["status"] in ("zero_weight", "unknown"), r  # unknown: not in the table, default 0
    assert r["params"]["rate_hz"] == 4
    hw.close()
    await down_leaves_nothing(demo, tmp_path)


async def test_a_bridge_swap_keeps_commanding_the_actuator(demo: Up, tmp_path: Path) -> None:
    hw = Collector(demo.bus, "damn/demo/hw/vehicle/cmd", DriveCommand)
    await hw.wait(lambda c: c.speed > 0.8, timeout=60, what="the rover drives")
    mark = len(hw.messages)
    code, r, err = await swap(demo, "bridge", "--params", '{"max_speed": 1.4}')
    assert code == 0, err
    assert r["mode"] == "driving", r
    assert r["watchdog_stops"] == 0, r
    assert r["params"]["max_speed"] == 1.4
    assert r["params"]["driver"] == "sim"
    done = len(hw.messages)  # five more commands: the new bridge's, after the swap is done
    await wait_for(lambda: len(hw.messages) >= max(done + 5, mark + 11), what="more commands")
    sent = hw.messages[mark:]
    speeds = [c.speed for c in sent]
    # Every cycle a command, none a stop: the new bridge started from the measured motion.
    assert len(sent) > 10
    assert min(speeds) > 0.5
    stamps = [c.stamp_ns for c in sent]
    assert max(b - a for a, b in itertools.pairwise(stamps)) < 0.2e9
    assert max(speeds[-5:]) <= 1.4 + 1e-9  # the new limit is the one in force
    rows = {row["name"]: row for row in json.loads(demo.damn("ps", "--json").stdout)}
    assert rows["bridge"]["pid"] == r["pid"]
    hw.close()
    await down_leaves_nothing(demo, tmp_path)
