"""Testing helpers (layer 6): a clock that jumps, and real nodes run in lockstep.

- :class:`AutojumpClock` — a :class:`~damn.clock.ManualClock` that jumps to the
  next sleeper's deadline as soon as every task is waiting (trio's
  ``MockClock(autojump_threshold=0)``): a test of rate loops, timeouts and
  watchdogs runs in no wall time and never depends on the machine's speed.
- :class:`Lockstep` — real nodes (behaviors, arbiters, bridges, the simulator)
  over the in-memory transport on one manual clock, driven one instant at a
  time: the caller says which node methods run at which rates (what their
  ``run`` loops would call) and the runner calls them in a fixed order, letting
  every message be delivered and every reader task run after each call. Same
  code, same messages, same bytes on the keys as the processes; no asynchrony,
  so results are deterministic. The navigation benchmark (``benchmarks/navbench.py``)
  runs on it.

Both need asyncio's default event loop (they look at its ready queue to know
when every task waits); uvloop is for the processes, not for these tests.
"""

from __future__ import annotations

import asyncio
import contextlib
import heapq
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

from damn.bus import Bus
from damn.clock import NS, ManualClock
from damn.node import Node, open_node
from damn.transport.memory import MemoryNetwork, MemoryTransport

__all__ = ["AutojumpClock", "Lockstep", "Periodic", "wait_all_idle"]

N = TypeVar("N", bound=Node)


async def wait_all_idle(max_rounds: int = 10_000) -> None:
    """Return once no other callback or task is ready to run on this loop.

    Yields to the loop until its ready queue is empty when this task resumes:
    every delivery scheduled so far has happened and every task woken by one
    has run up to its next wait. Raises RuntimeError on a loop without a
    ready queue (uvloop) or after ``max_rounds`` yields (a busy loop).
    """
    loop = asyncio.get_running_loop()
    ready = getattr(loop, "_ready", None)
    if ready is None:
        raise RuntimeError("damn.testing needs asyncio's default event loop (not uvloop)")
    for _ in range(max_rounds):
        await asyncio.sleep(0)
        if not ready:
            return
    raise RuntimeError(f"the loop never went idle in {max_rounds} rounds")


class AutojumpClock(ManualClock):
    """A manual clock that jumps to the earliest sleeper's deadline whenever every
    task is waiting, so sleeps take no wall time (a test that would wait 10 s of
    watchdog deadline takes microseconds). :meth:`set` and :meth:`advance` still work."""

    def __init__(self, start_ns: int = 0) -> None:
        super().__init__(start_ns)
        self._jumper: asyncio.Task[None] | None = None
        self.jumps = 0

    async def sleep_until_ns(self, t_ns: int) -> None:
        if self._jumper is None or self._jumper.done():
            self._jumper = asyncio.get_running_loop().create_task(self._autojump())
        await super().sleep_until_ns(t_ns)

    async def _autojump(self) -> None:
        sleepers = self._sleepers
        while True:
            await wait_all_idle()
            while sleepers and sleepers[0][2].done():  # cancelled sleeps
                heapq.heappop(sleepers)
            if not sleepers:
                return
            self.jumps += 1
            self.set(sleepers[0][0])


@dataclass
class Periodic:
    """A method called every ``period_ns`` from ``next_ns`` on (missed ticks are
    skipped, not run in a burst, like :class:`damn.clock.Rate`)."""

    period_ns: int
    next_ns: int
    fn: Callable[[], Any]

    def due(self, now_ns: int) -> bool:
        if now_ns < self.next_ns:
            return False
        self.next_ns += self.period_ns
        if now_ns >= self.next_ns:  # fell behind by a whole period: skip, do not burst
            missed = (now_ns - self.next_ns) // self.period_ns + 1
            self.next_ns += missed * self.period_ns
        return True


class Lockstep:
    """Real nodes over one in-memory network on one manual clock, in lockstep.

    Use as an async context manager::

        async with Lockstep(ManualClock(t0)) as ls:
            arbiter = await ls.add(ArbiterNode("turn"))
            behavior = await ls.add(SeekHeading("seek"))
            ls.every(behavior.rate_hz, behavior.step)
            ls.every(arbiter.rate_hz, arbiter.cycle)
            bus = ls.bus()                       # the test's own session
            for _ in range(100):
                await ls.run_due()               # every method due now, in order
                ls.clock.advance(0.01)

    :meth:`add` brings a node up with :func:`damn.node.open_node` (its own
    session, its ``setup``; its reader tasks keep running) but never calls its
    ``run``. After each call the runner waits until every message is delivered
    and every woken task has run (:func:`wait_all_idle`), so within one instant
    the calls see each other's messages in registration order.
    """

    def __init__(self, clock: ManualClock | None = None, network: MemoryNetwork | None = None):
        self.clock = clock if clock is not None else ManualClock()
        self.network = network if network is not None else MemoryNetwork()
        self.nodes: list[Node] = []
        self.loops: list[Periodic] = []
        self._stack = contextlib.AsyncExitStack()
        self._transports: list[MemoryTransport] = []

    async def __aenter__(self) -> Lockstep:
        await self._stack.__aenter__()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self._stack.aclose()
        for t in self._transports:
            t.close()

    def _transport(self) -> MemoryTransport:
        t = MemoryTransport(self.network)
        self._transports.append(t)
        return t

    async def add(self, node: N) -> N:
        """Bring ``node`` up (setup, token, queryable) on its own in-memory session."""
        await self._stack.enter_async_context(open_node(node, self._transport(), clock=self.clock))
        await wait_all_idle()
        self.nodes.append(node)
        self._raise_failures()
        return node

    def bus(self) -> Bus:
        """A bus on a session of its own, for the test to publish and subscribe."""
        return Bus(self._transport())

    def every(self, hz: float, fn: Callable[[], Any], *, offset_ns: int = 0) -> Periodic:
        """Call ``fn`` at ``hz`` from now + ``offset_ns`` on; calls run in registration order."""
        p = Periodic(period_ns=int(NS / hz), next_ns=self.clock.now_ns() + offset_ns, fn=fn)
        self.loops.append(p)
        return p

    async def call(self, fn: Callable[[], Any]) -> Any:
        """Call ``fn`` now, then let everything it caused run."""
        result = fn()
        await wait_all_idle()
        self._raise_failures()
        return result

    async def run_due(self) -> int:
        """Call every method due at the current instant, in order; how many ran."""
        now = self.clock.now_ns()
        ran = 0
        for p in self.loops:
            if p.due(now):
                await self.call(p.fn)
                ran += 1
        return ran

    def _raise_failures(self) -> None:
        for node in self.nodes:
            if node.failure is not None:
                raise RuntimeError(f"node {node.name!r} failed") from node.failure
