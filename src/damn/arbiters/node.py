"""The arbiter process: hosts any list of cores on one cycle (layer 5).

For every vote store of every core it subscribes to ``votes/<arbiter>/*``
(FIFO, bounded) and ``weights/<arbiter>`` (latest), and it follows the
vehicle state for the ``pose`` rule and the behaviors' liveliness tokens.
Each cycle it hands the pending samples to the stores (which decode, check
and keep the newest valid vote per behavior, see
:mod:`damn.arbiters.store`), lets every core decide, then publishes the
commands (``cmd/<arbiter>``) and after them the reports (``report/<arbiter>``:
a report carries every vote and costs more to encode).
"""

from __future__ import annotations

import asyncio
import functools
import math
from collections import Counter
from typing import Any, ClassVar, Literal

import msgspec

from damn.bus import Publisher, Subscription
from damn.clock import SystemClock
from damn.messages import ArbiterReport, Pose2D, VehicleState, WeightTable
from damn.node import Node, load_entry
from damn.transport.base import Closeable
from damn.wiring import Port, Wiring

from .core import ArbiterCore
from .steer import ArbiterConfig
from .store import VoteStore

Kind = Literal["turn", "speed", "drive"]


def _complete(fut: asyncio.Future[None]) -> None:
    if not fut.done():
        fut.set_result(None)


def _when_done(fut: asyncio.Future[None], _task: asyncio.Task[None]) -> None:
    _complete(fut)


class _Wakeup:
    """Wakes the on-arrival loop from the loop itself (``set``, as an ``asyncio.Event``
    would): completes the future it waits on, or makes it skip the next wait."""

    __slots__ = ("flag", "fut")

    def __init__(self) -> None:
        self.flag = False
        self.fut: asyncio.Future[None] | None = None

    def set(self) -> None:
        self.flag = True
        if self.fut is not None:
            _complete(self.fut)


#: The built-in ``kind`` s: a shorthand for a core entry and its configuration (the
#: arbiter's ``turn`` / ``speed`` tables and names), as deployment files write them.
KINDS: dict[str, str] = {
    "turn": "damn.arbiters.steer:TurnCore",
    "speed": "damn.arbiters.steer:SpeedCore",
    "drive": "damn.arbiters.steer:DriveCore",
}


def _config_dict(value: dict[str, Any] | ArbiterConfig | None) -> dict[str, Any] | ArbiterConfig:
    return value if isinstance(value, ArbiterConfig) else dict(value or {})


class ArbiterNode(Node):
    """An arbiter process hosting one or more :class:`~damn.arbiters.core.ArbiterCore`.

    The core is ``core = "module:Class"`` (an ArbiterCore subclass, or the class)
    with its ``config`` table, named after the process; or ``cores`` given
    directly (in code). ``kind`` is a shorthand for the built-in cores
    (:data:`KINDS`): ``turn`` and ``speed`` (configured by ``turn`` / ``speed``)
    and ``drive`` (a :class:`~damn.arbiters.steer.DriveCore`: a turn core
    ``turn_name``, a speed core ``speed_name`` and the vehicle's ``cmd/drive``).
    ``rate_hz`` is the fixed cycle; with ``on_arrival=True`` the arbiter also
    cycles as soon as votes arrive, at most once per ``min_interval_s``.
    """

    role: ClassVar[str] = "arbiter"

    def __init__(
        self,
        name: str,
        *,
        ns: str | None = None,
        kind: Kind = "turn",
        core: str | type[ArbiterCore] | None = None,
        config: dict[str, Any] | None = None,
        cores: list[ArbiterCore] | None = None,
        rate_hz: float = 10.0,
        on_arrival: bool = False,
        min_interval_s: float = 0.002,
        turn: dict[str, Any] | ArbiterConfig | None = None,
        speed: dict[str, Any] | ArbiterConfig | None = None,
        turn_name: str = "turn",
        speed_name: str = "speed",
        vehicle: str = "vehicle",
        report: bool = True,
        capacity: int = 65536,
    ) -> None:
        super().__init__(name, ns=ns)
        if kind not in KINDS:
            raise ValueError(f"arbiter kind must be one of {', '.join(KINDS)}, got {kind!r}")
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        self.rate_hz = rate_hz
        self.on_arrival = on_arrival
        self.min_interval_s = min_interval_s
        self.vehicle = vehicle
        self.publish_reports = report
        self.capacity = capacity
        self._declared: dict[str, Closeable] = {}  # vote keys declared to Zenoh
        if cores is not None:
            self.cores = list(cores)
            self.kind = "custom"
        else:
            if core is None:  # the shorthand: the built-in core and its tables
                core = KINDS[kind]
                presets: dict[str, Any] = {
                    "turn": _config_dict(turn),
                    "speed": _config_dict(speed),
                    "drive": {
                        "turn": _config_dict(turn),
                        "speed": _config_dict(speed),
                        "turn_name": turn_name,
                        "speed_name": speed_name,
                    },
                }
                config = presets[kind]
            cls = load_entry(core) if isinstance(core, str) else core
            if not (isinstance(cls, type) and issubclass(cls, ArbiterCore)):
                raise ValueError(f"core {core!r} is not an ArbiterCore subclass")
            self.cores = [cls.from_config(name, config or {})]
            self.kind = kind if core == KINDS[kind] else cls.__name__
        names = [s.arbiter for c in self.cores for s in c.stores]
        dup = [n for n, k in Counter(names).items() if k > 1]
        if dup:
            raise ValueError(f"arbiter {dup[0]!r} is hosted twice in {name!r}")
        self.cycles = 0
        self.cycles_without_command = 0
        self.commands = 0
        self.pose: Pose2D | None = None

    @property
    def stores(self) -> list[VoteStore[Any]]:
        """Every vote store of every hosted core."""
        return [s for c in self.cores for s in c.stores]

    def wiring(self) -> Wiring:
        t = self.topics
        w = Wiring()
        for core in self.cores:
            for s in core.stores:
                owner = next((p for p in core.parts if s in p.stores), core)
                w.subscribes.append(
                    Port(t.votes_all(s.arbiter), s.vote_type, owner.accepts, names=tuple(s.weights))
                )
                w.subscribes.append(Port(t.weights(s.arbiter), WeightTable))
                w.publishes.append(Port(t.report(s.arbiter), ArbiterReport))
            for out, ctype in core.outputs().items():
                w.publishes.append(Port(t.cmd(out), ctype))
        w.subscribes.append(Port(t.state(self.vehicle), VehicleState))
        return w

    def info(self) -> dict[str, str]:
        out = {
            "kind": self.kind,
            "cycles": str(self.cycles),
            "commands": str(self.commands),
            "instance": self.instance,
        }
        subs = getattr(self, "_votes", [])
        for i, store in enumerate(self.stores):
            a = store.arbiter
            out[f"{a}.mode"] = store.mode
            out[f"{a}.behaviors"] = ",".join(sorted(store.kept))
            for k, v in store.counters().items():
                if k != "received":  # the inbox's count below includes what is still queued
                    out[f"{a}.{k}" if k.startswith("status.") else f"{a}.votes_{k}"] = str(v)
            if i < len(subs):
                out[f"{a}.votes_received"] = str(subs[i].received)
                out[f"{a}.votes_dropped"] = str(subs[i].dropped)
        return out

    async def setup(self) -> None:
        t = self.topics
        self._votes: list[Subscription[Any]] = []
        self._weights: list[Subscription[Any]] = []
        for store in self.stores:
            store.on_bad = self.bus.stats.bad
            store.on_wrong = self.bus.stats.wrong
            self._votes.append(
                self.bus.subscribe(
                    t.votes_all(store.arbiter), store.vote_type, capacity=self.capacity
                )
            )
            self._weights.append(
                self.bus.subscribe(t.weights(store.arbiter), WeightTable, delivery="latest")
            )
        self._cmd_pubs: dict[str, Publisher[Any]] = {}
        for core in self.cores:
            for out, ctype in core.outputs().items():
                self._cmd_pubs[out] = self.bus.publisher(t.cmd(out), ctype, kind="command")
        self._report_pubs: dict[str, Publisher[Any]] = {
            s.arbiter: self.bus.publisher(t.report(s.arbiter), ArbiterReport) for s in self.stores
        }
        self._state = self.bus.subscribe(t.state(self.vehicle), VehicleState, delivery="latest")
        self._alive = self.bus.transport.watch_liveliness(t.alive_all("behavior"))
        self.spawn(self._watch_liveliness(), name="liveliness")
        await self._fetch_current_weights()

    async def _fetch_current_weights(self) -> None:
        """Ask the mode manager for the current tables, so a restarted arbiter
        uses the current mode at once (no reply: keep the configured weights)."""
        for store in self.stores:
            for table in await self.bus.query(
                self.topics.weights(store.arbiter), WeightTable, timeout=0.5
            ):
                store.apply_table(table)

    async def _watch_liveliness(self) -> None:
        while True:
            ev = await self._alive.recv()
            if not ev.alive:
                behavior = self.topics.last_chunk(ev.key)
                now = self.clock.now_ns()
                gone = [store.forget(behavior, now) for store in self.stores]
                if any(gone):
                    self.log.info("behavior %s left (liveliness lost)", behavior)
                    self._wake.set()

    async def run(self) -> None:
        loop = asyncio.get_running_loop()
        self._wake = _Wakeup()
        if not self.on_arrival:
            await self.every(self.rate_hz, self.cycle)
            return
        period = 1.0 / self.rate_hz
        last = -math.inf
        wake = self._wake
        votes = self._votes
        system_clock = isinstance(self.clock, SystemClock)
        # One future per wait, completed by whichever comes first: a vote inbox's
        # wake-up, a liveliness loss (``_wake.set``) or the fallback timer. No task
        # per inbox and no timer task (on the system clock), so a cycle on arrival
        # costs one loop wake-up, not the start and cancellation of several tasks.
        while True:
            if not wake.flag and not any(s.pending for s in votes):
                fut: asyncio.Future[None] = loop.create_future()
                wake.fut = fut
                for s in votes:
                    s.notify(fut)
                timer: asyncio.TimerHandle | asyncio.Task[None]
                if system_clock:
                    timer = loop.call_later(period, _complete, fut)
                else:  # a manual or simulated clock: only its own sleep knows the time
                    timer = loop.create_task(self.clock.sleep(period))
                    timer.add_done_callback(functools.partial(_when_done, fut))
                try:
                    await fut
                finally:
                    wake.fut = None
                    timer.cancel()
            wake.flag = False
            gap = loop.time() - last
            if gap < self.min_interval_s:
                await asyncio.sleep(self.min_interval_s - gap)
            last = loop.time()
            self.cycle()

    def ingest(self) -> None:
        """Take in everything pending: state, weight tables, votes."""
        now = self.clock.now_ns()
        state = self._state.drain()
        if state:
            self.pose = state[-1][1].pose
            for core in self.cores:
                core.observe(state[-1][1])
        for store, wsub, vsub in zip(self.stores, self._weights, self._votes, strict=True):
            for _, table in wsub.drain():
                if store.apply_table(table):
                    self.log.info(
                        "%s: weights v%d (mode %s)", store.arbiter, table.version, table.mode
                    )
            store.ingest(vsub.drain_raw(), now)
        if len(self._declared) != sum(len(s.kept) for s in self.stores):
            self._declare_votes()

    def _declare_votes(self) -> None:
        """Declare the vote key of every behavior kept (once each): Zenoh then resolves
        its route once instead of for every vote (the receive thread's largest cost at a
        high vote rate, docs/performance.md)."""
        for store in self.stores:
            for name in store.kept:
                key = self.topics.votes(store.arbiter, name)
                if key not in self._declared:
                    self._declared[key] = self.bus.transport.declare_keyexpr(key)

    def cycle(self) -> None:
        """One arbitration cycle: ingest, decide, publish commands, then reports."""
        self.ingest()
        now = self.clock.now_ns()
        self.cycles += 1
        decisions = [core.decide(now, self.pose) for core in self.cores]
        for d in decisions:
            # Newest first: a composite core adds its combined command last (a
            # DriveCore: turn, speed, then drive, the one a bridge follows).
            for out, cmd in reversed(d.commands.items()):
                if hasattr(cmd, "instance"):  # which process sent it: bridges follow the newest
                    cmd = msgspec.structs.replace(cmd, instance=self.instance)
                self._cmd_pubs[out].publish(cmd)
                self.commands += 1
        if not decisions[0].commands:
            self.cycles_without_command += 1
        if self.publish_reports:
            for d in decisions:
                for rep in d.reports:
                    if self.pose is not None:  # the pose decided for: replays re-decide exactly
                        rep = msgspec.structs.replace(rep, pose=self.pose)
                    self._report_pubs[rep.arbiter].publish(rep)
