"""The vote store: the receiver's rules, for any arbiter (layer 5).

A :class:`VoteStore` keeps the newest *valid* vote of each behavior voting for
one arbiter name and says, every cycle, which of them count. It is the
receiving half of the vote contract in ``docs/protocol.md`` ("Receiving
votes"), usable by any arbiter core whatever its vote type.

On receipt (:meth:`VoteStore.ingest` for encoded samples, or its two halves
:meth:`VoteStore.absorb` and :meth:`VoteStore.settle`; :meth:`VoteStore.offer`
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
import numpy as np
from numpy.typing import NDArray

from damn.clock import NS
from damn.geometry import angle_diff
from damn.messages import (
    MESSAGE_TYPES,
    BehaviorStatus,
    Codec,
    Message,
    Pose2D,
    WeightTable,
    WireError,
    peek_type,
)
from damn.topics import check_name

V = TypeVar("V", bound=Message)

Status = BehaviorStatus
"""A kept vote's status each cycle (the wire's :data:`~damn.messages.BehaviorStatus`)."""
#: Reasons a vote sample is refused on receipt beyond the wire reasons.
StoreReason = Literal["key", "name", "departed", "swapped", "older"]
STORE_REASONS: tuple[StoreReason, ...] = ("key", "name", "departed", "swapped", "older")
# Refusals for a sample's age or process: an older sample of the same batch and process
# could only be refused for the same reason, so it is not tried.
_AGE_REASONS = frozenset(("older", "departed", "swapped"))

RESTART_JUMP_NS = NS
"""A vote more than this much older than the kept one of the same process is taken:
the sender restarted (or its clock jumped back)."""


class _PeekHeader(msgspec.Struct, gc=False):
    stamp_ns: int
    seq: int
    instance: str = ""


class _PeekVote(msgspec.Struct, gc=False):  # one per sample: never tracked by the GC
    header: _PeekHeader


_PEEK = msgspec.msgpack.Decoder(_PeekVote)


@dataclass(frozen=True, slots=True)
class Rules:
    """The validity thresholds of one store (an arbiter's ``[arbiters.NAME]`` values)."""

    future_tolerance_s: float = 0.1
    max_pose_distance_m: float = 2.0
    max_pose_heading_rad: float = 0.5
    pose_sensitive: bool = True  # vehicle-relative votes go wrong as the vehicle moves


class Kept:
    """A behavior's kept vote and when it was received (store clock, ns).

    What the rules read every cycle is taken from the vote's header once, when it is
    kept (and again whenever ``msg`` is set): ``source``, ``stamp_ns``, ``seq``,
    ``instance``, ``pose`` and ``ttl_ns`` (``ttl_s`` in ns). ``space_ok`` caches the
    store's space check of this vote (None: not asked yet).
    """

    __slots__ = (
        "_msg",
        "instance",
        "pose",
        "received_ns",
        "seq",
        "source",
        "space_ok",
        "stamp_ns",
        "ttl_ns",
    )

    def __init__(self, msg: Any, received_ns: int) -> None:
        self.received_ns = received_ns
        self.msg = msg

    @property
    def msg(self) -> Any:
        """The vote (a decoded, checked message)."""
        return self._msg

    @msg.setter
    def msg(self, msg: Any) -> None:
        h = msg.header
        self._msg = msg
        self.source: str = h.source
        self.stamp_ns: int = h.stamp_ns
        self.seq: int = h.seq
        self.instance: str = h.instance
        self.pose: Pose2D = h.pose
        self.ttl_ns: float = h.ttl_s * NS
        self.space_ok: bool | None = None

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Kept):
            return NotImplemented
        return bool(self._msg == other._msg and self.received_ns == other.received_ns)

    __hash__ = None  # type: ignore[assignment]  # mutable, compared by value

    def __repr__(self) -> str:
        return f"Kept(msg={self._msg!r}, received_ns={self.received_ns!r})"


class _Rows:
    """The kept votes of one store as rows of one float64 matrix (``K`` columns).

    One row per behavior name, written when a cycle first counts that name's current
    vote (so a vote is converted from its float32 bytes once, however many cycles use
    it, and never for the votes superseded before a cycle); freed when the name is
    forgotten. :meth:`take` gives the rows of the counted votes, in the order asked.
    """

    def __init__(self, k: int) -> None:
        self.k = k
        self.matrix: NDArray[np.float64] = np.zeros((8, k))
        self.slot: dict[str, int] = {}
        self.written: list[Any] = [None] * 8  # the vote each row holds (by identity)
        self.free: list[int] = list(range(7, -1, -1))

    def _grow(self) -> None:
        n = self.matrix.shape[0]
        bigger = np.zeros((2 * n, self.k))
        bigger[:n] = self.matrix
        self.matrix = bigger
        self.written += [None] * n
        self.free += list(range(2 * n - 1, n - 1, -1))

    def release(self, name: str) -> None:
        s = self.slot.pop(name, None)
        if s is not None:
            self.written[s] = None
            self.free.append(s)

    def take(self, kepts: list[Kept]) -> NDArray[np.float64]:
        """(len(kepts), K) float64: the votes of ``kepts`` (each over this store's space,
        so ``msg.votes`` holds K float32), a view when their rows are already in order."""
        slot, written = self.slot, self.written
        idx: list[int] = []
        for kept in kepts:
            s = slot.get(kept.source)
            if s is None:
                if not self.free:
                    self._grow()
                    written = self.written
                s = slot[kept.source] = self.free.pop()
            msg = kept.msg
            if written[s] is not msg:
                self.matrix[s] = np.frombuffer(msg.votes, dtype="<f4")
                written[s] = msg
            idx.append(s)
        m = len(idx)
        if m and idx[0] == 0 and idx[-1] == m - 1 and idx == list(range(m)):
            return self.matrix[:m]
        return self.matrix.take(idx, axis=0)


class VoteStore(Generic[V]):
    """Newest valid vote per behavior for the arbiter ``arbiter``, with its weights.

    ``weights`` and ``default_weight`` are the configured table; a
    :class:`~damn.messages.WeightTable` with a higher version replaces them
    (:meth:`apply_table`). With ``default_weight`` None, behaviors not named
    in ``weights`` count only while ``weights`` is empty (then every behavior
    has weight 1); a stray sender never counts once a table names the others.
    ``space_check(msg)`` returns True when a vote speaks the arbiter's space.
    ``on_bad(key, error)`` is told of every sample refused by the codec (the
    node counts it in its statistics). ``space_check`` must depend on the vote only:
    its answer is kept with the vote. With ``rows`` = K > 0 the votes (``msg.votes``,
    K float32 for a vote over the arbiter's space) are also kept as rows of one
    float64 matrix, for :meth:`matrix`.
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
        rows: int = 0,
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
        self._rows = _Rows(rows) if rows > 0 else None
        # Samples absorbed and not settled yet: (key, process) -> (stamp, seq, order, data),
        # in arrival order; ``_order`` numbers the arrivals of the batch.
        self._pending: dict[tuple[str, str], list[tuple[int, int, int, bytes]]] = {}
        self._order = 0

    # -- receipt --------------------------------------------------------------

    def ingest(self, samples: Iterable[tuple[str, bytes]], now_ns: int) -> None:
        """Take a batch of encoded samples (oldest arrival first): :meth:`absorb` then
        :meth:`settle`."""
        self.absorb(samples)
        self.settle(now_ns)

    def absorb(self, samples: Iterable[tuple[str, bytes]]) -> None:
        """Peek at encoded samples (oldest arrival first) and hold them for :meth:`settle`.

        Only each sample's header is read (its stamp, seq and process): the cheap part of
        receipt, which a node may do as samples arrive, between cycles. A sample that
        does not even peek is refused now (counted under the codec's reason). Samples
        absorbed before one :meth:`settle` form one batch, whatever the number of calls.
        """
        groups = self._pending
        peek = _PEEK.decode
        order = self._order
        for key, data in samples:
            order += 1
            try:
                h = peek(data).header
            except (msgspec.DecodeError, msgspec.ValidationError, RecursionError):
                self.received += 1
                self._decode(key, data)  # refused: counted under the codec's reason
                continue
            gk = (key, h.instance)
            group = groups.get(gk)
            if group is None:
                groups[gk] = [(h.stamp_ns, h.seq, order, data)]
            else:
                group.append((h.stamp_ns, h.seq, order, data))
        self._order = order

    def settle(self, now_ns: int) -> None:
        """Decide on the samples absorbed since the last call, at ``now_ns``.

        Per (key, process) only the newest by (``stamp_ns``, ``seq``) is decoded and
        offered (ties: the latest arrival); the older ones are tried, newest first, only
        if it is refused for what it holds (a bad payload, a wrong name), and are
        otherwise counted as superseded, never decoded. Groups are taken in the order of
        their newest arrival."""
        groups = self._pending
        if not groups:
            return
        self._pending = {}
        self._order = 0
        items = list(groups.items())
        if len(items) > 1:
            items.sort(key=lambda kv: kv[1][-1][2])
        for (key, _instance), group in items:
            best = max(group) if len(group) > 1 else group[0]
            self.received += 1
            msg = self._decode(key, best[3])
            if msg is not None:
                reason = self._offer(key, msg, now_ns)
                if reason is None or reason in _AGE_REASONS:
                    rest = len(group) - 1
                    self.received += rest
                    self.superseded += rest
                    continue
            if len(group) > 1:
                self._fall_back(key, group, now_ns)

    def _fall_back(self, key: str, group: list[tuple[int, int, int, bytes]], now_ns: int) -> None:
        """The newest sample of ``group`` was refused for what it holds: try the older
        ones, newest first, until one is kept or refused for its age or process."""
        group.sort(reverse=True)
        for i, (*_, data) in enumerate(group[1:], start=1):
            self.received += 1
            msg = self._decode(key, data)
            if msg is None:
                continue
            reason = self._offer(key, msg, now_ns)
            if reason is None or reason in _AGE_REASONS:
                # Kept, or refused for its age or process: the older ones of this
                # batch could only be refused for the same reason.
                rest = len(group) - i - 1
                self.received += rest
                self.superseded += rest
                return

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
        named = key.rpartition("/")[2]
        if named != src:
            # Another behavior's vote on this key (a stale Zenoh key mapping after a
            # reconnect delivered it here, or a sender misnamed): as bad as a wrong type.
            if self.on_wrong is not None:
                kind = self.vote_type.__name__
                self.on_wrong(key, f"{kind} from {src!r}", f"{kind} from {named!r}")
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
        if old is not None and h.instance != old.instance:
            owner_stale = now_ns - old.stamp_ns > old.ttl_ns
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
                if prev is not None and (h.stamp_ns, h.seq) <= (prev.stamp_ns, prev.seq):
                    return self._refuse("older")
                cands[h.instance] = Kept(msg, now_ns)
                self.accepted += 1
                return None
        elif (
            old is not None
            and (h.stamp_ns, h.seq) <= (old.stamp_ns, old.seq)
            and h.stamp_ns >= old.stamp_ns - RESTART_JUMP_NS
        ):
            return self._refuse("older")
        if old is not None and h.instance != old.instance:
            self.retired.setdefault(src, set()).discard(h.instance)
            self.retired[src].add(old.instance)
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
        if self._rows is not None:
            self._rows.release(behavior)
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

    def _space_ok(self, kept: Kept) -> bool:
        ok = kept.space_ok
        if ok is None:
            ok = kept.space_ok = self.space_check is None or bool(self.space_check(kept.msg))
        return ok

    def status(self, kept: Kept, now_ns: int, pose: Pose2D | None) -> Status:
        """The validity of a kept vote at ``now_ns`` for the current ``pose``."""
        name = kept.source
        if name not in self.weights and self.default_weight == 0:
            return "unknown"
        if self.weight_of(name) <= 0:
            return "zero_weight"
        rules = self.rules
        if kept.stamp_ns - now_ns > rules.future_tolerance_s * NS:
            return "future"
        if now_ns - kept.stamp_ns > kept.ttl_ns:
            return "stale"
        p = kept.pose
        if rules.pose_sensitive and pose is not None and p.frame == pose.frame:
            if math.hypot(p.x - pose.x, p.y - pose.y) > rules.max_pose_distance_m:
                return "pose"
            if abs(angle_diff(p.theta, pose.theta)) > rules.max_pose_heading_rad:
                return "pose"
        if not self._space_ok(kept):
            return "space"
        return "valid"

    def hand_over(self, now_ns: int, pose: Pose2D | None) -> None:
        """Give a behavior's name to a waiting process (a hot swap) whose newest vote is
        valid now, or at once if the owner's vote is stale; candidates whose own votes
        went stale are dropped. Called at the start of every :meth:`classify`."""
        for name in list(self.candidates):
            cands = self.candidates[name]
            for inst, k in list(cands.items()):
                if now_ns - k.stamp_ns > k.ttl_ns:
                    del cands[inst]
            if not cands:
                del self.candidates[name]
                continue
            inst, best = max(cands.items(), key=lambda kv: kv[1].stamp_ns)
            owner = self.kept.get(name)
            owner_stale = owner is None or (now_ns - owner.stamp_ns > owner.ttl_ns)
            if owner_stale or self.status(best, now_ns, pose) == "valid":
                if owner is not None:
                    self.retired.setdefault(name, set()).add(owner.instance)
                self.retired.get(name, set()).discard(inst)
                self.kept[name] = best
                del cands[inst]
                if not cands:
                    del self.candidates[name]
                self.handovers += 1

    def waiting(self, now_ns: int, pose: Pose2D | None) -> list[tuple[str, Kept, Status]]:
        """Votes of processes waiting to take a name over, with the status they have."""
        if not self.candidates:
            return []
        return [
            (n, k, self.status(k, now_ns, pose))
            for n in sorted(self.candidates)
            for _, k in sorted(self.candidates[n].items())
        ]

    def classify(self, now_ns: int, pose: Pose2D | None) -> list[tuple[str, Kept, Status]]:
        """Every kept vote with its status, sorted by behavior name (counted in
        ``status.<status>``: one per vote per cycle). Hands names over first.

        The rules of :meth:`status`, with what does not change within a cycle (the
        table, the thresholds, the pose) looked up once."""
        if self.candidates:
            self.hand_over(now_ns, pose)
        kept = self.kept
        weights, default = self.weights, self.default_weight
        rules = self.rules
        future_ns = rules.future_tolerance_s * NS
        check_pose = rules.pose_sensitive and pose is not None
        frame, px, py, ptheta = "", 0.0, 0.0, 0.0
        if pose is not None:
            frame, px, py, ptheta = pose.frame, pose.x, pose.y, pose.theta
        max_d, max_h = rules.max_pose_distance_m, rules.max_pose_heading_rad
        space_ok = self._space_ok
        hypot = math.hypot
        out: list[tuple[str, Kept, Status]] = []
        counts: dict[str, int] = {}
        for n in sorted(kept):
            k = kept[n]
            st: Status
            w = weights.get(n)
            if w is None and default == 0:
                st = "unknown"
            elif (default if w is None else w) <= 0:
                st = "zero_weight"
            elif k.stamp_ns - now_ns > future_ns:
                st = "future"
            elif now_ns - k.stamp_ns > k.ttl_ns:
                st = "stale"
            elif (
                check_pose
                and (p := k.pose).frame == frame
                and (hypot(p.x - px, p.y - py) > max_d or abs(angle_diff(p.theta, ptheta)) > max_h)
            ):
                st = "pose"
            elif not (k.space_ok if k.space_ok is not None else space_ok(k)):
                st = "space"
            else:
                st = "valid"
            out.append((n, k, st))
            counts[st] = counts.get(st, 0) + 1
        self.statuses.update(counts)
        return out

    def keep_rows(self, k: int) -> None:
        """Keep the votes (``msg.votes``: K float32) as rows of one float64 matrix too,
        for :meth:`matrix` (the ``rows`` argument, for a store made elsewhere)."""
        if k < 1:
            raise ValueError(f"rows must be >= 1, got {k}")
        if self._rows is None or self._rows.k != k:
            self._rows = _Rows(k)

    def matrix(self, kepts: list[Kept]) -> NDArray[np.float64]:
        """The votes of ``kepts`` (kept votes over this store's space) as the rows of a
        (len(kepts), K) float64 array, in that order; each vote is converted from its
        float32 bytes once, the first time it is asked for. Needs ``rows`` = K."""
        if self._rows is None:
            raise ValueError("this store keeps no rows (made without rows=K)")
        return self._rows.take(kepts)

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
