"""The receiver's vote contract over real Zenoh, from a foreign client.

A real arbiter process runs on loopback; the test process publishes votes
built with plain ``msgpack`` and ``struct`` from docs/protocol.md alone, as a
client in another language would, and reads the arbiter's reports and its
NodeStatus counters. Each test is one defect a protocol-only client found:
bad votes silencing good ones, an older vote winning within a cycle, key and
source not bound, stray senders counting by default.
"""

from __future__ import annotations

import asyncio
import math
import struct
import time
from pathlib import Path
from typing import Any

import msgpack  # type: ignore[import-untyped]
import pytest

from damn.messages import ArbiterReport, NodeStatus

from .harness import Cluster, Collector, open_cluster, statuses

pytestmark = pytest.mark.integration

ARBITER = "damn.arbiter:ArbiterNode"
N = 51
LO, HI = -0.125, 0.125


def votes_for(desired: float, width: float = 0.055) -> list[float]:
    """Votes peaking at curvature ``desired`` (the paper's Figure 3 shape)."""
    step = (HI - LO) / (N - 1)
    return [
        2.0 * math.exp(-((LO + i * step - desired) ** 2) / (2 * width**2)) - 1.0 for i in range(N)
    ]


def turn_votes(
    source: str,
    votes: list[float],
    *,
    seq: Any = 1,
    stamp_ns: int | None = None,
    instance: str = "foreign:1",
    ttl_s: float = 1.0,
) -> bytes:
    """A TurnVotes map as docs/protocol.md describes it, packed with plain msgpack."""
    return msgpack.packb(
        {
            "type": "TurnVotes",
            "v": 1,
            "header": {
                "source": source,
                "seq": seq,
                "stamp_ns": stamp_ns if stamp_ns is not None else time.time_ns(),
                "pose": {"x": 0.0, "y": 0.0, "theta": 0.0, "frame": "odom"},
                "ttl_s": ttl_s,
                "instance": instance,
            },
            "space": {"kind": "curvature", "lo": LO, "hi": HI, "n": N},
            "votes": struct.pack(f"<{len(votes)}f", *votes),
        },
        use_bin_type=True,
    )


async def status_info(c: Cluster, name: str = "turn", timeout: float = 30.0) -> dict[str, str]:
    """The arbiter's status, once it answers (a child starting on a busy machine is slow)."""
    assert c.bus is not None
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        replies = await c.bus.query(c.topics.node("arbiter", name), NodeStatus, timeout=2.0)
        if replies:
            return replies[0].info
        await asyncio.sleep(0.1)
    raise AssertionError("the arbiter never answered its status query")


async def counted(c: Cluster, want: dict[str, int]) -> dict[str, str]:
    """The arbiter's status info once its counters ``turn.<name>`` reach ``want`` (after
    10 s: as it is, for the test's own assertion to report)."""
    for _ in range(100):
        info = await status_info(c)
        if all(int(info.get(f"turn.{k}", "0")) >= n for k, n in want.items()):
            break
        await asyncio.sleep(0.1)
    return info


async def after_cycles(reports: Collector, n: int) -> None:
    """Wait for ``n`` more reports: the arbiter has cycled over what was sent before."""
    last = reports.last()
    seq = last.seq if last is not None else 0
    await reports.wait(lambda r: r.seq >= seq + n, what=f"{n} more reports")


class Foreign:
    """Raw publishers on vote keys, with an ever-increasing seq and stamp per key."""

    def __init__(self, c: Cluster) -> None:
        assert c.transport is not None
        self.c = c
        self.pubs: dict[str, Any] = {}
        self.seq: dict[str, int] = {}

    def put(self, key_name: str, data: bytes) -> None:
        key = f"{self.c.topics.prefix}/votes/turn/{key_name}"  # unchecked: may be a bad name
        if key not in self.pubs:
            assert self.c.transport is not None
            self.pubs[key] = self.c.transport.publisher(key, kind="data")
        self.pubs[key].put(data)

    def good(self, name: str, desired: float, key_name: str | None = None, **kw: Any) -> bytes:
        self.seq[name] = self.seq.get(name, 0) + 1
        data = turn_votes(name, votes_for(desired), seq=self.seq[name], **kw)
        self.put(key_name or name, data)
        return data

    async def keep_voting(self, name: str, desired: float, hz: float = 20.0) -> None:
        while True:
            self.good(name, desired)
            await asyncio.sleep(1.0 / hz)


async def start(c: Cluster, **turn: Any) -> tuple[Collector, Foreign]:
    assert c.bus is not None
    reports = Collector(c.bus, c.topics.report("turn"), ArbiterReport)
    c.node(ARBITER, "turn", rate_hz=5, turn=turn)
    await status_info(c)
    return reports, Foreign(c)


async def test_a_bad_vote_right_after_a_good_one_never_removes_the_behavior(
    port: int, tmp_path: Path
) -> None:
    async with open_cluster(port, tmp_path) as c:
        reports, f = await start(c, weights={"avoid": 1.0})
        await reports.wait(lambda r: True, what="a first report")
        bad_kinds = 0
        for i in range(15):  # 3 s at 5 Hz: every cycle sees a good vote and then a bad one
            f.good("avoid", 0.05)
            f.put("avoid", turn_votes("avoid", [2.0] * N, seq=10_000 + i))  # out of range
            f.put("avoid", turn_votes("avoid", votes_for(-0.1), seq=1.5))  # float seq
            f.put("avoid", turn_votes("avoid", votes_for(-0.1), stamp_ns=time.time_ns() - 10**8))
            bad_kinds += 3
            await asyncio.sleep(0.2)
        await after_cycles(reports, 3)
        got = reports.messages
        with_avoid = [r for r in got if "avoid" in statuses(r)]
        assert len(with_avoid) >= 10
        valid = [r for r in with_avoid if statuses(r)["avoid"] == "valid"]
        # The good vote is what counts: each report after the first vote has avoid valid
        # and commands near its 0.05, never the bad votes' -0.1.
        assert len(valid) >= len(with_avoid) - 1, [statuses(r) for r in with_avoid]
        assert all(abs(r.command - 0.05) < 0.01 for r in valid), [r.command for r in valid]
        info = await counted(c, {"votes_refused.range": 15, "votes_refused.schema": 15})
        assert int(info["turn.votes_refused.range"]) == 15, info
        assert int(info["turn.votes_refused.schema"]) == 15, info
        # The stale-stamped one is older than the good vote just kept: refused or superseded.
        older = int(info.get("turn.votes_refused.older", "0"))
        assert older + int(info["turn.votes_superseded"]) >= 15, info


async def test_every_refused_sample_is_counted_by_reason(port: int, tmp_path: Path) -> None:
    async with open_cluster(port, tmp_path) as c:
        _reports, f = await start(c)
        for i in range(20):  # 20 out-of-range votes within ~100 ms
            f.put("avoid", turn_votes("avoid", [1.5] * N, seq=i + 1))
            await asyncio.sleep(0.005)
        f.put("avoid", b"\x93\x01\x02")  # an array, not a map
        f.put("avoid", turn_votes("avoid", votes_for(0.0), seq=99) + b"\x00")  # trailing byte
        want = {"range": 20, "schema": 1, "not_msgpack": 1}
        info = await counted(c, {f"votes_refused.{r}": n for r, n in want.items()})
        assert int(info["turn.votes_refused.range"]) == 20, info
        assert int(info["turn.votes_refused.schema"]) == 1, info
        assert int(info["turn.votes_refused.not_msgpack"]) == 1, info
        assert info.get("turn.behaviors", "") == ""  # none of them was ever kept


async def test_the_newest_vote_wins_within_a_cycle_whatever_the_arrival_order(
    port: int, tmp_path: Path
) -> None:
    async with open_cluster(port, tmp_path) as c:
        reports, f = await start(c, smoothing_sigma_bins=0.0)
        t = time.time_ns()
        for k in range(10):
            t += 10**8
            # The newer vote (seq 2k+2, +0.1) goes out first, the older one (-0.1) right after.
            f.put("b", turn_votes("b", votes_for(0.1), seq=2 * k + 2, stamp_ns=t + 1))
            f.put("b", turn_votes("b", votes_for(-0.1), seq=2 * k + 1, stamp_ns=t))
            await asyncio.sleep(0.2)
        await after_cycles(reports, 2)
        valid = [r for r in reports.messages if statuses(r).get("b") == "valid"]
        assert len(valid) >= 5
        assert all(r.command == pytest.approx(0.1, abs=0.006) for r in valid), [
            r.command for r in valid
        ]


async def test_a_vote_counts_only_under_its_own_key(port: int, tmp_path: Path) -> None:
    async with open_cluster(port, tmp_path) as c:
        reports, f = await start(c, weights={"avoid": 1.0, "x": 1.0})
        task = asyncio.create_task(f.keep_voting("avoid", 0.0))
        try:
            await reports.wait(lambda r: statuses(r).get("avoid") == "valid", what="avoid valid")
            for _ in range(10):  # a sample on votes/turn/x claiming to be avoid
                f.good("avoid", 0.12, key_name="x")
                f.good("bad name", 0.12)  # a name outside the documented characters
                await asyncio.sleep(0.1)
            await after_cycles(reports, 2)
            recent = reports.messages[-5:]
            assert all(r.command == pytest.approx(0.0, abs=1e-3) for r in recent)
            assert all(set(statuses(r)) == {"avoid"} for r in recent)
            info = await counted(c, {"votes_refused.key": 10, "votes_refused.name": 10})
            assert int(info["turn.votes_refused.key"]) >= 10, info
            assert int(info["turn.votes_refused.name"]) >= 10, info
        finally:
            task.cancel()


async def test_unlisted_senders_count_only_with_an_explicit_default_weight(
    port: int, tmp_path: Path
) -> None:
    async with open_cluster(port, tmp_path) as c:
        reports, f = await start(c, weights={"avoid": 1.0})
        tasks = [
            asyncio.create_task(f.keep_voting("avoid", 0.0)),
            asyncio.create_task(f.keep_voting("stranger", -0.125)),
        ]
        try:
            rep = await reports.wait(
                lambda r: {"avoid", "stranger"} <= set(statuses(r)), what="both seen"
            )
            assert statuses(rep) == {"avoid": "valid", "stranger": "unknown"}
            assert rep.command == pytest.approx(0.0, abs=1e-3)
            info = await status_info(c)
            assert int(info["turn.status.unknown"]) >= 1
        finally:
            for task in tasks:
                task.cancel()
