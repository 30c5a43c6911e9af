"""One contract, two transports: the in-memory one and real Zenoh on loopback."""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from typing import Any

import pytest

from damn.transport import Delivery, MemoryTransport, Transport, TransportClosed

from .conftest import wait_for

Make = Callable[[], Transport]


async def settle(t: Transport, key: str) -> None:
    """Wait until a subscription on ``key`` is reachable (Zenoh declares asynchronously)."""
    probe = t.subscribe(key + "/probe")
    pub = t.publisher(key + "/probe")
    for _ in range(500):
        pub.put(b"x")
        await asyncio.sleep(0.01)
        if probe.inbox.recv_nowait() is not None:
            break
    else:
        raise AssertionError(f"a subscription on {key}/probe never got a sample")
    probe.close()


async def connected(
    a: Transport, b: Transport, keyexpr: str, sample_key: str, delivery: Delivery = "fifo"
) -> Any:
    """Subscribe on ``b``, publish probes from ``a`` until the route is up; return the sub,
    emptied: the last probe is marked, and everything up to it taken out."""
    sub = b.subscribe(keyexpr, delivery=delivery, capacity=10_000)
    pub = a.publisher(sample_key)
    for _ in range(500):
        pub.put(b"probe")
        await asyncio.sleep(0.01)
        if sub.inbox.drain():
            break
    else:
        raise AssertionError("route never came up")
    pub.put(b"last probe")  # one publisher, one key: it arrives after every other probe
    await wait_for(lambda: (sample_key, b"last probe") in sub.inbox.drain(), what="last probe")
    return sub


async def alive_eventually(t: Transport, expected: list[str], timeout: float = 10.0) -> bool:
    """Liveliness queries see a token change once its declaration has propagated."""
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout
    while loop.time() < end:
        if await t.alive("damn/t/alive/**") == expected:
            return True
        await asyncio.sleep(0.05)
    return False


async def test_fifo_delivers_in_order_with_wildcards(transports: Make) -> None:
    a, b = transports(), transports()
    sub = await connected(a, b, "damn/t/votes/turn/*", "damn/t/votes/turn/x")
    pub = a.publisher("damn/t/votes/turn/x")
    other = a.publisher("damn/t/cmd/turn")  # must not match
    for i in range(200):
        pub.put(i.to_bytes(2, "big"))
        other.put(b"no")
    pub.put(b"end")  # after every "no": had one matched, it would have come before this
    got: list[int] = []
    while True:
        key, data = await asyncio.wait_for(sub.inbox.recv(), 10)
        assert key == "damn/t/votes/turn/x"
        if data == b"end":
            break
        got.append(int.from_bytes(data, "big"))
    assert got == list(range(200))
    assert sub.inbox.recv_nowait() is None


async def test_a_declared_key_still_receives_the_same_samples(transports: Make) -> None:
    """declare_keyexpr is a routing hint: what arrives, in order, is unchanged, also after
    the declaration is closed."""
    a, b = transports(), transports()
    sub = await connected(a, b, "damn/t/votes/turn/*", "damn/t/votes/turn/x")
    declared = b.declare_keyexpr("damn/t/votes/turn/x")
    pub = a.publisher("damn/t/votes/turn/x")
    for i in range(50):
        pub.put(i.to_bytes(2, "big"))
    got = [await asyncio.wait_for(sub.inbox.recv(), 10) for _ in range(50)]
    assert got == [("damn/t/votes/turn/x", i.to_bytes(2, "big")) for i in range(50)]
    declared.close()
    pub.put(b"after")
    assert await asyncio.wait_for(sub.inbox.recv(), 10) == ("damn/t/votes/turn/x", b"after")


async def test_double_star_matches_many_chunks(transports: Make) -> None:
    a, b = transports(), transports()
    sub = await connected(a, b, "damn/t/**", "damn/t/a/b/c")
    a.publisher("damn/t/state/vehicle").put(b"1")
    key, data = await asyncio.wait_for(sub.inbox.recv(), 10)
    assert (key, data) == ("damn/t/state/vehicle", b"1")


async def test_publish_never_delivers_inline(transports: Make) -> None:
    a = transports()
    sub = a.subscribe("damn/t/inline")
    await settle(a, "damn/t/inline")
    waiting = asyncio.ensure_future(sub.inbox.recv())
    await asyncio.sleep(0)  # parked in recv()
    a.publisher("damn/t/inline").put(b"1")
    # A consumer waiting in recv() is woken by the loop later, never inside put().
    # (Zenoh's own thread may already have queued the sample: that is not a wake-up.)
    assert not waiting.done()
    if isinstance(a, MemoryTransport):  # the emulation delivers strictly after put
        assert sub.inbox.recv_nowait() is None
    assert await asyncio.wait_for(waiting, 10) == ("damn/t/inline", b"1")


async def test_latest_keeps_newest_per_key(transports: Make) -> None:
    a, b = transports(), transports()
    sub = await connected(a, b, "damn/t/state/*", "damn/t/state/x", delivery="latest")
    received, dropped = sub.inbox.received, sub.inbox.dropped
    p1, p2 = a.publisher("damn/t/state/x"), a.publisher("damn/t/state/y")
    for i in range(50):
        p1.put(b"x%d" % i)
    p2.put(b"y0")
    await wait_for(lambda: sub.inbox.received >= received + 51, what="51 samples")
    got = dict(sub.inbox.drain())
    assert got == {"damn/t/state/x": b"x49", "damn/t/state/y": b"y0"}
    assert sub.inbox.dropped - dropped >= 49 - 1  # superseded samples are counted


async def test_fifo_bound_drops_oldest(transports: Make) -> None:
    a = transports()
    sub = a.subscribe("damn/t/bound", capacity=10)
    await settle(a, "damn/t/bound")
    pub = a.publisher("damn/t/bound")
    for i in range(100):
        pub.put(bytes([i]))
    await wait_for(lambda: sub.inbox.received >= 100, what="100 samples")
    got = [d[0] for _, d in sub.inbox.drain()]
    assert got == list(range(90, 100))
    assert sub.inbox.dropped == 90


async def test_liveliness_appears_and_disappears(transports: Make) -> None:
    a, b = transports(), transports()
    token = a.declare_token("damn/t/alive/behavior/one")
    watch = b.watch_liveliness("damn/t/alive/**")
    ev = await asyncio.wait_for(watch.recv(), 10)
    assert (ev.key, ev.alive) == ("damn/t/alive/behavior/one", True)
    assert await alive_eventually(b, ["damn/t/alive/behavior/one"])
    token.close()
    ev = await asyncio.wait_for(watch.recv(), 10)
    if ev.alive:
        # A token declared while the watch starts can be reported twice, by the watch's
        # history and by the live declaration (seen once in a full run under load).
        assert ev.key == "damn/t/alive/behavior/one"
        ev = await asyncio.wait_for(watch.recv(), 10)
    assert (ev.key, ev.alive) == ("damn/t/alive/behavior/one", False)
    assert await alive_eventually(b, [])
    watch.close()


async def test_liveliness_history_reports_existing_tokens(transports: Make) -> None:
    a, b = transports(), transports()
    a.declare_token("damn/t/alive/arbiter/turn")
    assert await alive_eventually(b, ["damn/t/alive/arbiter/turn"])  # b knows it: history
    watch = b.watch_liveliness("damn/t/alive/*/*")
    ev = await asyncio.wait_for(watch.recv(), 10)
    assert ev.alive
    assert ev.key == "damn/t/alive/arbiter/turn"


async def test_query_and_queryable(transports: Make) -> None:
    a, b = transports(), transports()
    seen: list[bytes] = []

    def answer(key: str, payload: bytes) -> bytes:
        seen.append(payload)
        return b"pong:" + payload

    async def answer_async(key: str, payload: bytes) -> bytes | None:
        await asyncio.sleep(0)
        return None  # a queryable may decline to answer

    a.queryable("damn/t/node/behavior/one", answer)
    a.queryable("damn/t/node/behavior/two", answer_async)
    replies: list[tuple[str, bytes]] = []
    for _ in range(50):
        replies = await b.query("damn/t/node/**", b"ping", timeout=2.0)
        if replies:
            break
        await asyncio.sleep(0.05)
    assert replies == [("damn/t/node/behavior/one", b"pong:ping")]
    assert seen[-1] == b"ping"


async def test_replies_and_tokens_on_wildcard_keys_are_dropped(transports: Make) -> None:
    """Zenoh's access control matches by inclusion (a deny on ``node/*/one`` does not
    stop a reply on ``node/*/*``), so neither transport hands out a reply or a token
    whose key is a wildcard expression: damn answers and declares on concrete keys."""
    a, b = transports(), transports()
    a.queryable("damn/t/node/behavior/one", lambda _k, _p: b"one")
    a.queryable("damn/t/node/*/*", lambda _k, _p: b"rogue")
    a.declare_token("damn/t/alive/*/ghost")
    a.declare_token("damn/t/alive/behavior/one")
    watch = b.watch_liveliness("damn/t/alive/**")
    replies: list[tuple[str, bytes]] = []
    for _ in range(50):
        replies = await b.query("damn/t/node/behavior/one", timeout=2.0)
        if replies:
            break
        await asyncio.sleep(0.05)
    assert replies == [("damn/t/node/behavior/one", b"one")]
    assert await alive_eventually(b, ["damn/t/alive/behavior/one"])
    ev = await asyncio.wait_for(watch.recv(), 10)
    assert ev.key == "damn/t/alive/behavior/one"
    await asyncio.sleep(0.2)
    while (more := watch.recv_nowait()) is not None:
        assert more.key == "damn/t/alive/behavior/one"
    watch.close()


async def test_closed_transport_refuses_work(transports: Make) -> None:
    a = transports()
    sub = a.subscribe("damn/t/x")
    a.close()
    with pytest.raises(TransportClosed):
        a.publisher("damn/t/x")
    with pytest.raises(TransportClosed):
        await sub.inbox.recv()
