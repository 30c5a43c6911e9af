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

from pathlib import Path
from typing import Any

import msgspec

from damn.arbiters import DriveCore, VoteStore
from damn.arbiters.core import ArbiterCore
from damn.clock import NS
from damn.deploy.spec import add_project_paths
from damn.messages import (
    ArbiterReport,
    Command,
    DriveCommand,
    Message,
    SpeedCommand,
    TurnCommand,
    WeightTable,
    encode,
)
from damn.operator.rearbitrate.cores import CoreGroup, core_groups
from damn.operator.rearbitrate.recorded import (
    Recorded,
    RecordedReport,
    RecordedVote,
    load_recording,
    pick_namespace,
    same_content,
    vote_stamp,
)
from damn.operator.rearbitrate.results import (
    STRATEGIES,
    Configured,
    GroupResult,
    OutputResult,
    Rearbitration,
    parse_sets,
)

__all__ = [
    "STRATEGIES",
    "GroupResult",
    "OutputResult",
    "Rearbitration",
    "parse_sets",
    "rearbitrate",
]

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


def _holds_reported(store: VoteStore[Any], rep: ArbiterReport) -> bool:
    """Whether the store keeps exactly the votes the report lists (after deciding):
    the same behaviors and processes, stamps and content."""
    if set(store.kept) != {e.name for e in rep.behaviors}:
        return False
    for e in rep.behaviors:
        msg = store.kept[e.name].msg
        h = msg.header
        if h.stamp_ns != vote_stamp(rep, e.age_s) or h.instance != e.instance:
            return False
        if not same_content(msg, e):
            return False
    waiting = {(n, i): k for n, c in store.candidates.items() for i, k in c.items()}
    if set(waiting) != {(e.name, e.instance) for e in rep.candidates}:
        return False
    return all(
        waiting[(e.name, e.instance)].msg.header.stamp_ns == vote_stamp(rep, e.age_s)
        for e in rep.candidates
    )


def _missing_vote(rec: Recorded, arbiter: str, rep: ArbiterReport) -> str:
    for e in (*rep.behaviors, *rep.candidates):
        stream = rec.votes.get(arbiter, {}).get((e.name, e.instance))
        if stream is None or not stream.has(vote_stamp(rep, e.age_s)):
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
    rec: Recorded, key: str, stamp: int, seq: int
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


def _run(g: CoreGroup, rec: Recorded, overrides: dict[str, dict[str, Any]], t0: int) -> GroupResult:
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
    cycles: dict[tuple[int, int], dict[str, RecordedReport]] = {}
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
            batch: list[RecordedVote] = []
            streams = rec.votes.get(name, {})
            for e in (*rep.behaviors, *rep.candidates):
                stream = streams.get((e.name, e.instance))
                if stream is not None:
                    batch.extend(stream.take_until(vote_stamp(rep, e.age_s), e))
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
    recs = load_recording(Path(path), vehicle)
    namespace = pick_namespace(Path(path), recs, ns, prefer_ns)
    rec = recs[namespace]
    result = Rearbitration(Path(path), namespace, rec.t0_ns or 0, overrides)
    groups = core_groups(rec, overrides, strategy, deployment, result.skipped)
    result.groups = [_run(g, rec, overrides, result.t0_ns) for g in groups]
    return result
