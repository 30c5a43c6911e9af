"""Inbox.notify: one future woken by whichever of several inboxes gets a sample first
(the on-arrival arbiter waits on all its vote subscriptions with one future)."""

from __future__ import annotations

import asyncio

import pytest

from damn.transport.base import Inbox

pytestmark = pytest.mark.unit


@pytest.mark.parametrize("delivery", ["fifo", "latest"])
async def test_one_future_is_woken_by_the_first_inbox_that_gets_a_sample(delivery: str) -> None:
    loop = asyncio.get_running_loop()
    a, b = Inbox(loop, delivery), Inbox(loop, delivery)  # type: ignore[arg-type]
    fut: asyncio.Future[None] = loop.create_future()
    a.notify(fut)
    b.notify(fut)
    await asyncio.sleep(0)
    assert not fut.done()  # nothing arrived yet
    b.push("votes/turn/x", b"1")
    await asyncio.wait_for(fut, 1.0)
    assert b.pending == 1
    assert a.pending == 0
    # A later sample on the other inbox finds the future done and leaves it alone.
    a.push("votes/turn/y", b"2")
    await asyncio.sleep(0)
    assert a.drain() == [("votes/turn/y", b"2")]


async def test_a_push_to_a_non_empty_inbox_does_not_wake_again() -> None:
    """Only the empty-to-non-empty transition wakes: a consumer checks ``pending``
    before registering, as the docstring says."""
    loop = asyncio.get_running_loop()
    inbox = Inbox(loop, "fifo")
    inbox.push("k", b"1")
    await asyncio.sleep(0)
    fut: asyncio.Future[None] = loop.create_future()
    inbox.notify(fut)
    inbox.push("k", b"2")
    await asyncio.sleep(0.01)
    assert not fut.done()
    assert inbox.pending == 2
    inbox.drain()
    inbox.push("k", b"3")
    await asyncio.wait_for(fut, 1.0)


async def test_done_futures_do_not_pile_up_on_an_idle_inbox() -> None:
    loop = asyncio.get_running_loop()
    idle, busy = Inbox(loop, "fifo"), Inbox(loop, "fifo")
    for i in range(100):
        fut: asyncio.Future[None] = loop.create_future()
        idle.notify(fut)
        busy.notify(fut)
        busy.push("k", str(i).encode())
        await asyncio.wait_for(fut, 1.0)
        busy.drain()
    assert len(idle._waiters) <= 1  # every done one dropped at the next registration
    # A cancelled waiter is dropped too and never breaks the next wake-up.
    cancelled: asyncio.Future[None] = loop.create_future()
    idle.notify(cancelled)
    cancelled.cancel()
    live: asyncio.Future[None] = loop.create_future()
    idle.notify(live)
    idle.push("k", b"x")
    await asyncio.wait_for(live, 1.0)
