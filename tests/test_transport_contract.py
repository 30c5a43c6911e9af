"""One contract, two transports: the in-memory one and real Zenoh on loopback."""

from __future__ import annotations

import asyncio
from collections.abc import Callable

import pytest

from damn.transport import MemoryTransport, Transport, TransportClosed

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
    probe.close()


async def connected(a: Transport, b: Transport, keyexpr: str, sample_key: str) -> object:
    """Subscribe on ``b``, publish probes from ``a`` until the route is up; return the sub."""
    sub = b.subscribe(keyexpr, capacity=10_000)
    pub = a.publisher(sample_key)
    for _ in range(500):
        pub.put(b"probe")
        await asyncio.sleep(0.01)
        if sub.inbox.drain():
            break
    else:
        raise AssertionError("route never came up")
    await asyncio.sleep(0.05)
    sub.inbox.drain()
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
    got: list[int] = []
    while len(got) < 200:
        key, data = await asyncio.wait_for(sub.inbox.recv(), 10)
        assert key == "damn/t/votes/turn/x"
        got.append(int.from_bytes(data, "big"))
    assert got == list(range(200))
    await asyncio.sleep(0.05)
    assert sub.inbox.recv_nowait() is None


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
    probe = await connected(a, b, "damn/t/state/*", "damn/t/state/x")
    probe.close()  # type: ignore[attr-defined]
    sub = b.subscribe("damn/t/state/*", delivery="latest")
    await asyncio.sleep(0.2)
    p1, p2 = a.publisher("damn/t/state/x"), a.publisher("damn/t/state/y")
    for i in range(50):
        p1.put(b"x%d" % i)
    p2.put(b"y0")
    await wait_for(lambda: sub.inbox.received >= 51, what="51 samples")
    got = dict(sub.inbox.drain())
    assert got == {"damn/t/state/x": b"x49", "damn/t/state/y": b"y0"}
    assert sub.inbox.dropped >= 49 - 1  # superseded samples are counted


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
    await asyncio.sleep(0.2)
    watch = b.watch_liveliness("damn/t/alive/*/*")
    ev = await asyncio.wait_for(watch.recv(), 10)
    assert ev.alive and ev.key == "damn/t/alive/arbiter/turn"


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


async def test_closed_transport_refuses_work(transports: Make) -> None:
    a = transports()
    sub = a.subscribe("damn/t/x")
    a.close()
    with pytest.raises(TransportClosed):
        a.publisher("damn/t/x")
    with pytest.raises(TransportClosed):
        await sub.inbox.recv()
