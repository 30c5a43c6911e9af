"""Readiness probes of a hot swap, one per role: :data:`READINESS` (layer 6).

A swap (:mod:`damn.deploy.swap`) starts the replacement beside the old process and
polls its role's probe until the new process works:

- ``behavior`` (:class:`CountedByArbiter`): an arbiter counts the new process's
  votes (by instance). The arbiter hands the name over only once they are valid,
  so the old one counts until then. A behavior whose weight is 0 in the current
  mode (every arbiter that knows it reports it ``zero_weight``, or ``unknown``: not
  in the table, default weight 0) is never valid: its replacement is ready once an
  arbiter received and classified its votes (so too); the arbiter hands the name
  over when the old one's votes go stale. The reply says, from the arbiters' reports, at which cycle the new
  one was first counted and how many cycles went without a command or without
  the behavior (:func:`swap_proof`).
- ``arbiter`` (:class:`FollowedByBridges`): both arbiters publish while the new
  one comes up; ready once it published commands and every bridge that followed
  the old one follows it (their ``following_instance``). The bridges' watchdog
  never fires.
- ``bridge`` (:class:`HandedOver`): the replacement starts in standby (it reads
  commands and state but sends nothing); once it has both, a Handover makes it
  drive, starting its limits from the measured motion, and makes the old one stop
  sending without a last stop command. The actuator gets a command every cycle.

A probe gets what it reads through a :class:`Site` (the bus, as the swapper sees
it), so each can be driven by hand in a test.
"""

from __future__ import annotations

import asyncio
import socket
import time
from collections.abc import Awaitable, Callable
from typing import Protocol

from damn.bus import Bus, Subscription
from damn.control import (
    AnySwapped,
    ArbiterSwapped,
    BehaviorSwapped,
    BridgeSwapped,
    SwapProof,
)
from damn.deploy.processes import Child
from damn.gate import ENV_STANDBY
from damn.messages import ArbiterReport, BehaviorEntry, Handover, NodeStatus
from damn.topics import Topics

Query = Callable[[str], Awaitable[list[NodeStatus]]]
"""The statuses answering a key expression (a status query on the bus)."""

Bridges = Callable[[], Awaitable[list[NodeStatus]]]
"""Every vehicle or head bridge's status, now."""


class Site(Protocol):
    """Where a probe looks: the bus and the namespace's topics."""

    @property
    def topics(self) -> Topics: ...
    def require_bus(self) -> Bus: ...
    async def query(self, key: str) -> list[NodeStatus]: ...
    async def bridges(self) -> list[NodeStatus]: ...


class Readiness(Protocol):
    """How a role's replacement is known to work: one row of :data:`READINESS`."""

    env: dict[str, str]  # added to the replacement's environment
    poll_s: float  # between two probes

    async def ready(self, new: Child, instance: str) -> str | None:
        """None once ``new`` (instance ``host:pid``) works, else what it still waits for."""
        ...

    async def done(self, new: Child, instance: str) -> tuple[AnySwapped, str]:
        """After the handover: the reply (``new`` runs ``new.spec``) and what to say."""
        ...

    def failed(self, instance: str) -> SwapProof | None:
        """What the reply adds when the replacement did not get ready."""
        ...

    def close(self) -> None:
        """Release what the probe holds (subscriptions, publishers)."""
        ...


def swap_proof(name: str, instance: str, reports: list[ArbiterReport]) -> SwapProof:
    """From the reports seen during a swap, of the arbiters that know ``name``: how many
    cycles, how many without a command or without ``name`` counted, and the cycle at
    which ``instance`` (the new process) was first counted."""
    mine = [r for r in reports if any(b.name == name for b in [*r.behaviors, *r.candidates])]
    handover = next(
        (
            r.seq
            for r in mine
            if any(
                b.name == name and b.instance == instance and b.status == "valid"
                for b in r.behaviors
            )
        ),
        None,
    )
    return SwapProof(
        cycles=len(mine),
        cycles_without_command=sum(1 for r in mine if r.status != "ok"),
        cycles_without_behavior=sum(
            1 for r in mine if not any(b.name == name and b.status == "valid" for b in r.behaviors)
        ),
        handover_cycle=handover,
    )


UNWEIGHTED = ("zero_weight", "unknown")
"""A behavior's statuses in a report while its weight is 0 in the current mode (in the
table with 0, or not in it with a default weight of 0)."""


class CountedByArbiter:
    """A behavior is ready once an arbiter counts its votes as valid (by instance), or,
    while its weight is 0 everywhere it is known, once an arbiter classified them."""

    poll_s = 0.02
    tail_cycles = 3  # reports of the counting arbiter watched after the handover
    tail_s = 2.0  # at most this long (s)

    def __init__(self, name: str, watch: Subscription[ArbiterReport]) -> None:
        self.env: dict[str, str] = {}
        self.name = name
        self.watch = watch  # every arbiter's reports, from before the replacement started
        self.counted: list[str] = []  # arbiters that counted the new instance
        self.status = "valid"  # how the first of them counted it (or an UNWEIGHTED one)
        self.seen: set[str] = set()  # "instance=status" of name in the reports
        self.reports: list[ArbiterReport] = []
        self.latest: dict[str, ArbiterReport] = {}  # per arbiter that knows name

    @classmethod
    async def open(cls, sw: Site, name: str, _old: Child) -> CountedByArbiter:
        bus = sw.require_bus()
        return cls(
            name, bus.subscribe(f"{sw.topics.prefix}/report/*", ArbiterReport, capacity=1 << 16)
        )

    def lines(self, rep: ArbiterReport) -> list[BehaviorEntry]:
        """The report's lines of this behavior (its owner and its candidates)."""
        return [b for b in [*rep.behaviors, *rep.candidates] if b.name == self.name]

    def unweighted(self) -> list[str]:
        """If every arbiter that knows the behavior reports it with weight 0: where
        (``"turn (mode road)"``...), else []."""
        if not self.latest or any(
            b.status not in UNWEIGHTED for rep in self.latest.values() for b in self.lines(rep)
        ):
            return []
        return [f"{a} (mode {rep.mode or '?'})" for a, rep in sorted(self.latest.items())]

    async def ready(self, new: Child, instance: str) -> str | None:
        for _, rep in self.watch.drain():
            self.reports.append(rep)
            mine = self.lines(rep)
            if mine:
                self.latest[rep.arbiter] = rep
            for b in mine:
                self.seen.add(f"{b.instance}={b.status}")
                if b.instance == instance and b.status == "valid":
                    self.counted.append(rep.arbiter)
        if self.counted:
            return None
        zero = self.unweighted()
        if zero:
            classified = [
                (a, b.status)
                for a, rep in sorted(self.latest.items())
                for b in self.lines(rep)
                if b.instance == instance
            ]
            if classified:  # received and classified: valid, but not weighted in this mode
                self.counted = [a for a, _ in classified]
                self.status = classified[0][1]
                return None
        why = f"; its weight is 0 on {', '.join(zero)}" if zero else ""
        return (
            f"no arbiter counted its votes (waited for instance {instance}; "
            f"reports showed {sorted(self.seen) or 'nothing'}{why})"
        )

    async def done(self, new: Child, instance: str) -> tuple[AnySwapped, str]:
        # A few more cycles: the old process's departure must not leave the behavior out.
        loop = asyncio.get_running_loop()
        after = loop.time() + self.tail_s
        tail_cycles = 0
        while loop.time() < after and tail_cycles < self.tail_cycles:
            got = [rep for _, rep in self.watch.drain() if rep.arbiter == self.counted[0]]
            self.reports += got
            tail_cycles += len(got)
            await asyncio.sleep(self.poll_s)
        proof = swap_proof(self.name, instance, self.reports)
        reply = BehaviorSwapped(
            name=self.name,
            pid=new.pid,
            entry=new.spec.entry,
            params=new.spec.params,
            arbiter=self.counted[0],
            cycles=proof.cycles,
            cycles_without_command=proof.cycles_without_command,
            cycles_without_behavior=proof.cycles_without_behavior,
            handover_cycle=proof.handover_cycle,
            status=self.status,
        )
        how = "counted" if self.status == "valid" else "received (weight 0)"
        return reply, f"swapped {self.name}: now pid {new.pid}, {how} by {self.counted[0]}"

    def failed(self, instance: str) -> SwapProof | None:
        self.reports += [rep for _, rep in self.watch.drain()]
        return swap_proof(self.name, instance, self.reports)

    def close(self) -> None:
        self.watch.close()


class FollowedByBridges:
    """An arbiter is ready once it published commands and every bridge that followed
    the old one follows it."""

    poll_s = 0.05

    def __init__(
        self, name: str, key: str, query: Query, bridges: Bridges, before: list[NodeStatus]
    ) -> None:
        self.env: dict[str, str] = {}
        self.name = name
        self.key = key  # the arbiter's status key
        self.query = query
        self.bridges = bridges
        self.before = {b.pid: b for b in before}  # the bridges when the swap began
        self.followers: list[int] = []  # pids of the bridges that followed the old arbiter

    @classmethod
    async def open(cls, sw: Site, name: str, old: Child) -> FollowedByBridges:
        key = f"{sw.topics.prefix}/node/arbiter/{name}"
        row = cls(name, key, sw.query, sw.bridges, await sw.bridges())
        old_instance = f"{socket.gethostname()}:{old.pid}"
        row.followers = [
            b.pid for b in row.before.values() if b.info.get("following_instance") == old_instance
        ]
        return row

    async def ready(self, new: Child, instance: str) -> str | None:
        mine = [st for st in await self.query(self.key) if st.pid == new.pid]
        commands = int(mine[0].info.get("commands", "0")) if mine else 0
        bridges = {b.pid: b for b in await self.bridges()}
        switched = all(
            bridges[p].info.get("following_instance") == instance
            for p in self.followers
            if p in bridges
        )
        if commands > 0 and switched:
            return None
        return f"the new arbiter published {commands} commands and the bridges did not follow it"

    async def done(self, new: Child, instance: str) -> tuple[AnySwapped, str]:
        after = {b.pid: b for b in await self.bridges()}
        stops = sum(
            int(after[p].info.get("stops_by_watchdog", "0"))
            - int(self.before[p].info.get("stops_by_watchdog", "0"))
            for p in after
            if p in self.before
        )
        reply = ArbiterSwapped(
            name=self.name,
            pid=new.pid,
            entry=new.spec.entry,
            params=new.spec.params,
            arbiter=self.name,
            bridges_following=len(self.followers),
            watchdog_stops=stops,
        )
        return reply, f"swapped arbiter {self.name}: now pid {new.pid}"

    def failed(self, instance: str) -> SwapProof | None:
        return None

    def close(self) -> None:
        pass


def status_of(name: str, pid: int | None, bridges: list[NodeStatus]) -> dict[str, str]:
    """The status info of bridge ``name`` in process ``pid`` ({} if it did not answer)."""
    for st in bridges:
        if st.pid == pid and st.name == name:
            return st.info
    return {}


class HandedOver:
    """A bridge is ready once, started in standby and fed commands and state, it took
    the Handover and drives (``standby`` 0 in its status)."""

    poll_s = 0.05

    def __init__(
        self,
        name: str,
        bridges: Bridges,
        before: dict[str, str],
        publish: Callable[[Handover], None],
        close: Callable[[], None],
    ) -> None:
        self.env = {ENV_STANDBY: "1"}  # it starts in standby: reads, sends nothing
        self.name = name
        self.bridges = bridges
        self.before = before  # the old bridge's status info when the swap began
        self.publish = publish
        self._close = close
        self.handed = False  # a Handover was published (again each probe until it is seen)

    @classmethod
    async def open(cls, sw: Site, name: str, old: Child) -> HandedOver:
        before = status_of(name, old.pid, await sw.bridges())
        pub = sw.require_bus().publisher(
            sw.topics.handover("bridge", name), Handover, kind="command"
        )
        return cls(name, sw.bridges, before, pub.publish, pub.close)

    async def status_of(self, pid: int | None) -> dict[str, str]:
        return status_of(self.name, pid, await self.bridges())

    async def ready(self, new: Child, instance: str) -> str | None:
        info = await self.status_of(new.pid)
        if self.handed and info.get("standby") == "0":
            return None
        fed = int(info.get("commands", "0")) > 0 or self.before.get("mode") != "driving"
        if info.get("standby") == "1" and fed and int(info.get("states", "0")) > 0:
            self.handed = True  # (again, until it is seen: a message may race the subscription)
            self.publish(
                Handover(role="bridge", name=self.name, instance=instance, stamp_ns=time.time_ns())
            )
        return (
            f"the new bridge never became ready (standby {info.get('standby')}, "
            f"commands {info.get('commands')}, states {info.get('states')})"
        )

    async def done(self, new: Child, instance: str) -> tuple[AnySwapped, str]:
        after = await self.status_of(new.pid)
        reply = BridgeSwapped(
            name=self.name,
            pid=new.pid,
            entry=new.spec.entry,
            params=new.spec.params,
            mode=after.get("mode"),
            watchdog_stops=int(after.get("stops_by_watchdog", "0")),
        )
        return reply, f"swapped bridge {self.name}: now pid {new.pid}"

    def failed(self, instance: str) -> SwapProof | None:
        return None

    def close(self) -> None:
        self._close()


Opener = Callable[[Site, str, Child], Awaitable[Readiness]]

READINESS: dict[str, Opener] = {
    "behavior": CountedByArbiter.open,
    "arbiter": FollowedByBridges.open,
    "bridge": HandedOver.open,
}
"""Role -> its readiness probe (opened once the replacement's spec checked out)."""
