"""Several nodes in one process (damn.group) on the in-memory transport, and the
deployment file's ``group`` (validation, ``--group``, who the group's user owns)."""

from __future__ import annotations

import asyncio
import io
import json
import sys
import types
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import msgspec
import pytest

from damn import Node
from damn.deploy import DeploymentError, parse_deployment
from damn.deploy.security import Publishes, access_control, members_of, principals
from damn.group import EVENT, Group
from damn.messages import NodeStatus
from damn.transport import MemoryNetwork, MemoryTransport

from .conftest import wait_for

MOD = "_damn_test_group_nodes"


class Steady(Node):
    role = "behavior"
    torn_down: list[str] = []  # noqa: RUF012  (a record shared by the test)

    async def teardown(self) -> None:
        Steady.torn_down.append(self.name)


class Boom(Node):
    role = "behavior"

    async def run(self) -> None:
        await asyncio.sleep(0)
        raise RuntimeError("boom (on purpose)")


class Bridgeish(Node):
    role = "bridge"
    lost: list[str] = []  # noqa: RUF012

    def supervisor_lost(self) -> None:
        Bridgeish.lost.append(self.name)


class Plain(Node):
    role = "behavior"

    def supervisor_lost(self) -> None:
        Bridgeish.lost.append(self.name)


@pytest.fixture(autouse=True)
def nodes_module() -> Iterator[None]:
    mod = types.ModuleType(MOD)
    for cls in (Steady, Boom, Bridgeish, Plain):
        setattr(mod, cls.__name__, cls)
    sys.modules[MOD] = mod
    Steady.torn_down.clear()
    Bridgeish.lost.clear()
    yield
    del sys.modules[MOD]


def events(out: io.StringIO) -> list[dict[str, Any]]:
    return [
        json.loads(line[len(EVENT) :])
        for line in out.getvalue().splitlines()
        if line.startswith(EVENT)
    ]


def ended(out: io.StringIO, name: str) -> dict[str, Any] | None:
    return next((e for e in events(out) if e["event"] == "exited" and e["name"] == name), None)


async def status_of(net: MemoryNetwork, role: str, name: str) -> NodeStatus | None:
    q = MemoryTransport(net)
    try:
        replies = await q.query(f"damn/g/node/{role}/{name}", b"", timeout=1.0)
    finally:
        q.close()
    return msgspec.msgpack.decode(replies[0][1], type=NodeStatus) if replies else None


async def test_nodes_of_a_group_share_a_transport_and_keep_their_own_identity() -> None:
    net = MemoryNetwork()
    out = io.StringIO()
    group = Group("g1", MemoryTransport(net), events=out)
    assert group.start("a", f"{MOD}:Steady", {"ns": "g"})
    assert group.start("b", f"{MOD}:Steady", {"ns": "g"})
    await wait_for(
        lambda: sum(e["event"] == "started" for e in events(out)) == 2, what="both nodes up"
    )
    a, b = await status_of(net, "behavior", "a"), await status_of(net, "behavior", "b")
    assert a is not None
    assert b is not None
    assert (a.name, b.name) == ("a", "b")  # each its own status queryable
    assert a.pid == b.pid  # one process
    assert group.nodes["a"].stats is not group.nodes["b"].stats  # statistics of its own
    await group.stop("a")
    assert Steady.torn_down == ["a"]
    assert ended(out, "a") == {"event": "exited", "name": "a", "code": 0, "error": ""}
    assert await status_of(net, "behavior", "a") is None  # its queryable went with it
    assert await status_of(net, "behavior", "b") is not None
    await group.stop_all()
    assert Steady.torn_down == ["a", "b"]


async def test_a_node_that_fails_ends_alone_and_is_reported_by_name(
    caplog: pytest.LogCaptureFixture,
) -> None:
    net = MemoryNetwork()
    out = io.StringIO()
    group = Group("g1", MemoryTransport(net), events=out)
    group.start("steady", f"{MOD}:Steady", {"ns": "g"})
    group.start("boom", f"{MOD}:Boom", {"ns": "g"})
    await wait_for(lambda: ended(out, "boom") is not None, what="boom to fail")
    e = ended(out, "boom")
    assert e is not None
    assert e["code"] == 1
    assert "boom (on purpose)" in e["error"]
    assert "behavior 'boom' failed (group g1)" in caplog.text
    assert "steady" in group.nodes  # the other node goes on
    assert await status_of(net, "behavior", "steady") is not None
    # it can be started again in the same group
    assert group.start("boom", f"{MOD}:Boom", {"ns": "g"})
    await group.stop_all()


async def test_bad_entries_and_requests_change_nothing() -> None:
    net = MemoryNetwork()
    out = io.StringIO()
    group = Group("g1", MemoryTransport(net), events=out)
    group.request(json.dumps({"op": "start", "name": "a", "entry": f"{MOD}:Steady"}))
    await wait_for(lambda: "a" in group.nodes and group.nodes["a"].up.is_set(), what="a up")
    assert not group.start("x", f"{MOD}:Nope")
    x = ended(out, "x")
    assert x is not None
    assert x["code"] == 1
    assert "has no attribute 'Nope'" in x["error"]
    assert not group.start("a", f"{MOD}:Steady")  # that name runs already
    for line in ("not json", "{}", '{"op": "start"}', '{"op": "fly", "name": "a"}'):
        assert group.request(line) is None
    group.request(json.dumps({"op": "start", "name": "y", "entry": 3}))
    y = ended(out, "y")
    assert y is not None
    assert y["error"] == "bad start request"
    assert list(group.nodes) == ["a"]
    task = group.request(json.dumps({"op": "stop", "name": "a"}))
    assert task is not None
    await task
    assert group.nodes == {}
    assert Steady.torn_down == ["a"]


async def test_supervisor_lost_reaches_the_bridges_first() -> None:
    net = MemoryNetwork()
    group = Group("g1", MemoryTransport(net), events=io.StringIO())
    group.start("p", f"{MOD}:Plain", {"ns": "g"})
    group.start("drive", f"{MOD}:Bridgeish", {"ns": "g"})
    group.supervisor_lost()
    assert Bridgeish.lost == ["drive", "p"]
    await group.stop_all()


# ------------------------------------------------------------------ the deployment file


def dep_data(**group_of: Any) -> dict[str, Any]:
    procs = [
        {"name": "turn", "entry": "damn.arbiter:ArbiterNode"},
        {"name": "b1", "entry": "behaviors.scripted:Bump"},
        {"name": "b2", "entry": "behaviors.scripted:Bump", "host": "rover"},
    ]
    for p in procs:
        if p["name"] in group_of:
            p.update(group_of[p["name"]])
    return {
        "name": "t",
        "namespace": "t",
        "hosts": {"localhost": {}, "rover": {"address": "127.0.0.2"}},
        "process": procs,
    }


def test_a_group_runs_on_one_host_under_a_name_of_its_own() -> None:
    dep = parse_deployment(dep_data(turn={"group": "g"}, b1={"group": "g"}))
    assert dep.groups_on("localhost") == ["g"]
    assert dep.groups_on("rover") == []
    cases = {
        "process[2].group: group 'g' runs on host 'localhost', not 'rover'": dep_data(
            turn={"group": "g"}, b2={"group": "g"}
        ),
        "process[1].group: 'turn' is a process name": dep_data(b1={"group": "turn"}),
        "process[1].env: a process of group 'g' shares the group's environment": dep_data(
            b1={"group": "g", "env": {"A": "1"}}
        ),
        "process[0] ('turn').group: invalid group name 'no/slash'": dep_data(
            turn={"group": "no/slash"}
        ),
    }
    for want, data in cases.items():
        with pytest.raises(DeploymentError, match="invalid deployment") as err:
            parse_deployment(data)
        assert want in str(err.value), (want, str(err.value))


def test_grouped_puts_every_ungrouped_process_in_the_group() -> None:
    dep = parse_deployment(dep_data(turn={"group": "arb"}, b1={"env": {"A": "1"}}))
    one = dep.grouped("all")
    assert {p.name: p.group for p in one.process} == {"turn": "arb", "b1": None, "b2": "all"}
    assert dep.process[2].group is None  # the original is unchanged
    with pytest.raises(DeploymentError, match=r"--group b2: invalid deployment"):
        dep.grouped("b2")


def test_a_groups_user_owns_what_its_nodes_own(tmp_path: Path) -> None:
    data = dep_data(turn={"group": "g"}, b1={"group": "g"})
    data["security"] = {"secret_file": str(tmp_path / "s")}
    data["hub"] = {}
    dep = parse_deployment(data)
    assert "g" in principals(dep, "localhost")
    assert members_of(dep, "g") == {"turn", "b1"}
    assert members_of(dep, "b2") == {"b2"}
    assert members_of(dep, "router@localhost") >= {"turn", "b1", "supervisor@localhost"}
    pubs = {
        "turn": Publishes(role="arbiter", keys=frozenset({"damn/t/cmd/turn"})),
        "b1": Publishes(role="behavior", keys=frozenset({"damn/t/votes/turn/b1"})),
        "b2": Publishes(role="behavior", keys=frozenset({"damn/t/votes/turn/b2"})),
    }
    colon = dep_data(turn={"group": "g:1"})
    colon.update(security=data["security"], hub={})
    with pytest.raises(DeploymentError, match=r"process\[0\].group: no ':' with \[security\]"):
        parse_deployment(colon)
    acl = access_control(dep, "localhost", pubs)
    rules = {r["id"]: r["key_exprs"] for r in acl["rules"]}
    by_user = {  # the put rule (deny<i>) of each user
        s["usernames"][0]: rules[f"deny{s['id'].removeprefix('user')}"] for s in acl["subjects"]
    }
    answers = {s["usernames"][0]: rules[f"answer{s['id'].removeprefix('user')}"]
               for s in acl["subjects"]}  # fmt: skip
    assert "damn/t/node/*/b2" in answers["g"]  # another node's status: denied
    assert "damn/t/node/*/b1" not in answers["g"]  # its own node's: allowed
    assert "damn/t/votes/*/b2" in by_user["g"]  # another behavior's votes: denied
    assert "damn/t/votes/*/b1" not in by_user["g"]  # its own node's: allowed
    assert "damn/t/cmd/**" not in by_user["g"]  # its arbiter's commands: allowed
    assert "damn/t/cmd/**" in by_user["b1"]  # b1 alone (moved out) owns no command


async def test_a_group_whose_supervisor_stopped_reading_still_stops_its_nodes() -> None:
    """After the supervisor died nobody reads the group's events: its nodes still end."""
    net = MemoryNetwork()
    out = io.StringIO()
    group = Group("g1", MemoryTransport(net), events=out)
    group.start("a", f"{MOD}:Steady", {"ns": "g"})
    await wait_for(lambda: "a" in group.nodes and group.nodes["a"].up.is_set(), what="a up")
    out.close()  # writing now raises, as a pipe without a reader does
    await group.stop_all()
    assert Steady.torn_down == ["a"]
    assert group.tasks == {}
