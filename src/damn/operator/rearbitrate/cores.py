"""The cores a recording is re-decided with: rebuilt from what the reports name, or
by kind for older recordings, paired into drive cores (layer 6).

Part of :mod:`damn.operator.rearbitrate`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from damn.arbiters import ArbiterConfig, DriveCore, SpeedCore, TurnCore
from damn.arbiters.core import ArbiterCore
from damn.messages import DriveCommand, SpeedVotes, TurnVotes
from damn.node import load_entry
from damn.operator.rearbitrate.recorded import Recorded, RecordedReport
from damn.operator.rearbitrate.results import SPACE_KEYS, STORE_KEYS, Configured, Kind

# --------------------------------------------------------------------------- the cores


@dataclass
class CoreGroup:
    name: str
    core: ArbiterCore
    parts: list[tuple[str, ArbiterCore]]
    drive_key: str | None
    configured: dict[str, Configured]
    config_source: str


BY_VOTE_TYPE: dict[str, Kind] = {TurnVotes.__name__: "turn", SpeedVotes.__name__: "speed"}
"""For a recording older than the reports' ``core`` field: the core by its votes' type."""


def kind_of(name: str, rec: Recorded) -> tuple[Kind | None, str]:
    """``(turn or speed, "")``, or ``(None, why the arbiter cannot be re-decided)``: for a
    recording whose reports do not name their core (made before the field)."""
    types = rec.vote_types.get(name)
    if types:
        t = types.most_common(1)[0][0]
        found = BY_VOTE_TYPE.get(t)
        if found is None:
            return None, f"its votes are {t} and its reports name no core"
        kind: Kind = found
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


def inferred_config(kind: Kind, reports: list[RecordedReport]) -> dict[str, Any]:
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


def deployment_tables(path: Path) -> dict[str, tuple[str, dict[str, Any]]]:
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


def report_stamps(rec: Recorded, name: str) -> set[int]:
    return {r.msg.stamp_ns for r in rec.reports.get(name, [])}


def overlap(a: set[int], b: set[int]) -> float:
    return len(a & b) / max(1, max(len(a), len(b)))


def core_groups(
    rec: Recorded,
    overrides: dict[str, dict[str, Any]],
    strategy: str | None,
    deployment: Path | None,
    skipped: dict[str, str],
) -> list[CoreGroup]:
    kinds: dict[str, Kind] = {}
    generic: list[CoreGroup] = []
    for name in sorted(rec.reports):
        entry = next((r.msg.core for r in rec.reports[name] if r.msg.core), "")
        if entry and entry not in STEER_PARTS:
            made, why = generic_group(name, entry, rec.reports[name], overrides.get(name, {}))
            if made is None:
                skipped[name] = why
            else:
                generic.append(made)
            continue
        k, why = kind_of(name, rec)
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
    tables = deployment_tables(deployment) if deployment is not None else {}

    def config(name: str, kind: Kind) -> tuple[ArbiterConfig, Configured]:
        recorded = next((r.msg.config for r in rec.reports[name] if r.msg.config), None)
        inferred = {} if recorded is not None else inferred_config(kind, rec.reports[name])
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
        mine = {k: v for k, v in overrides.get(name, {}).items() if k not in STORE_KEYS}
        cfg.update(mine)
        try:
            made = ArbiterConfig(**cfg)
        except ValueError as e:  # pydantic: name the field
            raise ValueError(f"arbiter {name!r}{field_detail(e)}") from None
        space = next(r.msg.space for r in rec.reports[name] if r.msg.space is not None)
        mine_space = (TurnCore if kind == "turn" else SpeedCore)(name, made).spec
        if mine_space != space and not set(mine) & SPACE_KEYS:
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

    groups: list[CoreGroup] = []
    turns = [n for n, k in kinds.items() if k == "turn"]
    speeds = [n for n, k in kinds.items() if k == "speed"]
    drives: dict[str, tuple[str, set[int]]] = {}  # cmd key -> (source, stamps)
    for key, by_stamp in rec.commands.items():
        firsts = [m for msgs in by_stamp.values() for _, m in msgs[:1]]
        if firsts and isinstance(firsts[0], DriveCommand):
            drives[key] = (firsts[0].source, set(by_stamp))
    used: set[str] = set()
    for t in turns:
        st = report_stamps(rec, t)
        pair = max(speeds, key=lambda s: overlap(st, report_stamps(rec, s)), default=None)
        if pair is None or pair in used or overlap(st, report_stamps(rec, pair)) < 0.9:
            continue
        drive = max(drives.items(), key=lambda kv: len(kv[1][1] & st), default=None)
        if drive is None or len(drive[1][1] & st) < 0.9 * len(drive[1][1]):
            continue
        key, (src, _) = drive
        tcfg, tconf = config(t, "turn")
        scfg, sconf = config(pair, "speed")
        core = DriveCore(src, tcfg, scfg, turn_name=t, speed_name=pair, output=key.split("/", 1)[1])
        groups.append(
            CoreGroup(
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
        groups.append(CoreGroup(name, single, [(name, single)], None, {name: conf}, source(name)))
    return groups + generic


STEER_PARTS = {f"{TurnCore.__module__}:TurnCore", f"{SpeedCore.__module__}:SpeedCore"}
"""The cores re-decided by kind (alone, or as a drive core's turn and speed)."""


def generic_group(
    name: str, entry: str, reports: list[RecordedReport], override: dict[str, Any]
) -> tuple[CoreGroup | None, str]:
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
    cfg = {**rep.config, **{k: v for k, v in override.items() if k not in STORE_KEYS}}
    try:
        core = cls(name, cfg)
    except ValueError as e:  # pydantic: name the field
        raise ValueError(f"arbiter {name!r}{field_detail(e)}") from None
    configured = (dict(rep.config.get("weights", {})), rep.config.get("default_weight"))
    source = "the reports (core and config)"
    return CoreGroup(name, core, [(name, core)], None, {name: configured}, source), ""


def field_detail(e: ValueError) -> str:
    errors = getattr(e, "errors", None)
    if not callable(errors):
        return ""
    return "".join(
        f": {'.'.join(str(x) for x in err['loc'])}: {err['msg']}" for err in errors()[:1]
    )
