"""One swap protocol, a table role -> readiness probe (damn.deploy.readiness, swap): each
probe driven by hand with the statuses and reports it would read, and what a swap
refuses before it starts anything."""

from __future__ import annotations

import socket
from pathlib import Path
from typing import Any

import pytest

from damn.control import ArbiterSwapped, BridgeSwapped, Refused, Swap, SwapProof
from damn.deploy.processes import Child, Processes
from damn.deploy.readiness import (
    READINESS,
    CountedByArbiter,
    FollowedByBridges,
    HandedOver,
    swap_proof,
)
from damn.deploy.spec import ProcessSpec
from damn.deploy.swap import Swapper, replacement_spec
from damn.gate import ENV_STANDBY
from damn.messages import ArbiterReport, BehaviorEntry, Handover, NodeStatus
from damn.topics import Topics

pytestmark = pytest.mark.unit

HOST = socket.gethostname()


class Proc:
    """Stands for a running process (all a probe reads of it is its pid)."""

    def __init__(self, pid: int) -> None:
        self.pid = pid
        self.returncode: int | None = None


def child(name: str, role: str, pid: int, **spec: Any) -> Child:
    c = Child(spec=ProcessSpec(name=name, entry=spec.pop("entry", "m:C"), **spec), role=role)
    c.proc = Proc(pid)  # type: ignore[assignment]
    return c


def entry(name: str, instance: str, status: str = "valid") -> BehaviorEntry:
    return BehaviorEntry(name=name, status=status, weight=1.0, age_s=0.0, instance=instance)


def report(seq: int, behaviors: list[BehaviorEntry], **kw: Any) -> ArbiterReport:
    fields: dict[str, Any] = {"arbiter": "turn", "stamp_ns": seq, "strategy": "s", "status": "ok"}
    return ArbiterReport(seq=seq, behaviors=behaviors, **{**fields, **kw})


class Watch:
    """A subscription to the reports, fed by the test."""

    def __init__(self) -> None:
        self.queue: list[tuple[str, ArbiterReport]] = []
        self.closed = False

    def drain(self) -> list[tuple[str, ArbiterReport]]:
        out, self.queue = self.queue, []
        return out

    def close(self) -> None:
        self.closed = True


def status(name: str, pid: int, **info: str) -> NodeStatus:
    return NodeStatus(name=name, role="x", host=HOST, pid=pid, started_ns=0, info=info)


class Site:
    """The bus as a probe sees it: statuses by key, the bridges' statuses."""

    def __init__(self) -> None:
        self.topics = Topics("t")
        self.by_key: dict[str, list[NodeStatus]] = {}
        self.bridge_statuses: list[NodeStatus] = []

    def require_bus(self) -> Any:
        raise AssertionError("these probes are built without a bus")

    async def query(self, key: str) -> list[NodeStatus]:
        return self.by_key.get(key, [])

    async def bridges(self) -> list[NodeStatus]:
        return self.bridge_statuses


def test_the_table_has_a_row_per_swappable_role() -> None:
    assert set(READINESS) == {"behavior", "arbiter", "bridge"}


async def test_a_behavior_is_ready_once_an_arbiter_counts_its_instance() -> None:
    watch = Watch()
    probe = CountedByArbiter("avoid", watch)  # type: ignore[arg-type]
    new = child("avoid", "behavior", 42)
    me = f"{HOST}:42"
    watch.queue.append(("k", report(1, [entry("avoid", "old:1")])))
    waiting = await probe.ready(new, me)
    assert waiting is not None
    assert "old:1=valid" in waiting
    candidate = [entry("avoid", me, "space")]
    watch.queue.append(("k", report(2, [entry("avoid", "old:1")], candidates=candidate)))
    waiting = await probe.ready(new, me)
    assert waiting is not None
    assert f"{me}=space" in waiting
    watch.queue.append(("k", report(3, [entry("avoid", me)])))
    assert await probe.ready(new, me) is None
    assert probe.counted == ["turn"]
    assert probe.env == {}
    proof = probe.failed(me)
    assert proof == SwapProof(
        cycles=3, cycles_without_command=0, cycles_without_behavior=0, handover_cycle=3
    )
    probe.close()
    assert watch.closed


def test_the_swap_proof_counts_cycles_without_a_command_or_the_behavior() -> None:
    reports = [
        report(1, [entry("avoid", "a:1")]),
        report(2, [], status="no_valid_votes"),  # knows nothing of avoid: not counted
        report(3, [entry("avoid", "a:1", "stale")], status="no_valid_votes"),
        report(4, [entry("avoid", "a:2")]),
    ]
    assert swap_proof("avoid", "a:2", reports) == SwapProof(
        cycles=3, cycles_without_command=1, cycles_without_behavior=1, handover_cycle=4
    )


async def test_an_arbiter_is_ready_once_it_commands_and_the_bridges_follow_it() -> None:
    site = Site()
    old = child("arbiter", "arbiter", 10)
    follower = status("bridge", 20, following_instance=f"{HOST}:10", stops_by_watchdog="1")
    other = status("head", 21, following_instance="elsewhere:3", stops_by_watchdog="0")
    site.bridge_statuses = [follower, other]
    probe = await FollowedByBridges.open(site, "arbiter", old)
    assert probe.followers == [20]
    new = child("arbiter", "arbiter", 11)
    me = f"{HOST}:11"
    key = "damn/t/node/arbiter/arbiter"
    site.by_key[key] = [status("arbiter", 10, commands="900"), status("arbiter", 11, commands="0")]
    waiting = await probe.ready(new, me)
    assert waiting is not None
    assert "published 0 commands" in waiting
    site.by_key[key] = [status("arbiter", 11, commands="3")]
    assert await probe.ready(new, me) is not None  # the bridge still follows the old one
    site.bridge_statuses = [
        status("bridge", 20, following_instance=me, stops_by_watchdog="1"),
        other,
    ]
    assert await probe.ready(new, me) is None
    reply, said = await probe.done(new, me)
    assert reply == ArbiterSwapped(
        name="arbiter",
        pid=11,
        entry="m:C",
        params={},
        arbiter="arbiter",
        bridges_following=1,
        watchdog_stops=0,
    )
    assert said == "swapped arbiter arbiter: now pid 11"


async def test_a_bridge_starts_in_standby_and_is_ready_once_handed_over() -> None:
    site = Site()
    sent: list[Handover] = []
    closed: list[bool] = []
    probe = HandedOver(
        "bridge", site.bridges, {"mode": "driving"}, sent.append, lambda: closed.append(True)
    )
    assert probe.env == {ENV_STANDBY: "1"}
    new = child("bridge", "bridge", 31)
    me = f"{HOST}:31"
    site.bridge_statuses = [status("bridge", 31, standby="1", commands="0", states="4")]
    assert await probe.ready(new, me) is not None
    assert sent == []  # not fed commands yet while the old one drives
    site.bridge_statuses = [status("bridge", 31, standby="1", commands="2", states="4")]
    assert await probe.ready(new, me) is not None
    assert [(h.role, h.name, h.instance) for h in sent] == [("bridge", "bridge", me)]
    site.bridge_statuses = [
        status("bridge", 31, standby="0", mode="driving", stops_by_watchdog="0")
    ]
    assert await probe.ready(new, me) is None
    reply, _ = await probe.done(new, me)
    assert reply == BridgeSwapped(
        name="bridge", pid=31, entry="m:C", params={}, mode="driving", watchdog_stops=0
    )
    probe.close()
    assert closed == [True]


def test_the_replacement_spec_merges_or_replaces_params_and_leaves_the_group() -> None:
    old = ProcessSpec(name="a", entry="m:A", params={"x": 1, "y": 2}, group="g")
    assert replacement_spec(old, None, None, False).params == {"x": 1, "y": 2}
    merged = replacement_spec(old, "m:B", {"y": 3}, False)
    assert (merged.entry, merged.params, merged.group) == ("m:B", {"x": 1, "y": 3}, None)
    assert replacement_spec(old, None, {"y": 3}, True).params == {"y": 3}
    assert old.params == {"x": 1, "y": 2}  # the running spec is unchanged


async def test_a_swap_refuses_before_starting_anything(tmp_path: Path) -> None:
    def env(spec: ProcessSpec | None, user: str | None) -> dict[str, str]:
        raise AssertionError("nothing may start")

    async def no_spawn(child: Child, extra_env: dict[str, str] | None = None) -> Any:
        raise AssertionError("nothing may start")

    async def checker(spec: ProcessSpec) -> str | None:  # (a process of its own: tests/test_reload)
        return f"{spec.entry}: cannot import" if "nope" in spec.entry else None

    procs = Processes(env, log_dir=tmp_path, echo=None, root=None)
    procs.spawn = no_spawn  # type: ignore[method-assign]
    sw = Swapper(procs, Topics("t"), None)
    sw.check = checker  # type: ignore[method-assign]
    procs.children["modes"] = child("modes", "mode_manager", 5, entry="damn.modes:ModeManager")
    procs.children["b"] = child("b", "behavior", 6, entry="behaviors.scripted:Bump")
    assert await sw.swap(Swap(name="nobody")) == Refused(error="no process named 'nobody'")
    r = await sw.swap(Swap(name="mode"))  # a close match is suggested
    assert r == Refused(error="no process named 'mode'; did you mean 'modes'?")
    r = await sw.swap(Swap(name="modes"))
    assert isinstance(r, Refused)
    assert "is a mode_manager" in r.error
    r = await sw.swap(Swap(name="b", entry="behaviors.nope:Gone"))
    assert isinstance(r, Refused)
    assert "cannot import" in r.error
    sw.swapping.add("b")
    r = await sw.swap(Swap(name="b"))
    assert isinstance(r, Refused)
    assert "already in progress" in r.error
    assert not procs.inflight
    assert procs.children["b"].proc.pid == 6  # type: ignore[union-attr]


def zero(name: str, instance: str) -> BehaviorEntry:
    return BehaviorEntry(name=name, status="zero_weight", weight=0.0, age_s=0.0, instance=instance)


async def test_a_behavior_with_weight_0_is_ready_once_an_arbiter_classified_it() -> None:
    """Issue #26: back_out (weight 0 in mode road) could never be swapped."""
    watch = Watch()
    probe = CountedByArbiter("back_out", watch)  # type: ignore[arg-type]
    new = child("back_out", "behavior", 42)
    me = f"{HOST}:42"
    watch.queue.append(("k", report(1, [zero("back_out", "old:1")], mode="road")))
    waiting = await probe.ready(new, me)  # not yet received: says why it cannot count
    assert waiting is not None
    assert "its weight is 0 on turn (mode road)" in waiting
    cand = [zero("back_out", me)]
    watch.queue.append(("k", report(2, [zero("back_out", "old:1")], candidates=cand, mode="road")))
    assert await probe.ready(new, me) is None
    assert probe.counted == ["turn"]
    reply, said = await probe.done(new, me)
    assert reply.status == "zero_weight"  # type: ignore[union-attr]
    assert reply.arbiter == "turn"
    assert "weight 0" in said


async def test_weight_0_on_one_arbiter_is_not_ready_while_another_counts_the_old_one() -> None:
    watch = Watch()
    probe = CountedByArbiter("b", watch)  # type: ignore[arg-type]
    new = child("b", "behavior", 42)
    me = f"{HOST}:42"
    cand = [zero("b", me)]
    watch.queue.append(("k", report(1, [zero("b", "old:1")], candidates=cand)))
    speed = report(1, [entry("b", "old:1")], arbiter="speed")
    watch.queue.append(("k", speed))
    waiting = await probe.ready(new, me)
    assert waiting is not None
    assert "weight is 0" not in waiting
    watch.queue.append(("k", report(2, [entry("b", me)], arbiter="speed")))
    assert await probe.ready(new, me) is None
    assert probe.counted == ["speed"]
    assert probe.status == "valid"
