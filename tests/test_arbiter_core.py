"""Arbitration cores without a bus: validity, strategies, speed rule, on-arrival cycling."""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator

import numpy as np
import pytest

from damn.arbiter import ArbiterConfig, ArbiterNode, SpeedCore, TurnCore
from damn.behavior import space_spec
from damn.bus import Bus
from damn.clock import ManualClock
from damn.messages import (
    ArbiterReport,
    Pose2D,
    SpaceSpec,
    SpeedVotes,
    TurnCommand,
    TurnVotes,
    VoteHeader,
    WeightTable,
    pack_f32,
)
from damn.node import serve
from damn.spaces import bump, curvature_space
from damn.transport import MemoryNetwork, MemoryTransport

from .conftest import wait_for

NS = 1_000_000_000
T0 = 1_800_000_000 * NS
SPACE = curvature_space(51, 0.125)
ORIGIN = Pose2D(x=0.0, y=0.0, theta=0.0)


def tv(
    name: str,
    desired: float,
    *,
    stamp: int = T0,
    ttl: float = 1.0,
    pose: Pose2D = ORIGIN,
    space: SpaceSpec | None = None,
    seq: int = 1,
    instance: str = "",
) -> TurnVotes:
    spec = space or space_spec(SPACE)
    votes = bump(SPACE, desired, 0.055) if spec.n == SPACE.n else np.zeros(spec.n)
    return TurnVotes(
        header=VoteHeader(
            source=name, seq=seq, stamp_ns=stamp, pose=pose, ttl_s=ttl, instance=instance
        ),
        space=spec,
        votes=pack_f32(votes),
    )


def statuses(
    core: TurnCore | SpeedCore, now: int = T0, pose: Pose2D | None = ORIGIN
) -> dict[str, str]:
    return {b.name: b.status for b in core.cycle(now, pose).report.behaviors}


def test_figure3_through_the_core() -> None:
    core = TurnCore("turn", ArbiterConfig(weights={"a": 0.8, "b": 0.2}))
    core.offer(tv("a", 0.04), T0)
    core.offer(tv("b", 0.0), T0)
    r = core.cycle(T0, ORIGIN)
    assert r.command == pytest.approx(0.0330, abs=5e-5)
    assert r.report.chosen_bin == 32
    assert r.report.status == "ok"


def test_every_invalid_status_is_reported_and_not_counted() -> None:
    core = TurnCore(
        "turn",
        ArbiterConfig(
            weights={"ok": 1, "zero": 0, "old": 1, "far": 1, "turned": 1, "ahead": 1, "grid": 1},
            default_weight=0,
        ),
    )
    core.offer(tv("ok", 0.05), T0)
    core.offer(tv("zero", -0.1), T0)
    core.offer(tv("old", -0.1, stamp=T0 - 2 * NS), T0)
    core.offer(tv("far", -0.1, pose=Pose2D(x=5.0, y=0.0, theta=0.0)), T0)
    core.offer(tv("turned", -0.1, pose=Pose2D(x=0.0, y=0.0, theta=1.0)), T0)
    core.offer(tv("ahead", -0.1, stamp=T0 + NS), T0)
    core.offer(tv("grid", -0.1, space=SpaceSpec(kind="curvature", lo=-0.125, hi=0.125, n=21)), T0)
    core.offer(tv("stranger", -0.1), T0)
    r = core.cycle(T0, ORIGIN)
    assert {b.name: b.status for b in r.report.behaviors} == {
        "ok": "valid",
        "zero": "zero_weight",
        "old": "stale",
        "far": "pose",
        "turned": "pose",
        "ahead": "future",
        "grid": "space",
        "stranger": "unknown",
    }
    assert r.command == pytest.approx(0.05, abs=2e-3)
    assert r.valid == ["ok"]


def test_no_valid_votes_gives_no_command() -> None:
    core = TurnCore("turn", ArbiterConfig())
    core.offer(tv("a", 0.0, stamp=T0 - 5 * NS), T0)
    r = core.cycle(T0, ORIGIN)
    assert r.command is None
    assert r.report.status == "no_valid_votes"


def test_weight_tables_apply_by_version_and_keep_state() -> None:
    core = TurnCore("turn", ArbiterConfig())
    core.offer(tv("a", 0.1), T0)
    core.offer(tv("b", -0.1), T0)
    assert core.store.apply_table(
        WeightTable(arbiter="turn", mode="m1", version=5, weights={"a": 1.0, "b": 0.0})
    )
    assert not core.store.apply_table(
        WeightTable(arbiter="turn", mode="old", version=4, weights={})
    )
    assert not core.store.apply_table(WeightTable(arbiter="other", mode="x", version=9, weights={}))
    r = core.cycle(T0, ORIGIN)
    assert r.command == pytest.approx(0.1, abs=2e-3)
    assert core.store.mode == "m1"
    assert set(core.latest) == {"a", "b"}  # votes survive a table change


def test_a_new_instance_takes_the_name_at_its_first_valid_cycle() -> None:
    core = TurnCore("turn", ArbiterConfig())
    core.offer(tv("a", 0.1, instance="old"), T0)
    core.offer(tv("a", -0.1, instance="new", stamp=T0 + 1), T0)
    assert core.latest["a"].msg.header.instance == "old"  # a candidate until a cycle
    r = core.cycle(T0 + 2, ORIGIN)
    assert core.latest["a"].msg.header.instance == "new"
    assert core.store.handovers == 1
    assert r.valid == ["a"]  # counted at once
    assert r.command == pytest.approx(-0.1, abs=2e-3)
    assert core.offer(tv("a", 0.1, instance="old", stamp=T0 + 3), T0) == "swapped"
    later = T0 + 2 * NS  # the new one fell silent: the old one takes the name back
    assert core.offer(tv("a", 0.1, instance="old", stamp=later), later) is None
    assert core.latest["a"].msg.header.instance == "old"


def test_a_replacement_that_would_not_count_never_takes_the_name() -> None:
    core = TurnCore("turn", ArbiterConfig(weights={"a": 1.0}))
    wrong = SpaceSpec(kind="curvature", lo=-0.125, hi=0.125, n=21)
    t = T0
    for i in range(20):  # 2 s of both voting: the old one at 0.1, the new one over 21 bins
        t = T0 + i * NS // 10
        core.offer(tv("a", 0.1, stamp=t, seq=i + 1, instance="old"), t)
        core.offer(tv("a", 0.0, stamp=t, seq=i + 1, instance="new", space=wrong), t)
        r = core.cycle(t, ORIGIN)
        assert r.valid == ["a"]
        assert r.command == pytest.approx(0.1, abs=2e-3)
        (waiting,) = r.report.candidates
        assert (waiting.name, waiting.instance, waiting.status) == ("a", "new", "space")
    assert core.latest["a"].msg.header.instance == "old"
    assert core.store.handovers == 0
    later = t + 2 * NS  # the replacement stopped: it is dropped once its vote is stale
    core.offer(tv("a", 0.1, stamp=later, seq=99, instance="old"), later)
    assert core.cycle(later, ORIGIN).report.candidates == []


def test_forget_ignores_votes_sent_before_the_death() -> None:
    core = TurnCore("turn", ArbiterConfig())
    core.offer(tv("a", 0.1, stamp=T0), T0)
    assert core.forget("a", T0 + 10)
    core.offer(tv("a", 0.1, stamp=T0 + 5, seq=2), T0 + 20)  # in flight when it died
    assert "a" not in core.latest
    core.offer(tv("a", 0.1, stamp=T0 + 30, seq=1), T0 + 30)  # a restarted process
    assert "a" in core.latest


def test_priority_and_average_baselines() -> None:
    left, right = tv("left", 0.08), tv("right", -0.08)
    pr = TurnCore("turn", ArbiterConfig(strategy="priority", priorities={"left": 2, "right": 1}))
    av = TurnCore("turn", ArbiterConfig(strategy="average"))
    fu = TurnCore("turn", ArbiterConfig(strategy="fusion", smoothing_sigma_bins=0.0))
    for core in (pr, av, fu):
        core.offer(left, T0)
        core.offer(right, T0)
    assert pr.cycle(T0, ORIGIN).command == pytest.approx(0.08, abs=1e-6)
    assert av.cycle(T0, ORIGIN).command == pytest.approx(0.0, abs=1e-6)  # satisfies nobody
    # Fusion commits to one side (the overlap of the two bumps pulls the peak inward a bit).
    assert abs(fu.cycle(T0, ORIGIN).command or 0.0) > 0.06


def test_speed_min_of_max_and_bins() -> None:
    core = SpeedCore("speed", ArbiterConfig(max_speed=2.0))
    h = lambda n, s=T0: VoteHeader(source=n, seq=1, stamp_ns=s, pose=ORIGIN)  # noqa: E731
    assert core.cycle(T0, None).command is None
    core.offer(SpeedVotes(header=h("cruise"), max_speed=1.5), T0)
    core.offer(SpeedVotes(header=h("slow"), max_speed=0.4), T0)
    core.offer(SpeedVotes(header=h("gone", T0 - 5 * NS), max_speed=0.1), T0)
    assert core.cycle(T0, None).command == pytest.approx(0.4)
    bins = SpeedCore(
        "speed", ArbiterConfig(max_speed=2.0, speed_mode="bins", bins=21, smoothing_sigma_bins=0)
    )
    spec = SpaceSpec(kind="speed", lo=0.0, hi=2.0, n=21)
    v = np.full(21, -1.0)
    v[10] = 1.0  # 1.0 m/s
    bins.offer(SpeedVotes(header=h("a"), space=spec, votes=pack_f32(v)), T0)
    bins.offer(SpeedVotes(header=h("limit"), max_speed=0.3), T0)  # not a bins vote
    r = bins.cycle(T0, None)
    assert r.command == pytest.approx(1.0)
    assert {b.name: b.status for b in r.report.behaviors}["limit"] == "space"


@pytest.mark.parametrize(("min_speed", "expected"), [(0.0, 0.0), (-0.5, -0.4), (-0.2, -0.2)])
def test_a_negative_maximum_reverses_only_as_far_as_min_speed(
    min_speed: float, expected: float
) -> None:
    core = SpeedCore("speed", ArbiterConfig(max_speed=2.0, min_speed=min_speed))
    h = lambda n: VoteHeader(source=n, seq=1, stamp_ns=T0, pose=ORIGIN)  # noqa: E731
    core.offer(SpeedVotes(header=h("cruise"), max_speed=1.5), T0)
    core.offer(SpeedVotes(header=h("reverse"), max_speed=-0.4), T0)
    assert core.cycle(T0, None).command == pytest.approx(expected)
    assert core.space.lo == min_speed


def test_min_speed_above_zero_is_refused() -> None:
    with pytest.raises(ValueError, match="min_speed"):
        ArbiterConfig(min_speed=0.1)


@contextlib.asynccontextmanager
async def on_arrival_turn_arbiter() -> AsyncIterator[tuple[ArbiterNode, Bus]]:
    """An on-arrival turn arbiter in namespace ``t`` over the in-memory transport, and
    a bus beside it; running once the context is entered."""
    net = MemoryNetwork()
    arb = ArbiterNode("turn", ns="t", kind="turn", rate_hz=1.0, on_arrival=True, min_interval_s=0.0)
    task = asyncio.create_task(serve(arb, MemoryTransport(net), clock=ManualClock(T0)))
    try:
        await wait_for(lambda: hasattr(arb, "_wake"), what="arbiter running")
        yield arb, Bus(MemoryTransport(net))
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)


async def test_on_arrival_arbiter_fuses_as_votes_come() -> None:
    async with on_arrival_turn_arbiter() as (_arb, bus):
        cmds = bus.subscribe("damn/t/cmd/turn", TurnCommand)
        reports = bus.subscribe("damn/t/report/turn", ArbiterReport)
        pub = bus.publisher("damn/t/votes/turn/a", TurnVotes)
        for i, desired in enumerate((0.05, -0.05, 0.1)):
            pub.publish(tv("a", desired, seq=i + 1, stamp=T0 + i))
            _, cmd = await asyncio.wait_for(cmds.recv(), 5)  # no clock tick needed
            assert cmd.curvature == pytest.approx(desired, abs=2e-3)
        assert reports.drain()


async def test_another_behaviors_vote_on_a_key_is_refused_and_degrades_the_arbiter() -> None:
    """A vote whose source is not the behavior its key names (what a stale Zenoh key
    mapping delivers after a reconnect) is refused as ``key`` and the arbiter's status
    says it is degraded; a vote on its own key still counts."""
    async with on_arrival_turn_arbiter() as (arb, bus):
        cmds = bus.subscribe("damn/t/cmd/turn", TurnCommand)
        assert arb.health() == "ok"
        bus.publisher("damn/t/votes/turn/avoid", TurnVotes).publish(tv("seek", 0.1))
        await wait_for(lambda: arb.stores[0].refused["key"] == 1, what="the vote refused as key")
        assert arb.stores[0].kept == {}
        assert arb.health() == (
            "degraded: TurnVotes from 'seek' on damn/t/votes/turn/avoid "
            "(expects TurnVotes from 'avoid')"
        )
        bus.publisher("damn/t/votes/turn/seek", TurnVotes).publish(tv("seek", 0.1, seq=2))
        _, cmd = await asyncio.wait_for(cmds.recv(), 5)
        assert cmd.curvature == pytest.approx(0.1, abs=2e-3)
