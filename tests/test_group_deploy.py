"""A deployment's ``group``: several nodes in one process, supervised, over real Zenoh.

One supervisor runs an arbiter, two behaviors and a node that crashes on purpose as
one group process (one Zenoh session); the test checks what a user sees in `damn
ps` and on the bus: each node its own row, status and liveliness token under one
pid; the crashing node restarted by its own policy while the others go on; a swap
that moves a behavior out to a process of its own with no cycle without it; a
SIGKILL of the group process restarting every node of it; nothing left at the end.
"""

from __future__ import annotations

import os
import signal
from pathlib import Path

import pytest

from damn.messages import ArbiterReport, NodeStatus

from .conftest import wait_for
from .harness import Collector
from .test_supervisor import alive, deployment

pytestmark = pytest.mark.integration

GROUPED = """
[[process]]
name = "crash"
entry = "crash.py:Crash"
restart = "on-failure"
max_restarts = 2
backoff_s = 0.1
group = "g"
"""


def grouped_deployment(tmp: Path) -> Path:
    path = deployment(tmp, GROUPED)
    text = path.read_text()
    for name in ("turn", "b1", "b2"):
        text = text.replace(f'name = "{name}"\n', f'name = "{name}"\ngroup = "g"\n', 1)
    path.write_text(text)
    return path


def counted(rep: ArbiterReport) -> set[str]:
    return {b.name for b in rep.behaviors if b.status == "valid"}


@pytest.mark.timeout(180)
async def test_a_group_is_one_process_whose_nodes_keep_their_own_lives(tmp_path: Path) -> None:
    from damn.deploy import load_deployment
    from damn.deploy.supervisor import Supervisor

    dep = load_deployment(grouped_deployment(tmp_path))
    assert dep.groups_on("localhost") == ["g"]
    sup = Supervisor(dep, log_dir=tmp_path / "logs", echo=None, root=tmp_path)
    await sup.start()
    try:
        assert sup.bus is not None
        reports = Collector(sup.bus, "damn/sup/report/turn", ArbiterReport)
        await reports.wait(lambda r: counted(r) == {"b1", "b2"}, 60, "both behaviors counted")
        group_pid = sup.groups["g"].proc.pid
        rows = {r["name"]: r for r in sup.ps()}
        assert {rows[n]["pid"] for n in ("turn", "b1", "b2")} == {group_pid}
        assert {rows[n]["group"] for n in ("turn", "b1", "b2")} == {"g"}
        assert (rows["turn"]["role"], rows["b1"]["role"]) == ("arbiter", "behavior")
        # Each node answers its own status, and holds its own liveliness token.
        statuses = await sup.bus.query("damn/sup/node/*/*", NodeStatus, timeout=2.0)
        by_name = {st.name: st for st in statuses}
        assert {by_name[n].pid for n in ("turn", "b1", "b2")} == {group_pid}
        assert by_name["turn"].info["health"] == "ok"
        assert int(by_name["turn"].stats["msgs_in"]) > 0
        assert int(by_name["b1"].stats["msgs_out"]) > 0
        assert sup.transport is not None
        alive_keys = set(await sup.transport.alive("damn/sup/alive/**"))
        assert {"damn/sup/alive/behavior/b1", "damn/sup/alive/behavior/b2"} <= alive_keys
        assert "damn/sup/alive/arbiter/turn" in alive_keys

        # The crashing node: restarted by its own policy, then given up; the rest go on.
        crash = sup.children["crash"]
        await wait_for(lambda: crash.state == "failed", 60, "the crash loop to give up")
        assert (crash.restarts, crash.exit_code) == (2, 1)
        log = (tmp_path / "logs" / "g.log").read_text()
        assert "node 'crash' failed (group g)" in log
        assert "boom (on purpose)" in log
        assert sup.groups["g"].proc.pid == group_pid  # the group process never went down
        seq = reports.last().seq
        await reports.wait(lambda r: r.seq > seq + 3 and counted(r) == {"b1", "b2"}, 20)
        assert {r["name"]: r["state"] for r in sup.ps()}["b1"] == "running"

        # A swap moves b1 out to a process of its own: no cycle without it.
        result = await sup.swap("b1", None, {"desired": 0.05})
        assert result["ok"], result
        assert result["cycles_without_behavior"] == 0, result
        assert result["cycles_without_command"] == 0, result
        rows = {r["name"]: r for r in sup.ps()}
        assert rows["b1"]["pid"] not in (None, group_pid)
        assert rows["b1"]["group"] is None
        assert rows["b2"]["pid"] == group_pid
        seq = reports.last().seq
        await reports.wait(lambda r: r.seq > seq + 3 and counted(r) == {"b1", "b2"}, 20)

        # SIGKILL the group process: each of its nodes is restarted (in a new one).
        os.kill(group_pid, signal.SIGKILL)
        await wait_for(
            lambda: "g" in sup.groups and sup.groups["g"].proc.pid != group_pid,
            30,
            "a new group process",
        )
        await wait_for(lambda: all(sup.children[n].state == "running" for n in ("turn", "b2")), 30)
        new_pid = sup.groups["g"].proc.pid
        assert sup.children["turn"].restarts_total == 1
        seq = reports.last().seq
        rep = await reports.wait(
            lambda r: r.seq > seq and counted(r) == {"b1", "b2"}, 60, "the arbiter back"
        )
        assert rep.arbiter == "turn"
        assert {r["pid"] for r in sup.ps() if r["name"] in ("turn", "b2")} == {new_pid}
        reports.close()
    finally:
        await sup.shutdown()
    assert all(c.pid is None for c in sup.children.values())
    assert not alive(sup.groups["g"].proc.pid)
    assert sup.groups["g"].proc.returncode is not None
