"""Re-deciding a recording: its votes, weight tables and poses through the cores again (layer 6).

``damn replay F.mcap --rearbitrate`` feeds what a recording holds through the
arbiter cores of :mod:`damn.arbiters` offline, cycle by cycle, and compares the
commands they decide with the recorded ``cmd/*``, byte for byte. With other
weights or another strategy (``--set turn.weights.avoid=0.5``,
``--strategy average``) it shows what would have been decided from the same
inputs (open loop: the vehicle does not move differently).

What makes exact reproduction possible
--------------------------------------

A core is a pure function of its vote store, its configuration, the cycle's
time and the vehicle pose (``docs/architecture.md``). The recording has all of
them, and each cycle's :class:`~damn.messages.ArbiterReport` says which:

- **the clock**: the report's ``stamp_ns`` is the ``now`` the cycle decided at;
  it is used for the votes' receipt too (the node takes in the votes a few
  microseconds before it decides; only the hot-swap rule "the owner's vote is
  stale" reads that time);
- **which votes had arrived**: every report lists each behavior with a kept
  vote (``behaviors``) and each process waiting to take a name over
  (``candidates``), with the vote's ``instance`` and its ``age_s``. The vote's
  own stamp is ``stamp_ns - round(age_s * 1e9)`` exactly (``age_s`` is an
  integer nanosecond difference divided by 1e9, and float64 keeps it to well
  under a nanosecond). Before a cycle, every recorded vote of that behavior and
  process stamped at or before that stamp and not fed yet is given to the vote
  store, in receive order, in one batch: the store applies the receiver's rules
  (newest first, older ones superseded, hot-swap hand-over) as it did live. A
  behavior that disappears from the reports was forgotten (its liveliness token
  went away, which a recording does not hold): the store forgets it then, as of
  the previous cycle;
- **the weights**: the recorded :class:`~damn.messages.WeightTable` whose
  ``version`` the report names (the mode manager republishes its tables every
  second). A table the recording does not hold (the recorder joined after it
  was sent) and the configured weights (``weights_version`` -1, without
  ``--deployment``) are rebuilt from the report's per-behavior ``weight`` and
  status, which gives every kept vote the same weight and status;
- **the pose**: the report's ``pose``, the vehicle pose the cycle decided for
  (the field was added for this; a recording made before it has none, and the
  newest ``state/vehicle`` received before the report stands in for it: close,
  not exact, in the cycles where a vote is near the ``pose`` rule's limits);
- **the configuration**: the reports name the core (``core``, ``module:Class``)
  and its configuration (``config``), and the core is rebuilt from them; a
  recording made before those fields falls back to ``--deployment FILE``'s
  table, else to the command space, strategy and speed mode the reports show
  (the rest taking the defaults).

A cycle is *complete* when, after deciding, the store holds exactly the votes
the report lists; only complete cycles are compared. A vote the recorder did
not get (the first cycles of a recording started after the arbiter, or a sample
lost under congestion) makes its cycles incomplete, and they are counted by
reason. Any core whose class is ``replayable`` (the joint core, the
:class:`~damn.arbiters.space.SpaceCore` over any space, a package's own) is
rebuilt from its reports and re-decided the same way; the field-of-regard and
path cores keep state across cycles that the reports do not carry in full and
are listed as not re-decided.
"""

from __future__ import annotations

import bisect
import json
import math
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import msgspec

from damn.arbiters import ArbiterConfig, DriveCore, SpeedCore, TurnCore, VoteStore
from damn.arbiters.core import ArbiterCore
from damn.clock import NS
from damn.deploy.spec import add_project_paths
from damn.messages import (
    ANY_CODEC,
    ArbiterReport,
    BehaviorEntry,
    Command,
    DriveCommand,
    Message,
    Pose2D,
    SpeedCommand,
    TurnCommand,
    VehicleState,
    WeightTable,
    WireError,
    encode,
    peek_type,
)
from damn.node import load_entry
from damn.operator.recording import samples, split_key, stamp_of

__all__ = [
    "STRATEGIES",
    "GroupResult",
    "OutputResult",
    "Rearbitration",
    "parse_sets",
    "rearbitrate",
]

STRATEGIES = ("fusion", "priority", "average")
"""The turn cores' strategies (``--strategy``)."""

Kind = Literal["turn", "speed"]
Configured = tuple[dict[str, float], float | None] | None
"""A deployment's configured ``weights`` and ``default_weight`` for an arbiter, if known."""
_STORE_KEYS = ("weights", "default_weight")  # --set keys applied to the store every cycle
_SPACE_KEYS = {"bins", "max_curvature", "max_speed", "min_speed"}


# --------------------------------------------------------------------------- --set


def parse_sets(items: list[str]) -> dict[str, dict[str, Any]]:
    """``["turn.weights.avoid=0.5", "turn.strategy=average"]`` -> per arbiter, nested values.

    The part before the first dot is the arbiter; the rest is a dotted path into
    its configuration; the value is JSON (``0.5``, ``true``, ``{"a": 1}``) or else
    a string. ValueError names the item that is not ``ARBITER.KEY[.KEY]=VALUE``.
    """
    out: dict[str, dict[str, Any]] = {}
    for item in items:
        path, sep, raw = item.partition("=")
        parts = path.split(".")
        if not sep or len(parts) < 2 or not all(parts):
            raise ValueError(
                f"--set {item!r} must be ARBITER.KEY=VALUE (e.g. turn.weights.avoid=0.5)"
            )
        try:
            value: Any = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        node = out.setdefault(parts[0], {})
        for p in parts[1:-1]:
            nxt = node.setdefault(p, {})
            if not isinstance(nxt, dict):
                raise ValueError(f"--set {item!r}: {p!r} is already set to a value")
            node = nxt
        node[parts[-1]] = value
    return out


# --------------------------------------------------------------------------- results


@dataclass
class OutputResult:
    """One command key (``cmd/<name>``): re-decided against recorded, over the complete cycles.

    ``identical`` counts the cycles whose re-decided command encodes to the
    recorded payload byte for byte (with the sending process's ``instance``,
    which the node adds), or where neither has a command; ``changed`` those
    whose command value differs; ``not_recorded`` the cycles whose report says
    a command was sent that the recording lacks.
    """

    key: str
    value: str
    compared: int = 0
    identical: int = 0
    changed: int = 0
    not_recorded: int = 0
    first_difference: str | None = None
    stamp_ns: list[int] = field(default_factory=list)
    seq: list[int] = field(default_factory=list)  # the cycles' seq (two may share a stamp)
    t_s: list[float] = field(default_factory=list)
    recorded: list[float | None] = field(default_factory=list)
    redecided: list[float | None] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        return {
            "key": self.key,
            "value": self.value,
            "compared": self.compared,
            "identical": self.identical,
            "changed": self.changed,
            "not_recorded": self.not_recorded,
            "first_difference": self.first_difference,
        }


@dataclass
class GroupResult:
    """One arbiter process's cores (a drive core: its turn and speed arbiters)."""

    name: str
    core: str
    arbiters: list[str]
    strategy: str
    recorded_strategy: str
    pose_source: str
    config_source: str
    cycles: int = 0
    complete: int = 0
    incomplete: Counter[str] = field(default_factory=Counter)
    reports_compared: int = 0
    reports_identical: int = 0
    outputs: dict[str, OutputResult] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "core": self.core,
            "arbiters": self.arbiters,
            "strategy": self.strategy,
            "recorded_strategy": self.recorded_strategy,
            "pose_source": self.pose_source,
            "config_source": self.config_source,
            "cycles": self.cycles,
            "complete": self.complete,
            "incomplete": dict(self.incomplete.most_common()),
            "reports_compared": self.reports_compared,
            "reports_identical": self.reports_identical,
            "outputs": {k: o.as_dict() for k, o in self.outputs.items()},
        }


@dataclass
class Rearbitration:
    """Everything :func:`rearbitrate` found: per arbiter process, and what it left out."""

    path: Path
    ns: str
    t0_ns: int
    overrides: dict[str, dict[str, Any]]
    groups: list[GroupResult] = field(default_factory=list)
    skipped: dict[str, str] = field(default_factory=dict)

    @property
    def outputs(self) -> dict[str, OutputResult]:
        return {k: o for g in self.groups for k, o in g.outputs.items()}

    @property
    def exact(self) -> bool:
        """Every compared command was re-decided bit for bit (and some were compared)."""
        outs = self.outputs.values()
        return bool(outs) and all(o.compared > 0 and o.identical == o.compared for o in outs)

    def as_dict(self) -> dict[str, Any]:
        return {
            "path": str(self.path),
            "ns": self.ns,
            "overrides": self.overrides,
            "exact": self.exact,
            "groups": [g.as_dict() for g in self.groups],
            "skipped": self.skipped,
        }

    def lines(self) -> list[str]:
        """A human summary, one line per arbiter process and command key."""
        out = []
        for g in self.groups:
            why = ", ".join(f"{n} {r}" for r, n in g.incomplete.most_common(3))
            out.append(
                f"{g.name} ({g.core} {'+'.join(g.arbiters)}, {g.strategy}"
                + (f", recorded {g.recorded_strategy}" if g.strategy != g.recorded_strategy else "")
                + f"): {g.cycles} cycles, {g.complete} re-decided"
                + (f", {g.cycles - g.complete} incomplete ({why})" if g.complete < g.cycles else "")
            )
            for o in g.outputs.values():
                out.append(
                    f"  {o.key:<14} {o.identical}/{o.compared} bit-identical, "
                    f"{o.changed} with another {o.value}"
                    + (f", {o.not_recorded} not in the recording" if o.not_recorded else "")
                    + (f"; first difference: {o.first_difference}" if o.first_difference else "")
                )
            out.append(f"  reports        {g.reports_identical}/{g.reports_compared} bit-identical")
        for name, why in self.skipped.items():
            out.append(f"{name}: not re-decided ({why})")
        return out


# --------------------------------------------------------------------------- the recording


class _PeekHeader(msgspec.Struct):
    source: str
    seq: int
    stamp_ns: int
    instance: str = ""


class _PeekVote(msgspec.Struct):
    header: _PeekHeader


_PEEK = msgspec.msgpack.Decoder(_PeekVote)


@dataclass(slots=True)
class _Vote:
    order: int  # receive order in the file
    key: str
    data: bytes
    stamp_ns: int
    seq: int
    msg: Any = None  # decoded when needed


@dataclass
class _Stream:
    """The recorded votes of one (behavior, process) for one arbiter, by (stamp, seq)."""

    votes: list[_Vote] = field(default_factory=list)
    fed: int = 0  # votes[:fed] went to the store already
    stamps: list[int] = field(default_factory=list)

    def sort(self) -> None:
        self.votes.sort(key=lambda v: (v.stamp_ns, v.seq, v.order))
        self.stamps = [v.stamp_ns for v in self.votes]

    def take_until(self, stamp_ns: int, entry: BehaviorEntry) -> list[_Vote]:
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
            same = next((i for i in range(lo, end) if _matches(self.votes[i], entry)), None)
            if same is not None:
                end = same + 1
        out = self.votes[self.fed : end] if end > self.fed else []
        self.fed = max(self.fed, end)
        return out

    def has(self, stamp_ns: int) -> bool:
        i = bisect.bisect_left(self.stamps, stamp_ns)
        return i < len(self.stamps) and self.stamps[i] == stamp_ns


@dataclass(slots=True)
class _Report:
    data: bytes
    msg: ArbiterReport
    state_pose: Pose2D | None  # the newest state/vehicle received before it


@dataclass
class _Recorded:
    reports: dict[str, list[_Report]] = field(default_factory=dict)
    votes: dict[str, dict[tuple[str, str], _Stream]] = field(default_factory=dict)
    vote_types: dict[str, Counter[str]] = field(default_factory=dict)
    tables: dict[str, dict[int, WeightTable]] = field(default_factory=dict)
    commands: dict[str, dict[int, list[tuple[bytes, Message]]]] = field(default_factory=dict)
    t0_ns: int | None = None


def _load(path: Path, vehicle: str) -> dict[str, _Recorded]:
    """Per namespace, what the recording holds for re-deciding (one pass, receive order)."""
    recs: dict[str, _Recorded] = {}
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
        rec = recs.setdefault(ns, _Recorded())
        parts = rest.split("/")
        if parts[0] == "votes" and len(parts) == 3:
            try:
                h = _PEEK.decode(s.data).header
            except (msgspec.DecodeError, msgspec.ValidationError):
                continue  # the store would refuse it: it can never be kept
            arbiter = parts[1]
            rec.vote_types.setdefault(arbiter, Counter())[peek_type(s.data) or "?"] += 1
            rec.votes.setdefault(arbiter, {}).setdefault(
                (parts[2], h.instance), _Stream()
            ).votes.append(_Vote(order, rest, s.data, h.stamp_ns, h.seq))
            continue
        try:
            msg = ANY_CODEC.decode(s.data)
        except WireError:
            continue
        stamp = stamp_of(msg)
        if parts[0] == "report" and isinstance(msg, ArbiterReport) and len(parts) == 2:
            state_pose = pose_of(last_state.get(ns)) if msg.pose is None else None
            rec.reports.setdefault(msg.arbiter, []).append(_Report(s.data, msg, state_pose))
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


def _pick(path: Path, recs: dict[str, _Recorded], ns: str | None, prefer: str | None) -> str:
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


# --------------------------------------------------------------------------- the cores


@dataclass
class _Group:
    name: str
    core: ArbiterCore
    parts: list[tuple[str, ArbiterCore]]
    drive_key: str | None
    configured: dict[str, Configured]
    config_source: str


def _kind_of(name: str, rec: _Recorded) -> tuple[Kind | None, str]:
    """``(turn or speed, "")``, or ``(None, why the arbiter cannot be re-decided)``."""
    types = rec.vote_types.get(name)
    if types:
        t = types.most_common(1)[0][0]
        if t == "TurnVotes":
            kind: Kind = "turn"
        elif t == "SpeedVotes":
            kind = "speed"
        else:
            return None, f"its votes are {t}: only turn, speed and drive cores are re-decided"
    else:
        rep = next((r.msg for r in rec.reports[name] if r.msg.space is not None), None)
        if rep is None or rep.space is None or rep.space.kind not in ("curvature", "speed"):
            return None, "no votes recorded and no 1-D space in its reports"
        kind = "turn" if rep.space.kind == "curvature" else "speed"
    for r in rec.reports[name]:
        extra = set(r.msg.decision) - {"curvature" if kind == "turn" else "speed"}
        if extra or r.msg.axes:
            return None, f"its reports decide {sorted(r.msg.decision)}: not a {kind} core"
    return kind, ""


def _inferred(kind: Kind, reports: list[_Report]) -> dict[str, Any]:
    """What the reports say of a turn or speed core's configuration."""
    rep = next((r.msg for r in reports if r.msg.space is not None), None)
    if rep is None or rep.space is None:
        raise ValueError("its reports carry no command space")
    sp = rep.space
    cfg: dict[str, Any] = {"strategy": rep.strategy, "bins": sp.n}
    if kind == "turn":
        if sp.lo != -sp.hi:
            raise ValueError(f"its curvature space [{sp.lo}, {sp.hi}] is not symmetric")
        cfg["max_curvature"] = sp.hi
        with_votes = [r.msg.seq for r in reports if any(b.votes for b in r.msg.behaviors)]
        without = any(
            r.msg.behaviors and not any(b.votes for b in r.msg.behaviors) for r in reports
        )
        if without and with_votes:
            cfg["report_votes_every"] = math.gcd(*with_votes)
    else:
        cfg["max_speed"] = sp.hi
        cfg["min_speed"] = sp.lo
        cfg["speed_mode"] = "bins" if any(r.msg.weighted for r in reports) else "min_of_max"
    return cfg


def _deployment_tables(path: Path) -> dict[str, tuple[str, dict[str, Any]]]:
    """Arbiter name -> (kind, its core table) of every arbiter process of a deployment;
    a drive process also maps its own name to ``("drive", {turn_name, speed_name})``."""
    from damn.deploy import validate

    dep = validate(path)
    out: dict[str, tuple[str, dict[str, Any]]] = {}
    for p in dep.process:
        if not p.entry.endswith(":ArbiterNode") or "core" in p.params:
            continue
        kind = p.params.get("kind", "turn")
        if kind == "drive":
            t, s = p.params.get("turn_name", "turn"), p.params.get("speed_name", "speed")
            out[t] = ("turn", dict(p.params.get("turn") or {}))
            out[s] = ("speed", dict(p.params.get("speed") or {}))
            out[p.name] = ("drive", {"turn_name": t, "speed_name": s})
        else:
            out[p.name] = (kind, dict(p.params.get(kind) or {}))
    return out


def _stamps(rec: _Recorded, name: str) -> set[int]:
    return {r.msg.stamp_ns for r in rec.reports.get(name, [])}


def _overlap(a: set[int], b: set[int]) -> float:
    return len(a & b) / max(1, max(len(a), len(b)))


def _groups(
    rec: _Recorded,
    overrides: dict[str, dict[str, Any]],
    strategy: str | None,
    deployment: Path | None,
    skipped: dict[str, str],
) -> list[_Group]:
    kinds: dict[str, Kind] = {}
    generic: list[_Group] = []
    for name in sorted(rec.reports):
        entry = next((r.msg.core for r in rec.reports[name] if r.msg.core), "")
        if entry and entry not in _STEER_PARTS:
            made, why = _generic(name, entry, rec.reports[name], overrides.get(name, {}))
            if made is None:
                skipped[name] = why
            else:
                generic.append(made)
            continue
        k, why = _kind_of(name, rec)
        if k is None:
            skipped[name] = why
        else:
            kinds[name] = k
    unknown = sorted(set(overrides) - set(kinds) - {g.name for g in generic})
    if unknown:
        known = ", ".join(sorted(kinds)) or "none"
        raise ValueError(
            f"--set {unknown[0]}.…: no such arbiter in the recording (re-decided: {known})"
        )
    tables = _deployment_tables(deployment) if deployment is not None else {}

    def config(name: str, kind: Kind) -> tuple[ArbiterConfig, Configured]:
        recorded = next((r.msg.config for r in rec.reports[name] if r.msg.config), None)
        inferred = {} if recorded is not None else _inferred(kind, rec.reports[name])
        configured: Configured = None
        if recorded is not None:  # the core's own configuration, as its reports name it
            cfg = dict(recorded)
            configured = (dict(cfg.get("weights", {})), cfg.get("default_weight"))
        elif name in tables and tables[name][0] == kind:  # the deployment's, as recorded
            cfg = {**tables[name][1], "strategy": inferred["strategy"]}
            configured = (dict(cfg.get("weights", {})), cfg.get("default_weight"))
        else:
            cfg = dict(inferred)
        if "report_votes_every" in inferred:
            cfg.setdefault("report_votes_every", inferred["report_votes_every"])
        if kind == "turn" and strategy is not None:
            cfg["strategy"] = strategy
        mine = {k: v for k, v in overrides.get(name, {}).items() if k not in _STORE_KEYS}
        cfg.update(mine)
        try:
            made = ArbiterConfig(**cfg)
        except ValueError as e:  # pydantic: name the field
            raise ValueError(f"arbiter {name!r}{_detail(e)}") from None
        space = next(r.msg.space for r in rec.reports[name] if r.msg.space is not None)
        mine_space = (TurnCore if kind == "turn" else SpeedCore)(name, made).spec
        if mine_space != space and not set(mine) & _SPACE_KEYS:
            raise ValueError(
                f"arbiter {name!r}: the configuration's command space {mine_space} is not the "
                f"recorded one {space}"
            )
        return made, configured

    def source(*names: str) -> str:
        if all(any(r.msg.config for r in rec.reports[n]) for n in names):
            return "the reports (core and config)"
        if deployment is not None and all(n in tables for n in names):
            return f"--deployment {deployment}"
        return "the reports (defaults elsewhere)"

    groups: list[_Group] = []
    turns = [n for n, k in kinds.items() if k == "turn"]
    speeds = [n for n, k in kinds.items() if k == "speed"]
    drives: dict[str, tuple[str, set[int]]] = {}  # cmd key -> (source, stamps)
    for key, by_stamp in rec.commands.items():
        firsts = [m for msgs in by_stamp.values() for _, m in msgs[:1]]
        if firsts and isinstance(firsts[0], DriveCommand):
            drives[key] = (firsts[0].source, set(by_stamp))
    used: set[str] = set()
    for t in turns:
        st = _stamps(rec, t)
        pair = max(speeds, key=lambda s: _overlap(st, _stamps(rec, s)), default=None)
        if pair is None or pair in used or _overlap(st, _stamps(rec, pair)) < 0.9:
            continue
        drive = max(drives.items(), key=lambda kv: len(kv[1][1] & st), default=None)
        if drive is None or len(drive[1][1] & st) < 0.9 * len(drive[1][1]):
            continue
        key, (src, _) = drive
        tcfg, tconf = config(t, "turn")
        scfg, sconf = config(pair, "speed")
        core = DriveCore(src, tcfg, scfg, turn_name=t, speed_name=pair, output=key.split("/", 1)[1])
        groups.append(
            _Group(
                src,
                core,
                [(t, core.turn), (pair, core.speed)],
                key,
                {t: tconf, pair: sconf},
                source(t, pair),
            )
        )
        used.update((t, pair))
        del drives[key]
    for name, kind in kinds.items():
        if name in used:
            continue
        cfg, conf = config(name, kind)
        single: TurnCore | SpeedCore = (
            TurnCore(name, cfg) if kind == "turn" else SpeedCore(name, cfg)
        )
        groups.append(_Group(name, single, [(name, single)], None, {name: conf}, source(name)))
    return groups + generic


_STEER_PARTS = {f"{TurnCore.__module__}:TurnCore", f"{SpeedCore.__module__}:SpeedCore"}
"""The cores re-decided by kind (alone, or as a drive core's turn and speed)."""


def _generic(
    name: str, entry: str, reports: list[_Report], override: dict[str, Any]
) -> tuple[_Group | None, str]:
    """Any other core, rebuilt from what its reports name (``core``, ``config``) -- or
    None and why it cannot be re-decided here."""
    try:
        cls = load_entry(entry)
    except (ValueError, ImportError, AttributeError) as e:
        return None, f"its core {entry} cannot be loaded here ({e})"
    if not (isinstance(cls, type) and issubclass(cls, ArbiterCore)):
        return None, f"its core {entry} is not an ArbiterCore"
    if not cls.replayable:
        return None, f"its core {entry} keeps state across cycles that the reports do not hold"
    rep = next(r.msg for r in reports if r.msg.core == entry)
    cfg = {**rep.config, **{k: v for k, v in override.items() if k not in _STORE_KEYS}}
    try:
        core = cls(name, cfg)
    except ValueError as e:  # pydantic: name the field
        raise ValueError(f"arbiter {name!r}{_detail(e)}") from None
    configured = (dict(rep.config.get("weights", {})), rep.config.get("default_weight"))
    source = "the reports (core and config)"
    return _Group(name, core, [(name, core)], None, {name: configured}, source), ""


def _detail(e: ValueError) -> str:
    errors = getattr(e, "errors", None)
    if not callable(errors):
        return ""
    return "".join(
        f": {'.'.join(str(x) for x in err['loc'])}: {err['msg']}" for err in errors()[:1]
    )


# --------------------------------------------------------------------------- re-deciding


def _use_weights(
    store: VoteStore[Any],
    rep: ArbiterReport,
    tables: dict[int, WeightTable],
    configured: Configured,
    override: dict[str, Any],
) -> None:
    """Give ``store`` the weights the reported cycle used, then ``override``'s."""
    table = tables.get(rep.weights_version)
    if table is not None:
        weights, default = dict(table.weights), table.default_weight
    elif rep.weights_version == -1 and configured is not None:
        weights, default_cfg = dict(configured[0]), configured[1]
        default = default_cfg if default_cfg is not None else (0.0 if weights else 1.0)
    else:  # rebuilt from the report: each kept vote's weight; the others count as unlisted
        weights = {
            e.name: e.weight for e in (*rep.behaviors, *rep.candidates) if e.status != "unknown"
        }
        default = 0.0
    for name, w in (override.get("weights") or {}).items():
        weights[name] = float(w)
    if "default_weight" in override:
        default = float(override["default_weight"])
    store.weights, store.default_weight = weights, default
    store.mode, store.weights_version = rep.mode, rep.weights_version


def _vote_stamp(rep: ArbiterReport, age_s: float) -> int:
    return rep.stamp_ns - round(age_s * NS)


def _matches(vote: _Vote, entry: BehaviorEntry) -> bool:
    """Whether ``vote`` has the content ``entry`` reports (votes when reported, max_speed)."""
    if vote.msg is None:
        try:
            vote.msg = ANY_CODEC.decode(vote.data)
        except WireError:
            return False  # the store refuses it: never the kept vote
    return _same_content(vote.msg, entry)


def _same_content(msg: Any, entry: BehaviorEntry) -> bool:
    votes = getattr(msg, "votes", b"")
    if entry.votes and votes != entry.votes:
        return False
    return getattr(msg, "max_speed", None) == entry.max_speed


def _holds_reported(store: VoteStore[Any], rep: ArbiterReport) -> bool:
    """Whether the store keeps exactly the votes the report lists (after deciding):
    the same behaviors and processes, stamps and content."""
    if set(store.kept) != {e.name for e in rep.behaviors}:
        return False
    for e in rep.behaviors:
        msg = store.kept[e.name].msg
        h = msg.header
        if h.stamp_ns != _vote_stamp(rep, e.age_s) or h.instance != e.instance:
            return False
        if not _same_content(msg, e):
            return False
    waiting = {(n, i): k for n, c in store.candidates.items() for i, k in c.items()}
    if set(waiting) != {(e.name, e.instance) for e in rep.candidates}:
        return False
    return all(
        waiting[(e.name, e.instance)].msg.header.stamp_ns == _vote_stamp(rep, e.age_s)
        for e in rep.candidates
    )


def _missing_vote(rec: _Recorded, arbiter: str, rep: ArbiterReport) -> str:
    for e in (*rep.behaviors, *rep.candidates):
        stream = rec.votes.get(arbiter, {}).get((e.name, e.instance))
        if stream is None or not stream.has(_vote_stamp(rep, e.age_s)):
            return f"a vote of {e.name} not recorded"
    return "the store holds other votes than reported"


def _value(msg: Message | None) -> float | None:
    """The command's value (its first, for a command of several)."""
    if isinstance(msg, (TurnCommand, DriveCommand)):
        return msg.curvature
    if isinstance(msg, SpeedCommand):
        return msg.speed
    if isinstance(msg, Command):
        return next(iter(msg.values.values()))
    return None


def _axis_of(core: ArbiterCore) -> str:
    """What :func:`_value` reads of ``core``'s commands: its axis (a turn or speed core),
    else its first axis' kind (any space) or the command type's name."""
    axis = getattr(core, "axis", None)
    if isinstance(axis, str):
        return axis
    axes = getattr(core, "axes", None)
    if axes:
        return str(axes[0].kind)
    return core.command_type.__name__


def _recorded_command(
    rec: _Recorded, key: str, stamp: int, seq: int
) -> tuple[bytes, Message] | None:
    """The recorded command of the cycle (stamp, seq): a drive core's DriveCommand counts
    its cycles with its turn and speed cores, so the seq is the same."""
    for data, msg in rec.commands.get(key, {}).get(stamp, []):
        if getattr(msg, "seq", None) == seq:
            return data, msg
    return None


def _compare(
    out: OutputResult,
    cycle: tuple[int, int],
    t_s: float,
    new: Message | None,
    recorded: tuple[bytes, Message] | None,
    expected: bool,
) -> None:
    if recorded is None and expected:
        out.not_recorded += 1
        return
    old = recorded[1] if recorded is not None else None
    out.compared += 1
    if new is not None and recorded is not None:
        same = (
            encode(msgspec.structs.replace(new, instance=getattr(old, "instance", "")))
            == recorded[0]
        )
    else:
        same = new is None and recorded is None
    a, b = _value(old), _value(new)
    if same:
        out.identical += 1
    elif out.first_difference is None:
        out.first_difference = f"t={t_s:.3f}s: recorded {a}, re-decided {b}"
    if a != b:
        out.changed += 1
    out.stamp_ns.append(cycle[0])
    out.seq.append(cycle[1])
    out.t_s.append(t_s)
    out.recorded.append(a)
    out.redecided.append(b)


def _run(g: _Group, rec: _Recorded, overrides: dict[str, dict[str, Any]], t0: int) -> GroupResult:
    names = [n for n, _ in g.parts]
    first = rec.reports[names[0]]
    with_pose = any(r.msg.pose is not None for n in names for r in rec.reports[n])
    with_state = any(r.state_pose is not None for r in first)
    pose_source = (
        "report" if with_pose else ("state/vehicle (approximate)" if with_state else "none")
    )
    res = GroupResult(
        name=g.name,
        core=type(g.core).__name__,
        arbiters=names,
        strategy=str(getattr(g.parts[0][1].config, "strategy", "fusion")),
        recorded_strategy=first[0].msg.strategy if first else "",
        pose_source=pose_source,
        config_source=g.config_source,
    )
    for name, part in g.parts:
        res.outputs[f"cmd/{name}"] = OutputResult(f"cmd/{name}", _axis_of(part))
    if g.drive_key is not None:
        res.outputs[g.drive_key] = OutputResult(g.drive_key, "curvature")
    # A cycle is (stamp, seq): on simulated time two cycles may share a stamp; the cores of
    # one process count their cycles together, so a drive core's reports share both.
    cycles: dict[tuple[int, int], dict[str, _Report]] = {}
    for name in names:
        for r in rec.reports[name]:
            cycles.setdefault((r.msg.stamp_ns, r.msg.seq), {}).setdefault(name, r)
    prev: int | None = None
    for cycle in sorted(cycles):
        stamp = cycle[0]
        reps = cycles[cycle]
        res.cycles += 1
        lost = [n for n in names if n not in reps]
        if lost:
            res.incomplete[f"report/{lost[0]} not recorded"] += 1
            prev = stamp
            continue
        head = reps[names[0]]
        pose = head.msg.pose if with_pose else head.state_pose
        for name, part in g.parts:
            rep = reps[name].msg
            store = part.store
            _use_weights(
                store,
                rep,
                rec.tables.get(name, {}),
                g.configured.get(name),
                overrides.get(name, {}),
            )
            listed = {e.name for e in (*rep.behaviors, *rep.candidates)}
            for gone in [n for n in store.kept if n not in listed]:
                store.forget(gone, prev if prev is not None else stamp - 1)  # its token went away
            batch: list[_Vote] = []
            streams = rec.votes.get(name, {})
            for e in (*rep.behaviors, *rep.candidates):
                stream = streams.get((e.name, e.instance))
                if stream is not None:
                    batch.extend(stream.take_until(_vote_stamp(rep, e.age_s), e))
            batch.sort(key=lambda v: v.order)
            store.ingest(((v.key, v.data) for v in batch), stamp)
            part.seq = rep.seq - 1
        drive_rec = None
        if g.drive_key is not None and isinstance(g.core, DriveCore):
            drive_rec = _recorded_command(rec, g.drive_key, stamp, head.msg.seq)
            g.core.seq = (
                getattr(drive_rec[1], "seq", head.msg.seq) if drive_rec else head.msg.seq
            ) - 1
        decision = g.core.decide(stamp, pose)
        bad = [n for n, part in g.parts if not _holds_reported(part.store, reps[n].msg)]
        prev = stamp
        if bad:
            res.incomplete[_missing_vote(rec, bad[0], reps[bad[0]].msg)] += 1
            continue
        res.complete += 1
        t_s = (stamp - t0) / NS
        for name, _part in g.parts:
            rep = reps[name].msg
            _compare(
                res.outputs[f"cmd/{name}"],
                cycle,
                t_s,
                decision.commands.get(name),
                _recorded_command(rec, f"cmd/{name}", stamp, rep.seq),
                rep.status == "ok",
            )
            new_rep = next((r for r in decision.reports if r.arbiter == name), None)
            if new_rep is not None:
                res.reports_compared += 1
                new_rep = msgspec.structs.replace(new_rep, pose=rep.pose)
                res.reports_identical += encode(new_rep) == reps[name].data
        if g.drive_key is not None and isinstance(g.core, DriveCore):
            _compare(
                res.outputs[g.drive_key],
                cycle,
                t_s,
                decision.commands.get(g.core.output),
                drive_rec,
                head.msg.status == "ok",
            )
    return res


def rearbitrate(
    path: Path,
    *,
    overrides: dict[str, dict[str, Any]] | None = None,
    strategy: str | None = None,
    deployment: Path | None = None,
    ns: str | None = None,
    prefer_ns: str | None = None,
    vehicle: str = "vehicle",
) -> Rearbitration:
    """Re-decide every turn, speed and drive arbiter of the recording ``path``.

    ``overrides`` are :func:`parse_sets`'s (per arbiter: ``weights`` and
    ``default_weight`` replace the recorded tables' values every cycle; any
    other key changes the core's configuration); ``strategy`` sets the turn
    cores' strategy. ``ns`` picks a namespace of the recording (``prefer_ns``: when it holds
    several). Raises ValueError (naming the problem) for a file without
    reports, an unknown arbiter in ``overrides`` or a configuration the cores
    refuse.
    """
    overrides = overrides or {}
    if strategy is not None and strategy not in STRATEGIES:
        raise ValueError(f"--strategy must be one of {', '.join(STRATEGIES)}, got {strategy!r}")
    if deployment is not None:  # its project's modules (a package's cores) importable here
        add_project_paths(Path(deployment))
    recs = _load(Path(path), vehicle)
    namespace = _pick(Path(path), recs, ns, prefer_ns)
    rec = recs[namespace]
    result = Rearbitration(Path(path), namespace, rec.t0_ns or 0, overrides)
    groups = _groups(rec, overrides, strategy, deployment, result.skipped)
    result.groups = [_run(g, rec, overrides, result.t0_ns) for g in groups]
    return result
