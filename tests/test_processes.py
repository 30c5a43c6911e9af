"""Real processes over real Zenoh on loopback: typed exchange, garbage, death, shutdown."""

from __future__ import annotations

import asyncio
import json
import math
import os
import signal
import struct
from pathlib import Path

import msgspec
import pytest

from damn.messages import (
    ANY_CODEC,
    ArbiterReport,
    Codec,
    NodeStatus,
    Pose2D,
    SpaceSpec,
    TurnVotes,
    VoteHeader,
    encode,
    pack_f32,
)

from .harness import Collector, open_cluster, statuses

pytestmark = pytest.mark.integration


async def test_two_processes_exchange_typed_messages(port: int, tmp_path: Path) -> None:
    """A behavior process publishes TurnVotes; a `damn echo` process decodes them."""
    async with open_cluster(port, tmp_path) as c:
        echo = c.spawn("echo", ["-m", "damn", "echo", "damn/test/votes/**", "--count", "3"])
        # The talker votes until echo has counted three (echo prints only decoded messages),
        # whichever of the two is ready first: nothing to wait for in between.
        c.node("behaviors.scripted:Bump", "talker", desired=0.05, rate_hz=20)
        assert await asyncio.to_thread(c.reap, echo, 30) == 0
        lines = [json.loads(x) for x in echo.output().splitlines() if x.startswith("{")]
        assert len(lines) == 3
        for line in lines:
            assert line["key"] == "damn/test/votes/turn/talker"
            assert line["type"] == "TurnVotes"
            assert line["header"]["source"] == "talker"
            assert line["votes"]["n"] == 51
            assert line["votes"]["argmax"] == 35  # 0.05 1/m
        seqs = [x["header"]["seq"] for x in lines]
        assert seqs == sorted(seqs)


def _good_votes(source: str, n: int = 51) -> TurnVotes:
    import time

    return TurnVotes(
        header=VoteHeader(
            source=source, seq=1, stamp_ns=time.time_ns(), pose=Pose2D(x=0, y=0, theta=0)
        ),
        space=SpaceSpec(kind="curvature", lo=-0.125, hi=0.125, n=n),
        votes=pack_f32([0.0] * n),
    )


def _garbage() -> dict[str, list[bytes]]:
    good = msgspec.msgpack.decode(encode(_good_votes("evil")))

    def variant(**changes: object) -> bytes:
        d = json.loads(json.dumps(good, default=lambda b: None))
        d.update({k: v for k, v in good.items() if isinstance(v, bytes)})  # votes, veto
        d.update(changes)
        return msgspec.msgpack.encode(d)

    nan_votes = struct.pack("<51f", *([math.nan] + [0.0] * 50))
    return {
        "not_msgpack": [b"\xc1\xc1\xc1", b"\x81\xa4type"],  # bad opcode, truncated
        "schema": [variant(type="DriveCommand"), msgspec.msgpack.encode([1, 2, 3])],
        "version": [variant(v=99)],
        "length": [variant(votes=struct.pack("<50f", *([0.0] * 50)))],
        "nonfinite": [variant(votes=nan_votes)],
        "range": [variant(votes=struct.pack("<51f", *([2.0] * 51)))],
    }


async def test_garbage_is_counted_and_dropped_by_a_live_arbiter(port: int, tmp_path: Path) -> None:
    async with open_cluster(port, tmp_path) as c:
        assert c.bus is not None
        assert c.transport is not None
        reports = Collector(c.bus, c.topics.report("turn"), ArbiterReport)
        try:
            c.node("damn.arbiter:ArbiterNode", "turn", rate_hz=20)
            c.node("behaviors.scripted:Bump", "good", desired=0.05, rate_hz=20)
            await reports.wait(lambda r: statuses(r) == {"good": "valid"}, what="good valid")
            garbage = _garbage()
            # One key per payload: the arbiter keeps only the newest sample per behavior
            # key, so garbage repeated on one key would partly be superseded unseen.
            for r in range(5):
                for reason, payloads in garbage.items():
                    for i, p in enumerate(payloads):
                        key = c.topics.votes("turn", f"evil-{reason}-{i}-{r}")
                        c.transport.publisher(key).put(p)
                await asyncio.sleep(0.05)  # paced in rounds (no burst to drop), not a wait
            codec: Codec[NodeStatus] = Codec(NodeStatus)

            async def arbiter_stats() -> dict[str, int]:
                assert c.transport is not None
                replies = await c.transport.query(c.topics.node("arbiter", "turn"), timeout=2)
                return codec.decode(replies[0][1]).stats if replies else {}

            for _ in range(100):
                stats = await arbiter_stats()
                if all(
                    stats.get(f"decode_errors.{r}", 0) >= 5 * len(p) for r, p in garbage.items()
                ):
                    break
                await asyncio.sleep(0.1)
            for reason, payloads in garbage.items():
                assert stats[f"decode_errors.{reason}"] == 5 * len(payloads), reason
            # Still serving good votes, and the garbage never reached fusion.
            seq = reports.last().seq
            rep = await reports.wait(lambda r: r.seq > seq + 3, what="more reports")
            assert statuses(rep) == {"good": "valid"}
            assert rep.command == pytest.approx(0.05, abs=1e-3)
        finally:
            reports.close()


async def test_sigkilled_process_token_disappears(port: int, tmp_path: Path) -> None:
    async with open_cluster(port, tmp_path) as c:
        assert c.transport is not None
        watch = c.transport.watch_liveliness(c.topics.alive_all())
        b = c.node("behaviors.scripted:Bump", "victim")
        ev = await asyncio.wait_for(watch.recv(), 20)
        assert (ev.key, ev.alive) == ("damn/test/alive/behavior/victim", True)
        c.kill(b, signal.SIGKILL)
        ev = await asyncio.wait_for(watch.recv(), 20)
        assert (ev.key, ev.alive) == ("damn/test/alive/behavior/victim", False)
        assert c.reap(b) == -signal.SIGKILL
        watch.close()


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
async def test_graceful_shutdown_closes_session(port: int, tmp_path: Path, sig: int) -> None:
    async with open_cluster(port, tmp_path) as c:
        assert c.transport is not None
        watch = c.transport.watch_liveliness(c.topics.alive_all())
        b = c.node("damn.arbiter:ArbiterNode", "turn")
        ev = await asyncio.wait_for(watch.recv(), 20)
        assert ev.alive
        replies: list[tuple[str, bytes]] = []
        for _ in range(50):  # the queryable's route may trail the token by a moment
            replies = await c.transport.query(c.topics.node("arbiter", "turn"), timeout=2)
            if replies:
                break
            await asyncio.sleep(0.1)
        status = ANY_CODEC.decode(replies[0][1])
        assert isinstance(status, NodeStatus)
        assert status.pid == b.proc.pid
        c.kill(b, sig)
        ev = await asyncio.wait_for(watch.recv(), 20)
        assert not ev.alive  # token undeclared on the way out
        assert await asyncio.to_thread(c.reap, b, 20) == 0
        # No child left behind: the process group is gone.
        with pytest.raises(ProcessLookupError):
            os.killpg(b.proc.pid, 0)
        assert "Traceback" not in b.output()
        watch.close()


async def test_record_and_inspect_commands(port: int, tmp_path: Path) -> None:
    """`damn record` writes an MCAP file of live votes; `damn inspect` summarizes it."""
    import subprocess
    import sys

    out = tmp_path / "votes.mcap"
    async with open_cluster(port, tmp_path) as c:
        rec = c.spawn(
            "record", ["-m", "damn", "record", "damn/test/votes/**", "--count", "5", "-o", str(out)]
        )
        # The talker votes until the recorder has five, whichever of the two is ready first.
        c.node("behaviors.scripted:Bump", "talker", desired=0.05, rate_hz=20)
        assert await asyncio.to_thread(c.reap, rec, 30) == 0, rec.output()
    r = await asyncio.to_thread(
        subprocess.run,
        [sys.executable, "-m", "damn", "inspect", str(out)],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    assert summary["messages"] == 5
    assert summary["bad"] == 0
    assert summary["keys"]["damn/test/votes/turn/talker"]["types"] == {"TurnVotes": 5}
