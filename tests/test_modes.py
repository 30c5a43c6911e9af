"""Mode manager: pure transitions, the exclusive-group invariant, arbiters picking up modes."""

from __future__ import annotations

import asyncio
import json
import math
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from damn.arbiter import ArbiterNode
from damn.bus import Bus
from damn.messages import Pose2D, SpeedCommand, VehicleState, WeightTable
from damn.modes import (
    ModeManager,
    ModesSpec,
    Watch,
    exclusive_violations,
    next_mode,
    weight_tables,
)
from damn.node import serve
from damn.testing import wait_all_idle
from damn.topics import Topics
from damn.transport import MemoryNetwork, MemoryTransport

from .conftest import wait_for

SPEC: dict[str, Any] = {
    "initial": "road",
    "exclusive": [["teleop", "planner"]],
    "table": {
        "road": {"turn": {"avoid": 1.0, "road": 1.0, "planner": 0.5}},
        "offroad": {"turn": {"avoid": 1.0, "planner": 1.0}},
        "manual": {"turn": {"avoid": 1.0, "teleop": 1.0}},
    },
    "transitions": [
        {"from": "road", "event": "road_lost", "to": "offroad"},
        {"from": "offroad", "event": "road_found", "to": "road"},
        {"from": "*", "event": "operator", "to": "manual"},
        {"from": "manual", "event": "resume", "to": "road"},
    ],
}


def test_transitions_are_pure_data() -> None:
    spec = ModesSpec.model_validate(SPEC)
    assert next_mode(spec, "road", "road_lost") == "offroad"
    assert next_mode(spec, "offroad", "road_lost") == "offroad"  # no transition: stay
    assert next_mode(spec, "offroad", "operator") == "manual"  # wildcard source
    assert weight_tables(spec, "manual") == {"turn": {"avoid": 1.0, "teleop": 1.0}}


@settings(max_examples=200, deadline=None)
@given(
    st.lists(
        st.sampled_from(["road_lost", "road_found", "operator", "resume", "noise"]), max_size=40
    )
)
def test_exclusive_invariant_holds_across_every_transition(events: list[str]) -> None:
    spec = ModesSpec.model_validate(SPEC)
    mode = spec.initial
    for ev in events:
        mode = next_mode(spec, mode, ev)
        assert exclusive_violations(spec, weight_tables(spec, mode)) == []


async def test_operator_override_cannot_break_exclusive_group() -> None:
    mm = ModeManager("modes", ns="t", modes=SPEC)
    t = MemoryTransport()
    task = asyncio.create_task(serve(mm, t))
    await wait_for(lambda: hasattr(mm, "_pubs"))
    mm.set_mode("manual", "test")
    with pytest.raises(ValueError, match="mutually exclusive"):
        mm.set_weight("turn", "planner", 0.3)
    reply = json.loads(
        mm._control(
            "",
            json.dumps(
                {"op": "set_weight", "arbiter": "turn", "behavior": "planner", "value": 1}
            ).encode(),
        )
    )
    assert reply["ok"] is False
    assert "exclusive" in reply["error"]
    mm.set_weight("turn", "teleop", 2.0)
    assert mm.tables()["turn"]["teleop"] == 2.0
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task
    t.close()


async def test_arbiter_applies_mode_change_next_cycle_and_restarted_arbiter_asks() -> None:
    from damn.clock import ManualClock

    net = MemoryNetwork()
    clock = ManualClock(10**18)
    mm = ModeManager("modes", ns="t", modes=SPEC)
    mm_task = asyncio.create_task(serve(mm, MemoryTransport(net), clock=clock))
    await wait_for(lambda: hasattr(mm, "_pubs"))

    async def start_arbiter() -> tuple[ArbiterNode, asyncio.Task[None]]:
        arb = ArbiterNode("turn", ns="t", kind="turn", rate_hz=10)
        task = asyncio.create_task(serve(arb, MemoryTransport(net), clock=clock))
        await wait_for(lambda: arb.stores[0].weights_version >= 0, what="table fetched at start")
        return arb, task

    arb, arb_task = await start_arbiter()
    core, store = arb.cores[0], arb.stores[0]
    assert store.mode == "road"
    assert store.weights == SPEC["table"]["road"]["turn"]
    await wait_all_idle()  # the arbiter's first cycle (at start, on the manual clock) is done
    before = core.seq
    mm.set_mode("offroad", "test")
    await wait_all_idle()
    for _ in range(3):
        clock.advance(0.1)
        await wait_all_idle()
    await wait_for(lambda: store.mode == "offroad", what="offroad applied")
    assert core.seq <= before + 3  # applied within the next cycles, state kept
    arb_task.cancel()
    await asyncio.gather(arb_task, return_exceptions=True)
    # A restarted arbiter picks up the current mode at once (it asks the manager).
    arb2, arb2_task = await start_arbiter()
    assert arb2.stores[0].mode == "offroad"
    arb2_task.cancel()
    mm_task.cancel()
    await asyncio.gather(arb2_task, mm_task, return_exceptions=True)


# ----------------------------------------------------------------------- zones, recovery

WATCHED: dict[str, Any] = {
    "initial": "road",
    "exclusive": [["back_out", "avoid"]],
    "table": {
        "road": {"turn": {"avoid": 1.0}, "speed": {"cruise": 1.0}},
        "approach": {"turn": {"avoid": 1.0}, "speed": {"cruise": 1.0}},
        "recovery": {"turn": {"back_out": 1.0}, "speed": {"reverse": 1.0}},
    },
    "transitions": [{"from": "road", "event": "near_goal", "to": "approach"}],
    "zones": [{"event": "near_goal", "center": [40.0, 0.0], "radius_m": 6.0}],
    "recovery": {
        "mode": "recovery",
        "goal": [40.0, 0.0],
        "stall_s": 4.0,
        "progress_m": 0.5,
        "stopped_s": 2.0,
        "back_m": 1.0,
        "timeout_s": 8.0,
    },
}


def _stall(w: Watch, mode: str, t0: float, t1: float, x: float = 30.0) -> list[str]:
    """Hold the vehicle at ``x`` with the speed command at 0 from t0 to t1 (10 Hz), until
    the first event (the manager changes the mode then)."""
    for i in range(round((t1 - t0) * 10) + 1):
        t = t0 + i / 10
        w.pose(t, x, 0.0)
        w.speed_command(t, 0.0)
        events = [e for e, _ in w.check(mode)]
        if events:
            return events
    return []


def test_stuck_needs_both_no_progress_and_a_held_stop() -> None:
    w = Watch(ModesSpec.model_validate(WATCHED))
    assert _stall(w, "road", 0.0, 3.9) == []  # not yet stall_s
    assert _stall(w, "road", 4.0, 4.0) == ["stuck"]
    assert w.left == "road"
    assert w.recoveries == 1
    # Creeping toward the goal is progress, whatever the speed command says.
    w = Watch(ModesSpec.model_validate(WATCHED))
    for i in range(100):
        t = i / 10
        w.pose(t, 20.0 + 0.2 * t, 0.0)
        w.speed_command(t, 0.0)
        assert w.check("road") == []
    # Standing still while the arbiter commands motion (e.g. pushing a wall) is not
    # "held at zero by the speed arbiter".
    w = Watch(ModesSpec.model_validate(WATCHED))
    for i in range(100):
        w.pose(i / 10, 30.0, 0.0)
        w.speed_command(i / 10, 0.3)
        assert w.check("road") == []


def test_stopped_at_the_goal_is_arrived_not_stuck() -> None:
    """goal_approach holds the speed at zero on the goal: that is the mission's end, not
    a lack of progress (the demo under `damn up` backed out and came back for ever)."""
    w = Watch(ModesSpec.model_validate(WATCHED))
    assert _stall(w, "approach", 0.0, 0.0, x=39.4) == ["near_goal"]  # the 6 m zone
    assert _stall(w, "approach", 0.1, 30.0, x=39.4) == []  # stopped 0.6 m from the goal
    assert w.recoveries == 0
    assert _stall(w, "approach", 30.1, 40.0, x=38.8) == ["stuck"]  # 1.2 m: short of it
    short = {**WATCHED, "recovery": {**WATCHED["recovery"], "arrived_m": 0.5}}
    w = Watch(ModesSpec.model_validate(short))
    assert _stall(w, "approach", 0.0, 0.0, x=39.4) == ["near_goal"]
    assert _stall(w, "approach", 0.1, 10.0, x=39.4) == ["stuck"]


def test_recovery_hands_back_after_backing_out_or_on_timeout() -> None:
    w = Watch(ModesSpec.model_validate(WATCHED))
    assert _stall(w, "road", 0.0, 4.0)[-1] == "stuck"
    w.pose(4.5, 29.5, 0.0)
    assert w.check("recovery") == []  # 0.5 m of 1.0
    w.pose(5.0, 28.9, 0.1)
    assert [e for e, _ in w.check("recovery")] == ["recovered"]
    # A fresh stall window afterwards: no immediate second recovery.
    assert _stall(w, "road", 5.1, 8.9, x=28.9) == []
    assert _stall(w, "road", 9.0, 9.2, x=28.9) == ["stuck"]
    t_stuck = w.entered[0] if w.entered else math.nan
    # Blocked behind too: the timeout hands back.
    assert _stall(w, "recovery", 9.3, t_stuck + 7.9, x=28.9) == []
    assert _stall(w, "recovery", t_stuck + 8.0, t_stuck + 8.2, x=28.9) == ["recovered"]
    assert w.recoveries == 2


def test_a_zone_fires_on_each_entry() -> None:
    w = Watch(ModesSpec.model_validate({**WATCHED, "recovery": None}))
    seen = []
    for t, x in enumerate([30.0, 33.0, 33.9, 34.5, 36.0, 33.0, 35.0]):
        w.pose(float(t), x, 0.0)
        seen.append([e for e, _ in w.check("road")])
    assert seen == [[], [], [], ["near_goal"], [], [], ["near_goal"]]


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"recovery": {"mode": "nope", "goal": [0, 0]}}, "recovery.mode: unknown mode 'nope'"),
        ({"recovery": {"mode": "road", "goal": [0, 0]}}, "must not be the initial mode"),
        ({"zones": [{"event": "e", "center": [0, 0], "radius_m": 0}]}, "radius_m"),
        ({"recovery": {"mode": "recovery", "goal": [0, 0], "stall_s": -1}}, "stall_s"),
    ],
)
def test_bad_zones_and_recovery_are_refused(change: dict[str, Any], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        ModesSpec.model_validate({**WATCHED, **change})


async def test_the_manager_switches_to_recovery_and_back() -> None:
    from damn.clock import ManualClock

    net = MemoryNetwork()
    clock = ManualClock(10**18)
    mm = ModeManager("modes", ns="t", modes=WATCHED, watch_hz=10)
    task = asyncio.create_task(serve(mm, MemoryTransport(net), clock=clock))
    await wait_for(lambda: hasattr(mm, "_pubs"))
    bus = Bus(MemoryTransport(net))
    topics = Topics("t")
    state = bus.publisher(topics.state("vehicle"), VehicleState)
    speed = bus.publisher(topics.cmd("speed"), SpeedCommand)
    tables = bus.subscribe(topics.weights("turn"), WeightTable, capacity=100)

    async def drive(seconds: float, x: float, v: float) -> None:
        for _ in range(round(seconds * 10)):
            now = clock.now_ns()
            state.publish(
                VehicleState(stamp_ns=now, pose=Pose2D(x=x, y=0.0, theta=0.0), speed=0, curvature=0)
            )
            speed.publish(SpeedCommand(source="arbiter", seq=0, stamp_ns=now, speed=v))
            await wait_all_idle()  # every delivery and wake-up done
            clock.advance(0.1)
            await wait_all_idle()

    await drive(3.0, 30.0, 0.0)
    assert mm.mode == "road"
    await drive(3.0, 30.0, 0.0)
    await wait_for(lambda: mm.mode == "recovery", what="recovery")
    await wait_for(
        lambda: any(m.weights == {"back_out": 1.0} for _, m in tables.drain()),
        what="the recovery table published",
    )
    await drive(1.0, 28.8, -0.4)
    await wait_for(lambda: mm.mode == "road", what="handed back")
    assert mm.info()["recoveries"] == "1"
    await drive(0.5, 35.0, 1.0)
    await wait_for(lambda: mm.mode == "approach", what="the zone's phase")
    task.cancel()
    await asyncio.gather(task, return_exceptions=True)
