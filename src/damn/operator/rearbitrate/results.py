"""What a re-decision found: per command key, per arbiter process, in all (layer 6).

Part of :mod:`damn.operator.rearbitrate`; ``--set`` parsing and the strategies too.
"""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

STRATEGIES = ("fusion", "priority", "average")
"""The turn cores' strategies (``--strategy``)."""

Kind = Literal["turn", "speed"]
Configured = tuple[dict[str, float], float | None] | None
"""A deployment's configured ``weights`` and ``default_weight`` for an arbiter, if known."""
STORE_KEYS = ("weights", "default_weight")  # --set keys applied to the store every cycle
SPACE_KEYS = {"bins", "max_curvature", "max_speed", "min_speed"}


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
