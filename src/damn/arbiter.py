"""Turn and speed arbiters (layer 5).

The arbitration itself is pure: :class:`TurnCore` and :class:`SpeedCore` keep
the latest vote per behavior, decide which votes are valid, and fuse them with
the functions of :mod:`damn.fusion`. :class:`ArbiterNode` is the process around
them: it receives votes, weight tables and vehicle state over the bus, forgets
a behavior as soon as its liveliness token goes away, cycles at a fixed rate or
on arrival, and publishes a command and a report every cycle.

Validity of a behavior's latest vote, in this order (the report names it):

- ``unknown``: no weight table names the behavior and the default weight is 0;
- ``zero_weight``: the current table gives it weight 0;
- ``future``: stamped more than ``future_tolerance_s`` ahead of the arbiter's
  clock (clock skew between machines is bounded, never trusted blindly);
- ``stale``: older than its own time-to-live;
- ``pose``: computed for a pose farther than ``max_pose_distance_m`` or
  ``max_pose_heading_rad`` from the current vehicle pose (turn votes are
  vehicle-relative, so motion makes them wrong);
- ``space``: the votes are over a different command space than the arbiter's;
- ``valid``: counted. Weights are renormalized over the valid behaviors.

Strategies: ``fusion`` (the paper: normalized weighted sum, smoothing,
sub-bin interpolation), ``priority`` (the highest-priority valid behavior
wins with its own best option: subsumption / twist_mux semantics) and
``average`` (weighted mean of each behavior's preferred command: motor-schema
vector averaging, which the paper criticizes). The last two are baselines.
"""

from __future__ import annotations

import asyncio
import math
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field

import damn.fusion as fusion
from damn.behavior import space_spec
from damn.bus import Publisher, Subscription
from damn.messages import (
    ArbiterReport,
    BehaviorEntry,
    DriveCommand,
    Message,
    Pose2D,
    SpaceSpec,
    SpeedCommand,
    SpeedVotes,
    TurnCommand,
    TurnVotes,
    VehicleState,
    WeightTable,
    pack_f32,
    unpack_f32,
    vote_instance,
)
from damn.node import Node
from damn.spaces import CommandSpace, curvature_space, speed_space

NS = 1_000_000_000
Strategy = Literal["fusion", "priority", "average"]


class ArbiterConfig(BaseModel):
    """Configuration of one arbiter core (also the ``[arbiters.NAME]`` table of a deployment)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    strategy: Strategy = "fusion"
    bins: int = Field(51, ge=3, le=100_000)
    max_curvature: float = Field(0.125, gt=0, description="1/m; the turn space is +-this")
    max_speed: float = Field(2.0, gt=0, description="m/s; top of the speed space")
    speed_mode: Literal["min_of_max", "bins"] = "min_of_max"
    smoothing_sigma_bins: float = Field(1.0, ge=0)
    interpolate: bool = True
    default_weight: float = Field(1.0, ge=0)
    weights: dict[str, float] = Field(default_factory=dict)
    priorities: dict[str, float] = Field(default_factory=dict)
    max_pose_distance_m: float = Field(2.0, gt=0)
    max_pose_heading_rad: float = Field(0.5, gt=0)
    future_tolerance_s: float = Field(0.1, ge=0)
    report_votes_every: int = Field(
        1, ge=1, description="include each behavior's votes in every k-th report only"
    )


def angle_diff(a: float, b: float) -> float:
    """Smallest signed difference a - b, in (-pi, pi]."""
    d = (a - b + math.pi) % (2 * math.pi) - math.pi
    return d if d != -math.pi else math.pi


@dataclass
class _Entry:
    msg: Any
    received_ns: int


@dataclass
class CycleResult:
    """What one cycle decided: the command (None: no valid votes) and the report."""

    command: float | None
    report: ArbiterReport
    valid: list[str] = field(default_factory=list)


class _Core:
    """Shared bookkeeping: latest vote per behavior, weights, validity."""

    kind: ClassVar[str]

    def __init__(self, name: str, config: ArbiterConfig) -> None:
        self.name = name
        self.config = config
        self.latest: dict[str, _Entry] = {}
        self.departed: dict[str, int] = {}  # behavior -> when its token went away (ns)
        self.instances: dict[str, set[str]] = {}  # behavior -> process instances seen
        self.weights: dict[str, float] = dict(config.weights)
        self.default_weight = config.default_weight
        self.table_names: set[str] = set(config.weights)
        self.mode = ""
        self.weights_version = -1
        self.seq = 0

    # -- inputs ---------------------------------------------------------------

    def offer(self, msg: Any, now_ns: int) -> None:
        """Keep ``msg`` if it is the newest from its behavior (by stamp, then seq).

        Two processes may briefly share a behavior name (a hot swap). The
        newest *instance* owns the name: the first vote of an instance not seen
        before takes over, and the older instance's votes are ignored — unless
        the owner's latest vote has gone stale, so a replacement that dies
        hands the name back to the one still voting.
        """
        h = msg.header
        src = h.source
        died = self.departed.get(src)
        if died is not None:
            if h.stamp_ns <= died:
                return  # sent before its process died, delivered after: obsolete
            del self.departed[src]
        seen = self.instances.setdefault(src, set())
        old = self.latest.get(src)
        if old is not None:
            oh = old.msg.header
            if h.instance != oh.instance:
                owner_stale = now_ns - oh.stamp_ns > oh.ttl_s * NS
                if h.instance in seen and not owner_stale:
                    return  # the older process of a swap: superseded
            elif (h.stamp_ns, h.seq) < (oh.stamp_ns, oh.seq) and h.stamp_ns >= oh.stamp_ns - NS:
                return  # reordered older vote; a >1 s jump back means a restarted sender
        seen.add(h.instance)
        self.latest[src] = _Entry(msg, now_ns)

    def forget(self, behavior: str, now_ns: int) -> bool:
        """Drop a behavior at once (its liveliness token went away at ``now_ns``).

        Votes it sent before then that are still in flight are ignored; a
        restarted process with the same name counts again with its new votes.
        """
        self.departed[behavior] = now_ns
        self.instances.pop(behavior, None)
        return self.latest.pop(behavior, None) is not None

    def apply_table(self, table: WeightTable) -> bool:
        """Use ``table`` if it is newer than the current one; atomic swap."""
        if table.arbiter != self.name or table.version <= self.weights_version:
            return False
        self.weights = dict(table.weights)
        self.table_names = set(table.weights)
        self.default_weight = table.default_weight
        self.mode = table.mode
        self.weights_version = table.version
        return True

    def weight_of(self, behavior: str) -> float:
        return self.weights.get(behavior, self.default_weight)

    # -- validity -------------------------------------------------------------

    def status_of(
        self, entry: _Entry, now_ns: int, pose: Pose2D | None, spec: SpaceSpec | None
    ) -> str:
        h = entry.msg.header
        name = h.source
        if name not in self.table_names and self.default_weight == 0:
            return "unknown"
        if self.weight_of(name) <= 0:
            return "zero_weight"
        if h.stamp_ns - now_ns > self.config.future_tolerance_s * NS:
            return "future"
        if now_ns - h.stamp_ns > h.ttl_s * NS:
            return "stale"
        if self.pose_sensitive and pose is not None and h.pose.frame == pose.frame:
            dist = math.hypot(h.pose.x - pose.x, h.pose.y - pose.y)
            if dist > self.config.max_pose_distance_m:
                return "pose"
            if abs(angle_diff(h.pose.theta, pose.theta)) > self.config.max_pose_heading_rad:
                return "pose"
        msg_spec = getattr(entry.msg, "space", None)
        if spec is not None and msg_spec is not None and msg_spec != spec:
            return "space"
        return "valid"

    pose_sensitive: ClassVar[bool] = True

    def _report(self, now_ns: int, status: str, **kw: Any) -> ArbiterReport:
        return ArbiterReport(
            arbiter=self.name,
            seq=self.seq,
            stamp_ns=now_ns,
            strategy=self.config.strategy,
            status=status,
            mode=self.mode,
            weights_version=self.weights_version,
            **kw,
        )


class TurnCore(_Core):
    """Turn arbitration over a curvature space (pure; no I/O)."""

    kind = "turn"

    def __init__(self, name: str, config: ArbiterConfig) -> None:
        super().__init__(name, config)
        self.space: CommandSpace = curvature_space(config.bins, config.max_curvature)
        self.spec = space_spec(self.space)

    def cycle(self, now_ns: int, pose: Pose2D | None) -> CycleResult:
        """Decide one command from the latest votes at time ``now_ns``."""
        self.seq += 1
        entries: list[BehaviorEntry] = []
        rows: list[bytes] = []
        weights: list[float] = []
        names: list[str] = []
        with_votes = self.seq % self.config.report_votes_every == 0
        for name in sorted(self.latest):
            entry = self.latest[name]
            status = self.status_of(entry, now_ns, pose, self.spec)
            w = self.weight_of(name)
            entries.append(
                BehaviorEntry(
                    name=name,
                    status=status,
                    weight=w,
                    age_s=(now_ns - entry.msg.header.stamp_ns) / NS,
                    votes=entry.msg.votes if with_votes else b"",
                    instance=entry.msg.header.instance,
                )
            )
            if status == "valid":
                rows.append(entry.msg.votes)
                weights.append(w)
                names.append(name)
        if not rows:
            return CycleResult(
                None, self._report(now_ns, "no_valid_votes", space=self.spec, behaviors=entries)
            )
        # One buffer for all rows: the votes were checked on receipt (finite, in [-1, +1]).
        votes = np.frombuffer(b"".join(rows), dtype="<f4").astype(np.float64).reshape(len(rows), -1)
        w_arr = np.asarray(weights)
        strategy = self.config.strategy
        if strategy == "fusion":
            result = fusion.fuse(
                self.space,
                votes,
                w_arr,
                sigma_bins=self.config.smoothing_sigma_bins,
                interpolate=self.config.interpolate,
            )
            command, chosen = result.command, result.peak_index
            weighted, smoothed = result.weighted, result.smoothed
        elif strategy == "priority":
            prios = [self.config.priorities.get(n, weights[i]) for i, n in enumerate(names)]
            winner = fusion.priority_select(prios)
            chosen = fusion.best_option(votes[winner])
            command = float(self.space.values[chosen])
            weighted = smoothed = fusion.weighted_sum(votes, w_arr)
        else:  # average
            preferred = fusion.preferred_commands(self.space, votes)
            command = fusion.weighted_average_command(preferred, w_arr)
            chosen = self.space.nearest_index(command)
            weighted = smoothed = fusion.weighted_sum(votes, w_arr)
        latency = {n: (now_ns - self.latest[n].msg.header.stamp_ns) / NS for n in names}
        report = self._report(
            now_ns,
            "ok",
            space=self.spec,
            behaviors=entries,
            weighted=pack_f32(weighted),
            smoothed=pack_f32(smoothed),
            chosen_bin=int(chosen),
            command=float(command),
            latency_s=latency,
        )
        return CycleResult(float(command), report, names)


class SpeedCore(_Core):
    """Speed arbitration: min of each behavior's max speed, or fusion over speed bins."""

    kind = "speed"
    pose_sensitive = False  # a speed limit does not depend on where the vehicle is

    def __init__(self, name: str, config: ArbiterConfig) -> None:
        super().__init__(name, config)
        self.space = speed_space(config.bins, config.max_speed)
        self.spec = space_spec(self.space)

    def cycle(self, now_ns: int, pose: Pose2D | None) -> CycleResult:
        self.seq += 1
        entries: list[BehaviorEntry] = []
        maxima: list[float] = []
        rows: list[NDArray[np.float64]] = []
        weights: list[float] = []
        names: list[str] = []
        bins_mode = self.config.speed_mode == "bins"
        for name in sorted(self.latest):
            entry = self.latest[name]
            msg: SpeedVotes = entry.msg
            status = self.status_of(entry, now_ns, pose, self.spec if bins_mode else None)
            if status == "valid" and (
                msg.max_speed is None if not bins_mode else msg.space is None
            ):
                status = "space"  # this vote does not speak this arbiter's mode
            entries.append(
                BehaviorEntry(
                    name=name,
                    status=status,
                    weight=self.weight_of(name),
                    age_s=(now_ns - msg.header.stamp_ns) / NS,
                    votes=msg.votes,
                    max_speed=msg.max_speed,
                    instance=msg.header.instance,
                )
            )
            if status == "valid":
                names.append(name)
                if bins_mode:
                    rows.append(unpack_f32(msg.votes))
                    weights.append(self.weight_of(name))
                else:
                    assert msg.max_speed is not None
                    maxima.append(msg.max_speed)
        if not names:
            return CycleResult(
                None, self._report(now_ns, "no_valid_votes", space=self.spec, behaviors=entries)
            )
        extra: dict[str, Any] = {}
        if bins_mode:
            result = fusion.fuse(
                self.space,
                np.vstack(rows),
                np.asarray(weights),
                sigma_bins=self.config.smoothing_sigma_bins,
                interpolate=self.config.interpolate,
            )
            command = result.command
            extra = {
                "weighted": pack_f32(result.weighted),
                "smoothed": pack_f32(result.smoothed),
                "chosen_bin": result.peak_index,
            }
        else:
            best = fusion.min_of_max(maxima)
            assert best is not None
            command = min(best, self.config.max_speed)
        latency = {n: (now_ns - self.latest[n].msg.header.stamp_ns) / NS for n in names}
        report = self._report(
            now_ns,
            "ok",
            space=self.spec,
            behaviors=entries,
            command=float(command),
            latency_s=latency,
            **extra,
        )
        return CycleResult(float(command), report, names)


Kind = Literal["turn", "speed", "drive"]


class ArbiterNode(Node):
    """An arbiter process: ``kind`` ``turn``, ``speed``, or ``drive`` (both, combined).

    A ``drive`` arbiter runs a turn core named ``turn_name`` and a speed core
    named ``speed_name`` on one cycle and also publishes a DriveCommand on
    ``cmd/drive`` (speed 0 while no speed vote is valid) for the vehicle bridge.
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
        if kind not in ("turn", "speed", "drive"):
            raise ValueError(f"arbiter kind must be turn, speed or drive, got {kind!r}")
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        self.kind = kind
        self.rate_hz = rate_hz
        self.on_arrival = on_arrival
        self.min_interval_s = min_interval_s
        self.vehicle = vehicle
        self.publish_reports = report
        self.capacity = capacity
        self.cores: list[TurnCore | SpeedCore] = []
        if kind in ("turn", "drive"):
            cfg = turn if isinstance(turn, ArbiterConfig) else ArbiterConfig(**(turn or {}))
            self.cores.append(TurnCore(turn_name if kind == "drive" else name, cfg))
        if kind in ("speed", "drive"):
            cfg = speed if isinstance(speed, ArbiterConfig) else ArbiterConfig(**(speed or {}))
            self.cores.append(SpeedCore(speed_name if kind == "drive" else name, cfg))
        self.cycles = 0
        self.cycles_without_command = 0
        self.pose: Pose2D | None = None

    def info(self) -> dict[str, str]:
        out = {"kind": self.kind, "cycles": str(self.cycles)}
        for i, core in enumerate(self.cores):
            out[f"{core.name}.mode"] = core.mode
            out[f"{core.name}.behaviors"] = ",".join(sorted(core.latest))
            if i < len(getattr(self, "_votes", [])):
                out[f"{core.name}.votes_received"] = str(self._votes[i].received)
                out[f"{core.name}.votes_superseded"] = str(self._votes[i].superseded)
                out[f"{core.name}.votes_dropped"] = str(self._votes[i].dropped)
        return out

    async def setup(self) -> None:
        t = self.topics
        self._votes: list[Subscription[Any]] = []
        self._weights: list[Subscription[Any]] = []
        self._cmd_pubs: list[Publisher[Any]] = []
        self._report_pubs: list[Publisher[Any]] = []
        for core in self.cores:
            vtype = TurnVotes if core.kind == "turn" else SpeedVotes
            self._votes.append(
                self.bus.subscribe(t.votes_all(core.name), vtype, capacity=self.capacity)
            )
            self._weights.append(
                self.bus.subscribe(t.weights(core.name), WeightTable, delivery="latest")
            )
            ctype: type[Message] = TurnCommand if core.kind == "turn" else SpeedCommand
            self._cmd_pubs.append(self.bus.publisher(t.cmd(core.name), ctype, kind="command"))
            self._report_pubs.append(self.bus.publisher(t.report(core.name), ArbiterReport))
        self._drive = (
            self.bus.publisher(t.cmd("drive"), DriveCommand, kind="command")
            if self.kind == "drive"
            else None
        )
        self._state = self.bus.subscribe(t.state(self.vehicle), VehicleState, delivery="latest")
        self._alive = self.bus.transport.watch_liveliness(t.alive_all("behavior"))
        self.spawn(self._watch_liveliness(), name="liveliness")
        await self._fetch_current_weights()

    async def _fetch_current_weights(self) -> None:
        """Ask the mode manager for the current tables, so a restarted arbiter
        uses the current mode at once (no reply: keep the configured weights)."""
        for core in self.cores:
            for table in await self.bus.query(
                self.topics.weights(core.name), WeightTable, timeout=0.5
            ):
                core.apply_table(table)

    async def _watch_liveliness(self) -> None:
        while True:
            ev = await self._alive.recv()
            if not ev.alive:
                behavior = self.topics.last_chunk(ev.key)
                now = self.clock.now_ns()
                gone = [core.forget(behavior, now) for core in self.cores]
                if any(gone):
                    self.log.info("behavior %s left (liveliness lost)", behavior)
                    self._wake.set()

    async def run(self) -> None:
        self._wake = asyncio.Event()
        if not self.on_arrival:
            await self.every(self.rate_hz, self.cycle)
            return
        period = 1.0 / self.rate_hz
        last = -math.inf
        loop = asyncio.get_running_loop()
        while True:
            waits: list[asyncio.Future[Any]] = [
                asyncio.ensure_future(s.wait()) for s in self._votes
            ]
            waits.append(asyncio.ensure_future(self._wake.wait()))
            waits.append(asyncio.ensure_future(self.clock.sleep(period)))
            try:
                await asyncio.wait(waits, return_when=asyncio.FIRST_COMPLETED)
            finally:
                for w in waits:
                    w.cancel()
            self._wake.clear()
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
        for core, wsub, vsub in zip(self.cores, self._weights, self._votes, strict=True):
            for _, table in wsub.drain():
                if core.apply_table(table):
                    self.log.info("%s: weights v%d (mode %s)", core.name, table.version, table.mode)
            # Only the newest vote of each sending process matters: the others are never
            # decoded, so the work per cycle is bounded by the number of behaviors (and a
            # hot swap's two processes sharing one key are both seen).
            for _, msg in vsub.drain_newest(vote_instance):
                core.offer(msg, now)

    def cycle(self) -> None:
        """One arbitration cycle: ingest, decide, publish commands, then reports
        (the commands go out first: a report carries every vote and costs more)."""
        self.ingest()
        now = self.clock.now_ns()
        self.cycles += 1
        results = [core.cycle(now, self.pose) for core in self.cores]
        decided: list[float | None] = [r.command for r in results]
        for core, cmd_pub, command in zip(self.cores, self._cmd_pubs, decided, strict=True):
            if command is None:
                continue
            if core.kind == "turn":
                cmd_pub.publish(
                    TurnCommand(source=core.name, seq=core.seq, stamp_ns=now, curvature=command)
                )
            else:
                cmd_pub.publish(
                    SpeedCommand(source=core.name, seq=core.seq, stamp_ns=now, speed=command)
                )
        if decided[0] is None:
            self.cycles_without_command += 1
        if self._drive is not None:
            curvature, speed = decided
            if curvature is not None:
                self._drive.publish(
                    DriveCommand(
                        source=self.name,
                        seq=self.cycles,
                        stamp_ns=now,
                        curvature=curvature,
                        speed=speed if speed is not None else 0.0,
                    )
                )
        if self.publish_reports:
            for rep_pub, result in zip(self._report_pubs, results, strict=True):
                rep_pub.publish(result.report)
