"""What a recording holds for re-deciding: votes per (behavior, process), reports,
weight tables and commands, read in one pass (layer 6).

Part of :mod:`damn.operator.rearbitrate`.
"""

from __future__ import annotations

import bisect
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec

from damn.clock import NS
from damn.messages import (
    ANY_CODEC,
    ArbiterReport,
    BehaviorEntry,
    Message,
    Pose2D,
    VehicleState,
    WeightTable,
    WireError,
    peek_type,
)
from damn.operator.recording import samples, split_key, stamp_of

# --------------------------------------------------------------------------- the recording


class PeekHeader(msgspec.Struct):
    source: str
    seq: int
    stamp_ns: int
    instance: str = ""


class PeekVote(msgspec.Struct):
    header: PeekHeader


PEEK = msgspec.msgpack.Decoder(PeekVote)


@dataclass(slots=True)
class RecordedVote:
    order: int  # receive order in the file
    key: str
    data: bytes
    stamp_ns: int
    seq: int
    msg: Any = None  # decoded when needed


@dataclass
class VoteStream:
    """The recorded votes of one (behavior, process) for one arbiter, by (stamp, seq)."""

    votes: list[RecordedVote] = field(default_factory=list)
    fed: int = 0  # votes[:fed] went to the store already
    stamps: list[int] = field(default_factory=list)

    def sort(self) -> None:
        self.votes.sort(key=lambda v: (v.stamp_ns, v.seq, v.order))
        self.stamps = [v.stamp_ns for v in self.votes]

    def take_until(self, stamp_ns: int, entry: BehaviorEntry) -> list[RecordedVote]:
        """The votes not fed yet up to the one ``entry`` reports, in (stamp, seq) order.

        Several votes of one process may share a stamp (on simulated time, two in
        one tick). The report tells them apart by content (its votes, and
        ``max_speed``): the first of them that matches is the kept one, and the
        later ones stay for later cycles (the arbiter had not got them yet, or
        never did).
        """
        lo = bisect.bisect_left(self.stamps, stamp_ns)
        end = bisect.bisect_right(self.stamps, stamp_ns, lo=lo)
        if end - lo > 1:
            same = next((i for i in range(lo, end) if matches(self.votes[i], entry)), None)
            if same is not None:
                end = same + 1
        out = self.votes[self.fed : end] if end > self.fed else []
        self.fed = max(self.fed, end)
        return out

    def has(self, stamp_ns: int) -> bool:
        i = bisect.bisect_left(self.stamps, stamp_ns)
        return i < len(self.stamps) and self.stamps[i] == stamp_ns


@dataclass(slots=True)
class RecordedReport:
    data: bytes
    msg: ArbiterReport
    state_pose: Pose2D | None  # the newest state/vehicle received before it


@dataclass
class Recorded:
    reports: dict[str, list[RecordedReport]] = field(default_factory=dict)
    votes: dict[str, dict[tuple[str, str], VoteStream]] = field(default_factory=dict)
    vote_types: dict[str, Counter[str]] = field(default_factory=dict)
    tables: dict[str, dict[int, WeightTable]] = field(default_factory=dict)
    commands: dict[str, dict[int, list[tuple[bytes, Message]]]] = field(default_factory=dict)
    t0_ns: int | None = None


def load_recording(path: Path, vehicle: str) -> dict[str, Recorded]:
    """Per namespace, what the recording holds for re-deciding (one pass, receive order)."""
    recs: dict[str, Recorded] = {}
    last_state: dict[str, bytes] = {}  # namespace -> newest state/<vehicle> payload
    poses: dict[bytes, Pose2D | None] = {}
    families = ("report/", "votes/", "weights/", "cmd/")
    state_rest = f"state/{vehicle}"

    def pose_of(data: bytes | None) -> Pose2D | None:
        if data is None:
            return None
        if data not in poses:
            try:
                st = ANY_CODEC.decode(data)
            except WireError:
                st = None
            poses[data] = st.pose if isinstance(st, VehicleState) else None
        return poses[data]

    for order, s in enumerate(samples(path)):
        split = split_key(s.key)
        if split is None:
            continue
        ns, rest = split
        if rest == state_rest:
            last_state[ns] = s.data
            continue
        if not rest.startswith(families):
            continue
        rec = recs.setdefault(ns, Recorded())
        parts = rest.split("/")
        if parts[0] == "votes" and len(parts) == 3:
            try:
                h = PEEK.decode(s.data).header
            except (msgspec.DecodeError, msgspec.ValidationError):
                continue  # the store would refuse it: it can never be kept
            arbiter = parts[1]
            rec.vote_types.setdefault(arbiter, Counter())[peek_type(s.data) or "?"] += 1
            rec.votes.setdefault(arbiter, {}).setdefault(
                (parts[2], h.instance), VoteStream()
            ).votes.append(RecordedVote(order, rest, s.data, h.stamp_ns, h.seq))
            continue
        try:
            msg = ANY_CODEC.decode(s.data)
        except WireError:
            continue
        stamp = stamp_of(msg)
        if parts[0] == "report" and isinstance(msg, ArbiterReport) and len(parts) == 2:
            state_pose = pose_of(last_state.get(ns)) if msg.pose is None else None
            rec.reports.setdefault(msg.arbiter, []).append(RecordedReport(s.data, msg, state_pose))
            rec.t0_ns = msg.stamp_ns if rec.t0_ns is None else min(rec.t0_ns, msg.stamp_ns)
        elif parts[0] == "weights" and isinstance(msg, WeightTable):
            rec.tables.setdefault(msg.arbiter, {}).setdefault(msg.version, msg)
        elif parts[0] == "cmd" and stamp is not None:
            rec.commands.setdefault(rest, {}).setdefault(stamp, []).append((s.data, msg))
    for rec in recs.values():
        for streams in rec.votes.values():
            for stream in streams.values():
                stream.sort()
        for reps in rec.reports.values():
            reps.sort(key=lambda r: (r.msg.stamp_ns, r.msg.seq))
    return recs


def pick_namespace(
    path: Path, recs: dict[str, Recorded], ns: str | None, prefer: str | None
) -> str:
    found = sorted(n for n, r in recs.items() if r.reports)
    if ns is not None:
        if ns not in found:
            raise ValueError(f"{path}: no arbiter reports in namespace {ns!r} (found {found})")
        return ns
    if not found:
        raise ValueError(f"{path}: no arbiter reports (report/*) to re-decide")
    if len(found) > 1:
        if prefer in found:
            return prefer
        raise ValueError(
            f"{path}: reports of several namespaces {found}: choose with damn --ns NAME"
        )
    return found[0]


def vote_stamp(rep: ArbiterReport, age_s: float) -> int:
    return rep.stamp_ns - round(age_s * NS)


def matches(vote: RecordedVote, entry: BehaviorEntry) -> bool:
    """Whether ``vote`` has the content ``entry`` reports (votes when reported, max_speed)."""
    if vote.msg is None:
        try:
            vote.msg = ANY_CODEC.decode(vote.data)
        except WireError:
            return False  # the store refuses it: never the kept vote
    return same_content(vote.msg, entry)


def same_content(msg: Any, entry: BehaviorEntry) -> bool:
    votes = getattr(msg, "votes", b"")
    if entry.votes and votes != entry.votes:
        return False
    return getattr(msg, "max_speed", None) == entry.max_speed
