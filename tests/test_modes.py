"""Mode manager: pure transitions, the exclusive-group invariant, arbiters picking up modes."""

from __future__ import annotations

import asyncio
import json
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from damn.arbiter import ArbiterNode
from damn.modes import ModeManager, ModesSpec, exclusive_violations, next_mode, weight_tables
from damn.node import serve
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
    assert reply["ok"] is False and "exclusive" in reply["error"]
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
    assert store.mode == "road" and store.weights == SPEC["table"]["road"]["turn"]
    before = core.seq
    mm.set_mode("offroad", "test")
    await asyncio.sleep(0)
    for _ in range(3):
        clock.advance(0.1)
        await asyncio.sleep(0.01)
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
