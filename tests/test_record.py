"""Recording to MCAP and replaying: layout, bit-exact payloads, order, Ctrl-C, real Zenoh."""

from __future__ import annotations

import asyncio
import csv
import io
import json
import time
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

import damn.record.replaying
from damn.messages import (
    ANY_CODEC,
    ArbiterReport,
    BehaviorEntry,
    DriveCommand,
    Message,
    Pose2D,
    SpaceSpec,
    SpeedVotes,
    TurnVotes,
    VoteHeader,
    WeightTable,
    encode,
    pack_f32,
    to_builtins,
)
from damn.record import (
    LAYOUT,
    RAW_SUFFIX,
    RecordStats,
    export_csv,
    ns_remap,
    record,
    replay,
    summarize,
)
from damn.transport import MemoryNetwork, MemoryTransport, open_zenoh
from damn.transport.base import RawSubscription

from .conftest import wait_for
from .harness import open_cluster

STAMP = 1_700_000_000_123_456_789
GARBAGE = b"\xc1\xc1\xc1"  # not MessagePack at all


def _header(source: str, seq: int = 1) -> VoteHeader:
    return VoteHeader(source=source, seq=seq, stamp_ns=STAMP + seq, pose=Pose2D(x=1, y=2, theta=0))


def _samples() -> list[tuple[str, bytes, Message | None]]:
    """(key, payload, message or None for garbage), in publication order."""
    space = SpaceSpec(kind="curvature", lo=-0.125, hi=0.125, n=5)
    msgs: list[tuple[str, Message | None]] = [
        (
            "damn/t/votes/turn/a",
            TurnVotes(header=_header("a", 1), space=space, votes=pack_f32([-1, -0.5, 0, 0.5, 1])),
        ),
        ("damn/t/votes/speed/b", SpeedVotes(header=_header("b", 2), max_speed=1.5)),
        ("damn/t/votes/turn/evil", None),
        (
            "damn/t/cmd/drive",
            DriveCommand(source="drive", seq=7, stamp_ns=STAMP + 7, curvature=0.05, speed=1.0),
        ),
        (
            "damn/t/weights/turn",
            WeightTable(arbiter="turn", mode="go", version=3, weights={"a": 1}),
        ),
        (
            "damn/t/report/turn",
            ArbiterReport(
                arbiter="turn",
                seq=9,
                stamp_ns=STAMP + 9,
                strategy="sum",
                status="ok",
                space=space,
                behaviors=[BehaviorEntry(name="a", status="valid", weight=1.0, age_s=0.01)],
                weighted=pack_f32([0, 0.25, 0.5, 0.25, 0]),
                chosen_bin=2,
                command=0.0,
            ),
        ),
        (
            "damn/t/votes/turn/a",
            TurnVotes(header=_header("a", 3), space=space, votes=pack_f32([0.0, 0, 1, 0, 0])),
        ),
    ]
    return [(k, GARBAGE if m is None else encode(m), m) for k, m in msgs]


async def _record_samples(
    path: Path, **kwargs: Any
) -> tuple[RecordStats, list[tuple[str, bytes, Message | None]]]:
    """Record :func:`_samples` published on a memory network; return stats and what was sent."""
    net = MemoryNetwork()
    rec_t, pub_t = MemoryTransport(net), MemoryTransport(net)
    samples = _samples()
    ready = asyncio.Event()
    seen: list[tuple[str, Message | None]] = []
    task = asyncio.create_task(
        record(
            rec_t,
            "damn/t/**",
            path,
            duration_s=None,
            max_messages=len(samples),
            on_message=lambda k, m, _s: seen.append((k, m)),
            ready=ready,
            **kwargs,
        )
    )
    await asyncio.wait_for(ready.wait(), 5)
    pubs = {k: pub_t.publisher(k) for k, _, _ in samples}
    for key, payload, _ in samples:
        pubs[key].put(payload)
    stats = await asyncio.wait_for(task, 10)
    assert [k for k, _ in seen] == [k for k, _, _ in samples]
    assert [m is None for _, m in seen] == [m is None for _, _, m in samples]
    rec_t.close()
    pub_t.close()
    return stats, samples


def _read(path: Path) -> tuple[Any, list[tuple[Any, Any, Any]]]:
    """The summary and every (schema, channel, message) of ``path``, in file order."""
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        items = list(reader.iter_messages(log_time_order=False))
    return summary, items


_JSON_TYPES: dict[str, Any] = {
    "object": dict,
    "array": list,
    "string": str,
    "number": (int, float),
    "integer": int,
    "boolean": bool,
    "null": type(None),
}


def _conforms(value: Any, schema: dict[str, Any], where: str = "$") -> None:
    """A small JSON Schema check (type, properties, required, items, enum)."""
    types = schema.get("type")
    if types is not None:
        allowed: tuple[type, ...] = ()
        for name in [types] if isinstance(types, str) else types:
            t = _JSON_TYPES[name]
            allowed += t if isinstance(t, tuple) else (t,)
        assert isinstance(value, allowed), f"{where}: {value!r} is not {types}"
    if "enum" in schema:
        assert value in schema["enum"], where
    if isinstance(value, dict) and "properties" in schema:
        assert set(schema.get("required", [])) <= set(value), where
        for k, v in value.items():
            assert k in schema["properties"], f"{where}.{k} not in the schema"
            _conforms(v, schema["properties"][k], f"{where}.{k}")
    if isinstance(value, dict) and isinstance(schema.get("additionalProperties"), dict):
        for k, v in value.items():
            _conforms(v, schema["additionalProperties"], f"{where}.{k}")
    if isinstance(value, list) and "items" in schema:
        for i, v in enumerate(value):
            _conforms(v, schema["items"], f"{where}[{i}]")


# --------------------------------------------------------------------------- recording


async def test_record_writes_raw_and_json_channels(tmp_path: Path) -> None:
    path = tmp_path / "rec.mcap"
    stats, samples = await _record_samples(path)

    assert stats.messages == len(samples)
    assert stats.bad == 1
    assert stats.bad_reasons == {"not_msgpack": 1}
    assert stats.keys["damn/t/votes/turn/a"] == 2
    assert stats.types == {
        "TurnVotes": 2,
        "SpeedVotes": 1,
        "DriveCommand": 1,
        "WeightTable": 1,
        "ArbiterReport": 1,
    }

    summary, items = _read(path)
    assert summary is not None, "the writer was finished: the file has a summary section"
    assert summary.statistics.message_count == 2 * len(samples) - 1  # garbage: raw only
    channels = list(summary.channels.values())
    raw = {c.metadata["damn.key"]: c for c in channels if c.metadata["damn.role"] == "raw"}
    js = {c.metadata["damn.key"]: c for c in channels if c.metadata["damn.role"] == "json"}
    keys = {k for k, _, _ in samples}
    assert set(raw) == keys
    assert set(js) == keys - {"damn/t/votes/turn/evil"}
    for key, ch in raw.items():
        assert ch.topic == key + RAW_SUFFIX
        assert ch.message_encoding == "msgpack"
        assert ch.schema_id == 0
    for key, ch in js.items():
        assert ch.topic == key
        assert ch.message_encoding == "json"
        schema = summary.schemas[ch.schema_id]
        assert schema.name == f"damn.{ch.metadata['damn.type']}"
        assert schema.encoding == "jsonschema"
        doc = json.loads(schema.data)
        assert doc["type"] == "object"
        assert "$ref" not in schema.data.decode()
    votes_schema = json.loads(summary.schemas[js["damn/t/votes/turn/a"].schema_id].data)
    assert votes_schema["properties"]["votes"]["type"] == "array"
    assert votes_schema["properties"]["votes"]["items"] == {"type": "number"}
    assert votes_schema["properties"]["header"]["properties"]["pose"]["type"] == "object"

    # Raw channels: every payload, byte for byte, in publication order.
    raw_items = [(c, m) for _s, c, m in items if c.metadata["damn.role"] == "raw"]
    assert [(c.metadata["damn.key"], m.data) for c, m in raw_items] == [
        (k, p) for k, p, _ in samples
    ]
    assert [m.sequence for _, m in raw_items] == list(range(len(samples)))
    log_times = [m.log_time for _, m in raw_items]
    assert log_times == sorted(log_times)

    # JSON channels: the decoded messages, with the raw twin's times and sequence.
    twins = {m.sequence: m for _, m in raw_items}
    json_items = [(c, m) for _s, c, m in items if c.metadata["damn.role"] == "json"]
    assert len(json_items) == len(samples) - 1
    decoded = [m for _, _, m in samples if m is not None]
    for (ch, m), original in zip(json_items, decoded, strict=True):
        body = json.loads(m.data)
        assert body == json.loads(json.dumps(to_builtins(original)))
        assert body["type"] == ch.metadata["damn.type"] == type(original).__name__
        _conforms(body, json.loads(summary.schemas[ch.schema_id].data))
        assert (m.log_time, m.publish_time) == (
            twins[m.sequence].log_time,
            twins[m.sequence].publish_time,
        )
    first = json.loads(json_items[0][1].data)
    assert first["votes"] == [-1.0, -0.5, 0.0, 0.5, 1.0]
    assert first["header"]["source"] == "a"
    assert first["header"]["pose"]["x"] == 1.0

    # publish_time is the message's stamp; without one (WeightTable, garbage) the receive time.
    by_key = {c.metadata["damn.key"]: m for c, m in raw_items}
    assert raw_items[0][1].publish_time == STAMP + 1  # header.stamp_ns
    assert by_key["damn/t/cmd/drive"].publish_time == STAMP + 7  # stamp_ns
    for key in ("damn/t/weights/turn", "damn/t/votes/turn/evil"):
        assert by_key[key].publish_time == by_key[key].log_time

    with path.open("rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    assert meta["damn"]["layout"] == LAYOUT
    assert meta["damn"]["keyexpr"] == "damn/t/**"
    assert meta["damn.stats"]["messages"] == str(len(samples))
    assert meta["damn.stats"]["bad"] == "1"
    assert meta["damn.stats"]["dropped"] == "0"


async def test_summarize_counts_keys_types_and_bad(tmp_path: Path) -> None:
    path = tmp_path / "rec.mcap"
    _stats, samples = await _record_samples(path)
    info = summarize(path)
    assert info["layout"] == LAYOUT
    assert info["keyexpr"] == "damn/t/**"
    assert info["messages"] == len(samples)
    assert info["bad"] == 1
    assert info["truncated"] is False
    keys = info["keys"]
    assert set(keys) == {k for k, _, _ in samples}
    assert keys["damn/t/votes/turn/a"]["messages"] == 2
    assert keys["damn/t/votes/turn/a"]["types"] == {"TurnVotes": 2}
    assert keys["damn/t/votes/turn/evil"] == {
        **keys["damn/t/votes/turn/evil"],
        "bad": 1,
        "types": {},
    }
    assert keys["damn/t/report/turn"]["types"] == {"ArbiterReport": 1}
    assert info["start_ns"] <= info["end_ns"]
    json.dumps(info)  # printable as is


async def test_export_csv_flattens_numeric_fields(tmp_path: Path) -> None:
    path = tmp_path / "rec.mcap"
    await _record_samples(path)
    out = io.StringIO()
    assert export_csv(path, "damn/t/votes/turn/a", out) == 2
    rows = list(csv.DictReader(io.StringIO(out.getvalue())))
    assert [r["type"] for r in rows] == ["TurnVotes", "TurnVotes"]
    assert [float(r["votes[2]"]) for r in rows] == [0.0, 1.0]
    assert rows[0]["header.pose.x"] == "1.0"
    assert rows[1]["header.seq"] == "3"
    assert rows[0]["publish_time_ns"] == str(STAMP + 1)
    assert "header.source" not in rows[0]  # strings are not numeric
    assert export_csv(path, "damn/t/votes/turn/evil", tmp_path / "evil.csv") == 0


async def test_cancelled_recording_is_a_valid_file(tmp_path: Path) -> None:
    """Ctrl-C (task cancellation) mid-recording still leaves a finished, indexed MCAP."""
    path = tmp_path / "cut.mcap"
    net = MemoryNetwork()
    rec_t, pub_t = MemoryTransport(net), MemoryTransport(net)
    stats = RecordStats(path=path, keyexpr="damn/t/**")
    ready = asyncio.Event()
    task = asyncio.create_task(
        record(
            rec_t, "damn/t/**", path, duration_s=None, max_messages=None, stats=stats, ready=ready
        )
    )
    await asyncio.wait_for(ready.wait(), 5)
    pub = pub_t.publisher("damn/t/cmd/drive")
    payloads = [
        encode(DriveCommand(source="d", seq=i, stamp_ns=STAMP, curvature=0, speed=i))
        for i in range(3)
    ]
    for p in payloads:
        pub.put(p)
    await wait_for(lambda: stats.messages == 3, what="3 recorded")
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task
    summary, items = _read(path)
    assert summary is not None
    assert summary.statistics.message_count == 6
    assert [m.data for _s, c, m in items if c.metadata["damn.role"] == "raw"] == payloads
    assert not net.subs  # the recorder's subscription was closed
    rec_t.close()
    pub_t.close()


async def test_duration_limit_with_no_traffic(tmp_path: Path) -> None:
    path = tmp_path / "empty.mcap"
    t = MemoryTransport()
    stats = await asyncio.wait_for(
        record(t, "damn/t/**", path, duration_s=0.05, max_messages=None), 10
    )
    assert stats.messages == 0
    summary, items = _read(path)
    assert summary is not None
    assert items == []
    assert summarize(path)["messages"] == 0
    t.close()


async def test_truncated_file_is_read_up_to_the_damage(tmp_path: Path) -> None:
    """A recorder killed mid-file (no summary, torn tail): readers keep what precedes it."""
    path = tmp_path / "rec.mcap"
    # flush_interval_s=0: every sample is flushed in its own chunk as the next one comes.
    await _record_samples(path, flush_interval_s=0)
    summary, _items = _read(path)
    assert summary is not None
    chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    assert len(chunks) >= len(_samples())
    data = path.read_bytes()
    sent = [(k, p) for k, p, _ in _samples()]

    no_summary = tmp_path / "no_summary.mcap"  # killed after writing the data, before the index
    no_summary.write_bytes(data[: chunks[-1].chunk_start_offset + chunks[-1].chunk_length])
    info = summarize(no_summary)
    assert info["truncated"] is True
    assert info["messages"] == len(sent)
    got, stats = await _replayed(no_summary, speed=0)
    assert stats.truncated is True
    assert got == sent

    torn = tmp_path / "torn.mcap"  # killed while writing the last chunk
    torn.write_bytes(data[: chunks[-1].chunk_start_offset + chunks[-1].chunk_length // 2])
    assert summarize(torn)["messages"] == len(sent) - 1
    got, stats = await _replayed(torn, speed=0)
    assert stats.truncated is True
    assert got == sent[:-1]

    not_mcap = tmp_path / "not.mcap"
    not_mcap.write_bytes(b"hello")
    with pytest.raises(ValueError, match="not an MCAP file"):
        summarize(not_mcap)


# --------------------------------------------------------------------------- replay


def _pull(sub: RawSubscription, got: list[tuple[str, bytes]]) -> int:
    """Move what ``sub`` received into ``got``; return how many ``got`` holds."""
    got.extend(sub.inbox.drain())
    return len(got)


async def _replayed(
    path: Path, **kwargs: Any
) -> tuple[list[tuple[str, bytes]], Any]:  # (samples received, ReplayStats)
    net = MemoryNetwork()
    play_t, sub_t = MemoryTransport(net), MemoryTransport(net)
    sub = sub_t.subscribe("**", capacity=10_000)
    stats = await asyncio.wait_for(replay(play_t, path, **kwargs), 10)
    got: list[tuple[str, bytes]] = []
    await wait_for(lambda: _pull(sub, got) >= stats.messages, what="replayed samples")
    await asyncio.sleep(0)
    _pull(sub, got)
    play_t.close()
    sub_t.close()
    return got, stats


async def test_replay_republishes_same_keys_bytes_and_order(tmp_path: Path) -> None:
    path = tmp_path / "rec.mcap"
    _stats, samples = await _record_samples(path)
    got, stats = await _replayed(path, speed=0)
    assert got == [(k, p) for k, p, _ in samples]  # garbage included: a recording is evidence
    assert stats.messages == len(samples)
    assert stats.passes == 1
    assert stats.keys["damn/t/votes/turn/a"] == 2


async def test_replay_filter_and_remap(tmp_path: Path) -> None:
    path = tmp_path / "rec.mcap"
    _stats, samples = await _record_samples(path)
    got, stats = await _replayed(
        path, speed=0, keyexpr_filter="damn/t/votes/**", remap=ns_remap("replay")
    )
    expected = [(k.replace("damn/t/", "damn/replay/"), p) for k, p, _ in samples if "/votes/" in k]
    assert got == expected
    assert stats.skipped == len(samples) - len(expected)


async def test_replay_loop_repeats_until_cancelled(tmp_path: Path) -> None:
    path = tmp_path / "rec.mcap"
    _stats, samples = await _record_samples(path)
    net = MemoryNetwork()
    play_t, sub_t = MemoryTransport(net), MemoryTransport(net)
    sub = sub_t.subscribe("damn/**", capacity=10_000)
    task = asyncio.create_task(replay(play_t, path, speed=0, loop=True))
    got: list[tuple[str, bytes]] = []
    await wait_for(lambda: _pull(sub, got) >= 3 * len(samples), what="three passes")
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task
    once = [(k, p) for k, p, _ in samples]
    assert got[: 3 * len(once)] == once * 3
    play_t.close()
    sub_t.close()


def _write_layout_file(path: Path, key: str, log_times: list[int], payloads: list[bytes]) -> None:
    """A recording written by another tool that follows the documented layout."""
    with path.open("wb") as f:
        w = Writer(f)
        w.start()
        cid = w.register_channel(
            topic=key + RAW_SUFFIX,
            message_encoding="msgpack",
            schema_id=0,
            metadata={"damn.key": key, "damn.role": "raw"},
        )
        for i, (t, p) in enumerate(zip(log_times, payloads, strict=True)):
            w.add_message(channel_id=cid, log_time=t, data=p, publish_time=t, sequence=i)
        w.finish()  # type: ignore[no-untyped-call]


async def test_replay_keeps_relative_timing_divided_by_speed(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Checked through the sleeps replay asks for (no wall-clock assertion)."""
    path = tmp_path / "timed.mcap"
    t0 = time.time_ns()
    payloads = [encode(WeightTable(arbiter="t", mode="m", version=i, weights={})) for i in range(3)]
    _write_layout_file(
        path, "damn/t/weights/t", [t0, t0 + 1_000_000_000, t0 + 3_000_000_000], payloads
    )
    asked: list[float] = []

    class FakeAsyncio:
        """damn.record.replaying's view of asyncio: sleeps are noted, not slept."""

        def __getattr__(self, name: str) -> Any:
            return getattr(asyncio, name)

        @staticmethod
        async def sleep(delay: float) -> None:
            if delay > 0:
                asked.append(delay)
            await asyncio.sleep(0)

    monkeypatch.setattr(damn.record.replaying, "asyncio", FakeAsyncio())
    got, stats = await _replayed(path, speed=2.0)
    monkeypatch.undo()
    assert [p for _, p in got] == payloads
    assert stats.messages == 3
    # Scheduled at +0.5 s and +1.5 s from the start (gaps of 1 s and 2 s, halved);
    # no real time passes, so the asked delays are those offsets.
    assert asked == [pytest.approx(0.5, abs=0.2), pytest.approx(1.5, abs=0.2)]


async def test_replay_refuses_negative_speed(tmp_path: Path) -> None:
    t = MemoryTransport()
    with pytest.raises(ValueError, match="speed"):
        await replay(t, tmp_path / "none.mcap", speed=-1)
    t.close()


# --------------------------------------------------------------------------- real Zenoh


@pytest.mark.integration
async def test_record_and_replay_a_live_behavior(port: int, tmp_path: Path) -> None:
    """Record a Bump process's TurnVotes over Zenoh, then replay them into another namespace."""
    n = 10
    path = tmp_path / "votes.mcap"
    async with open_cluster(port, tmp_path) as c:
        assert c.transport is not None
        c.node("behaviors.scripted:Bump", "talker", desired=0.05, rate_hz=20)
        stats = await asyncio.wait_for(
            record(c.transport, "damn/test/votes/**", path, duration_s=None, max_messages=n), 60
        )
        assert stats.messages == n
        assert stats.bad == 0

        summary, items = _read(path)
        assert summary is not None
        raw = [(ch, m) for _s, ch, m in items if ch.metadata["damn.role"] == "raw"]
        js = [(s, ch, m) for s, ch, m in items if ch.metadata["damn.role"] == "json"]
        assert len(raw) == len(js) == n
        for schema, ch, m in js:
            assert ch.topic == "damn/test/votes/turn/talker"
            assert schema is not None
            assert schema.name == "damn.TurnVotes"
            body = json.loads(m.data)
            assert body["type"] == "TurnVotes"
            assert body["header"]["source"] == "talker"
            assert len(body["votes"]) == body["space"]["n"]
        recorded = [m.data for _, m in raw]
        for data in recorded:
            msg = ANY_CODEC.decode(data)
            assert isinstance(msg, TurnVotes)
            assert msg.header.source == "talker"
        seqs = [ANY_CODEC.decode(d).header.seq for d in recorded]
        assert seqs == sorted(seqs)
        assert summarize(path)["keys"]["damn/test/votes/turn/talker"]["types"] == {"TurnVotes": n}

        # Replay onto a fresh key space (namespace "replay"), counted by another session.
        counter = open_zenoh(c.child_settings())
        try:
            sub = counter.subscribe("damn/replay/**", capacity=10_000)
            probe = c.transport.publisher("damn/replay/probe")
            got: list[tuple[str, bytes]] = []

            def route_up() -> bool:
                probe.put(b"probe")
                got.extend(sub.inbox.drain())
                return any(k == "damn/replay/probe" for k, _ in got)

            await wait_for(route_up, timeout=20, what="route to the counter")
            rstats = await asyncio.wait_for(
                replay(c.transport, path, speed=5.0, remap=ns_remap("replay")), 30
            )
            assert rstats.messages == n

            def votes() -> list[tuple[str, bytes]]:
                got.extend(sub.inbox.drain())
                return [(k, d) for k, d in got if k != "damn/replay/probe"]

            await wait_for(lambda: len(votes()) >= n, timeout=20, what=f"{n} replayed votes")
            assert votes() == [("damn/replay/votes/turn/talker", d) for d in recorded]
        finally:
            counter.close()


async def test_a_cancellation_that_comes_with_a_sample_still_ends_the_recorder(
    tmp_path: Path,
) -> None:
    """The recorder waits for samples with a timeout (its next flush); a cancellation that
    comes as a sample wakes it (the same loop step, give or take a few) must end it every
    time. On Python
    3.11 ``asyncio.wait_for`` returned the wait's result and dropped the cancellation:
    the recorder went on and whoever awaited its end (a test's fixture) hung."""
    net = MemoryNetwork()
    pub_t = MemoryTransport(net)
    pub = pub_t.publisher("damn/t/cmd/drive")
    payload = encode(DriveCommand(source="d", seq=0, stamp_ns=STAMP, curvature=0, speed=1))
    for steps in range(8):
        rec_t = MemoryTransport(net)
        stats = RecordStats(path=tmp_path / f"r{steps}.mcap", keyexpr="damn/t/**")
        ready = asyncio.Event()
        task = asyncio.create_task(
            record(rec_t, "damn/t/**", stats.path, duration_s=None, max_messages=None,
                   stats=stats, ready=ready)
        )  # fmt: skip
        await asyncio.wait_for(ready.wait(), 5)
        pub.put(payload)  # one written: the recorder now waits with its flush as timeout
        await wait_for(lambda s=stats: s.messages == 1, what="the first sample recorded")
        await asyncio.sleep(0.01)  # it waits on its empty inbox
        pub.put(payload)
        for _ in range(steps):
            await asyncio.sleep(0)
        task.cancel()
        done, _ = await asyncio.wait({task}, timeout=2.0)
        assert done, f"the recorder went on after a cancellation {steps} loop steps after a sample"
        assert task.cancelled()
        rec_t.close()
    pub_t.close()
