"""The vote store: the receiver's rules, for any arbiter (layer 5).

A :class:`VoteStore` keeps the newest *valid* vote of each behavior voting for
one arbiter name and says, every cycle, which of them count. It is the
receiving half of the vote contract in ``docs/protocol.md`` ("Receiving
votes"), usable by any arbiter core whatever its vote type.

On receipt (:meth:`VoteStore.ingest` for encoded samples, :meth:`VoteStore.offer`
for decoded ones) a sample is *refused*, counted under its reason and changes
nothing, when:

- it does not decode or check (a :data:`~damn.messages.WIRE_REASONS` reason);
- ``header.source`` is not the last chunk of the key it came on (``key``), or
  is not a valid name (``name``): a sample on ``votes/turn/x`` never votes as
  ``avoid``;
- it was stamped at or before the moment its behavior's liveliness token went
  away (``departed``): in flight when its process died;
- it comes from a process that handed the name over in a hot swap while the
  owner's vote is fresh (``swapped``). A process other than the owner is a
  *candidate*: its vote is kept apart and takes the name over only at a cycle
  where it would be ``valid`` (:meth:`VoteStore.hand_over`), so a bad
  replacement never leaves the behavior out;
- it is older by (``stamp_ns``, ``seq``) than the vote kept for the same
  process (``older``), unless more than 1 s older (a restarted sender).

Within one batch the samples of each (key, process) are tried newest first by
(``stamp_ns``, ``seq``), whatever their arrival order, until one is kept; the
older ones of that batch are then *superseded* (counted, not decoded). So a
refused sample never displaces a good one, and an older vote never wins
because it arrived last.

Every cycle each kept vote gets one status (:meth:`VoteStore.status`):
``unknown``, ``zero_weight``, ``future``, ``stale``, ``pose``, ``space`` or
``valid`` (the first rule that applies, in that order).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any, Generic, Literal, TypeVar

import msgspec

from damn.clock import NS
from damn.geometry import angle_diff
from damn.messages import MESSAGE_TYPES, Codec, Message, Pose2D, WeightTable, WireError, peek_type
from damn.topics import check_name

V = TypeVar("V", bound=Message)

Status = Literal["unknown", "zero_weight", "future", "stale", "pose", "space", "valid"]
#: Reasons a vote sample is refused on receipt beyond the wire reasons.
StoreReason = Literal["key", "name", "departed", "swapped", "older"]
STORE_REASONS: tuple[StoreReason, ...] = ("key", "name", "departed", "swapped", "older")

RESTART_JUMP_NS = NS
"""A vote more than this much older than the kept one of the same process is taken:
the sender restarted (or its clock jumped back)."""


class _PeekHeader(msgspec.Struct):
    stamp_ns: int
    seq: int
    instance: str = ""


class _PeekVote(msgspec.Struct):
    header: _PeekHeader


_PEEK = msgspec.msgpack.Decoder(_PeekVote)


@dataclass(frozen=True, slots=True)
class Rules:
    """The validity thresholds of one store (an arbiter's ``[arbiters.NAME]`` values)."""

    future_tolerance_s: float = 0.1
    max_pose_distance_m: float = 2.0
    max_pose_heading_rad: float = 0.5
    pose_sensitive: bool = True  # vehicle-relative votes go wrong as the vehicle moves


@dataclass(slots=True)
class Kept:
    """A behavior's kept vote and when it was received (store clock, ns)."""

    msg: Any
    received_ns: int


class VoteStore(Generic[V]):
    """Newest valid vote per behavior for the arbiter ``arbiter``, with its weights.

    ``weights`` and ``default_weight`` are the configured table; a
    :class:`~damn.messages.WeightTable` with a higher version replaces them
    (:meth:`apply_table`). With ``default_weight`` None, behaviors not named
    in ``weights`` count only while ``weights`` is empty (then every behavior
    has weight 1); a stray sender never counts once a table names the others.
    ``space_check(msg)`` returns True when a vote speaks the arbiter's space.
    ``on_bad(key, error)`` is told of every sample refused by the codec (the
    node counts it in its statistics).
    """

    def __init__(
        self,
        arbiter: str,
        vote_type: type[V],
        *,
        weights: dict[str, float] | None = None,
        default_weight: float | None = None,
        rules: Rules | None = None,
        space_check: Callable[[V], bool] | None = None,
        on_bad: Callable[[str, WireError], None] | None = None,
    ) -> None:
        self.arbiter = check_name(arbiter, "arbiter")
        self.vote_type = vote_type
        self.rules = rules or Rules()
        self.space_check = space_check
        self.on_bad = on_bad
        self.on_wrong: Callable[[str, str, str], None] | None = None  # (key, got, expected)
        self._codec: Codec[V] = Codec(vote_type)
        self.kept: dict[str, Kept] = {}
        self.departed: dict[str, int] = {}  # behavior -> when its token went away (ns)
        # A hot swap: processes waiting to take a name over (behavior -> instance -> vote),
        # and the processes that handed a name over (their votes refused as ``swapped``).
        self.candidates: dict[str, dict[str, Kept]] = {}
        self.retired: dict[str, set[str]] = {}
        self.handovers = 0
        self.weights: dict[str, float] = dict(weights or {})
        self.default_weight = (
            default_weight if default_weight is not None else (0.0 if self.weights else 1.0)
        )
        self.mode = ""
        self.weights_version = -1
        self.received = 0  # samples offered (kept, refused or superseded)
        self.accepted = 0
        self.superseded = 0
        self.refused: Counter[str] = Counter()
        self.statuses: Counter[str] = Counter()

    # -- receipt --------------------------------------------------------------

    def ingest(self, samples: Iterable[tuple[str, bytes]], now_ns: int) -> None:
        """Take a batch of encoded samples (oldest arrival first)."""
        groups: dict[tuple[str, str], list[tuple[int, int, int, bytes]]] = {}
        order = 0
        for key, data in samples:
            order += 1
            try:
                h = _PEEK.decode(data).header
            except (msgspec.DecodeError, msgspec.ValidationError, RecursionError):
                self.received += 1
                self._decode(key, data)  # refused: counted under the codec's reason
                continue
            group = groups.pop((key, h.instance), None) or []
            group.append((h.stamp_ns, h.seq, order, data))
            groups[(key, h.instance)] = group  # re-inserted: newest arrivals last
        for (key, _instance), group in groups.items():
            group.sort(reverse=True)  # newest (stamp, seq) first; ties: latest arrival
            for i, (*_, data) in enumerate(group):
                self.received += 1
                msg = self._decode(key, data)
                if msg is None:
                    continue
                reason = self._offer(key, msg, now_ns)
                if reason is None or reason in ("older", "departed", "swapped"):
                    # Kept, or refused for its age or process: the older ones of this
                    # batch could only be refused for the same reason.
                    rest = len(group) - i - 1
                    self.received += rest
                    self.superseded += rest
                    break

    def offer(self, key: str, msg: V, now_ns: int) -> str | None:
        """Offer one decoded, checked vote that came on ``key``; the refusal reason, or None."""
        self.received += 1
        return self._offer(key, msg, now_ns)

    def _decode(self, key: str, data: bytes) -> V | None:
        try:
            return self._codec.decode(data)
        except WireError as e:
            self.refused[e.reason] += 1
            if self.on_bad is not None:
                self.on_bad(key, e)
            if e.reason == "schema" and self.on_wrong is not None:
                got = peek_type(data)
                if got in MESSAGE_TYPES and got != self.vote_type.__name__:
                    self.on_wrong(key, got, self.vote_type.__name__)
            return None

    def _refuse(self, reason: StoreReason) -> StoreReason:
        self.refused[reason] += 1
        return reason

    def _offer(self, key: str, msg: V, now_ns: int) -> StoreReason | None:
        h = msg.header  # type: ignore[attr-defined]
        src: str = h.source
        if key.rpartition("/")[2] != src:
            return self._refuse("key")
        try:
            check_name(src)
        except ValueError:
            return self._refuse("name")
        died = self.departed.get(src)
        if died is not None:
            if h.stamp_ns <= died:
                return self._refuse("departed")  # sent before its process died
            del self.departed[src]
        old = self.kept.get(src)
        if old is not None and h.instance != old.msg.header.instance:
            oh = old.msg.header
            owner_stale = now_ns - oh.stamp_ns > oh.ttl_s * NS
            if h.instance in self.retired.get(src, ()):
                # The older process of a swap that handed over: it counts again only
                # once the owner's vote is stale (a replacement that stopped voting).
                if not owner_stale:
                    return self._refuse("swapped")
            else:
                # Another process under this name (a hot swap): a candidate, counted
                # only once a cycle finds its vote valid (see :meth:`classify`).
                cands = self.candidates.setdefault(src, {})
                prev = cands.get(h.instance)
                if prev is not None and (h.stamp_ns, h.seq) <= (
                    prev.msg.header.stamp_ns,
                    prev.msg.header.seq,
                ):
                    return self._refuse("older")
                cands[h.instance] = Kept(msg, now_ns)
                self.accepted += 1
                return None
        elif old is not None:
            oh = old.msg.header
            if (h.stamp_ns, h.seq) <= (oh.stamp_ns, oh.seq) and (
                h.stamp_ns >= oh.stamp_ns - RESTART_JUMP_NS
            ):
                return self._refuse("older")
        if old is not None and h.instance != old.msg.header.instance:
            self.retired.setdefault(src, set()).discard(h.instance)
            self.retired[src].add(old.msg.header.instance)
        self.kept[src] = Kept(msg, now_ns)
        self.accepted += 1
        return None

    def forget(self, behavior: str, now_ns: int) -> bool:
        """Drop a behavior at once (its liveliness token went away at ``now_ns``).

        Votes it sent before then that are still in flight are refused
        (``departed``); a restarted process of the same name counts again from
        its first newer vote. True if a vote was kept.
        """
        self.departed[behavior] = now_ns
        self.retired.pop(behavior, None)
        self.candidates.pop(behavior, None)
        return self.kept.pop(behavior, None) is not None

    # -- weights --------------------------------------------------------------

    def apply_table(self, table: WeightTable) -> bool:
        """Use ``table`` if it is for this arbiter and newer than the current one."""
        if table.arbiter != self.arbiter or table.version <= self.weights_version:
            return False
        self.weights = dict(table.weights)
        self.default_weight = table.default_weight
        self.mode = table.mode
        self.weights_version = table.version
        return True

    def weight_of(self, behavior: str) -> float:
        """The weight ``behavior`` has under the current table."""
        return self.weights.get(behavior, self.default_weight)

    # -- validity -------------------------------------------------------------

    def status(self, kept: Kept, now_ns: int, pose: Pose2D | None) -> Status:
        """The validity of a kept vote at ``now_ns`` for the current ``pose``."""
        h = kept.msg.header
        name = h.source
        if name not in self.weights and self.default_weight == 0:
            return "unknown"
        if self.weight_of(name) <= 0:
            return "zero_weight"
        rules = self.rules
        if h.stamp_ns - now_ns > rules.future_tolerance_s * NS:
            return "future"
        if now_ns - h.stamp_ns > h.ttl_s * NS:
            return "stale"
        if rules.pose_sensitive and pose is not None and h.pose.frame == pose.frame:
            if math.hypot(h.pose.x - pose.x, h.pose.y - pose.y) > rules.max_pose_distance_m:
                return "pose"
            if abs(angle_diff(h.pose.theta, pose.theta)) > rules.max_pose_heading_rad:
                return "pose"
        if self.space_check is not None and not self.space_check(kept.msg):
            return "space"
        return "valid"

    def hand_over(self, now_ns: int, pose: Pose2D | None) -> None:
        """Give a behavior's name to a waiting process (a hot swap) whose newest vote is
        valid now, or at once if the owner's vote is stale; candidates whose own votes
        went stale are dropped. Called at the start of every :meth:`classify`."""
        for name in list(self.candidates):
            cands = self.candidates[name]
            for inst, k in list(cands.items()):
                if now_ns - k.msg.header.stamp_ns > k.msg.header.ttl_s * NS:
                    del cands[inst]
            if not cands:
                del self.candidates[name]
                continue
            inst, best = max(cands.items(), key=lambda kv: kv[1].msg.header.stamp_ns)
            owner = self.kept.get(name)
            owner_stale = owner is None or (
                now_ns - owner.msg.header.stamp_ns > owner.msg.header.ttl_s * NS
            )
            if owner_stale or self.status(best, now_ns, pose) == "valid":
                if owner is not None:
                    self.retired.setdefault(name, set()).add(owner.msg.header.instance)
                self.retired.get(name, set()).discard(inst)
                self.kept[name] = best
                del cands[inst]
                if not cands:
                    del self.candidates[name]
                self.handovers += 1

    def waiting(self, now_ns: int, pose: Pose2D | None) -> list[tuple[str, Kept, Status]]:
        """Votes of processes waiting to take a name over, with the status they have."""
        return [
            (n, k, self.status(k, now_ns, pose))
            for n in sorted(self.candidates)
            for _, k in sorted(self.candidates[n].items())
        ]

    def classify(self, now_ns: int, pose: Pose2D | None) -> list[tuple[str, Kept, Status]]:
        """Every kept vote with its status, sorted by behavior name (counted in
        ``status.<status>``: one per vote per cycle). Hands names over first."""
        self.hand_over(now_ns, pose)
        out = [
            (n, self.kept[n], self.status(self.kept[n], now_ns, pose)) for n in sorted(self.kept)
        ]
        for _, _, st in out:
            self.statuses[st] += 1
        return out

    def counters(self) -> dict[str, int]:
        """Monotonic counters: ``received``, ``accepted``, ``superseded``,
        ``refused.<reason>`` and ``status.<status>``."""
        out = {
            "received": self.received,
            "accepted": self.accepted,
            "superseded": self.superseded,
            "handovers": self.handovers,
        }
        out.update({f"refused.{r}": n for r, n in sorted(self.refused.items())})
        out.update({f"status.{s}": n for s, n in sorted(self.statuses.items())})
        return out
