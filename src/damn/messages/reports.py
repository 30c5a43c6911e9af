"""Introspection: each arbiter cycle's report and a process's status.
Layer 2; see :mod:`damn.messages`.
"""

from __future__ import annotations

from typing import Any, Literal

import msgspec

from damn.messages.parts import Pose2D, SpaceSpec
from damn.wire import (
    Message,
)

# --------------------------------------------------------------------------- introspection


BehaviorStatus = Literal["unknown", "zero_weight", "future", "stale", "pose", "space", "valid"]
"""A behavior's status in a report (``BehaviorEntry.status``), the vote store's
classification of its kept vote each cycle (``docs/protocol.md``, validity rules)."""


class BehaviorEntry(msgspec.Struct, frozen=True, kw_only=True):
    """One behavior's line in an arbiter report."""

    name: str
    status: str
    weight: float
    age_s: float
    votes: bytes = b""
    max_speed: float | None = None
    instance: str = ""  # the header.instance of the counted vote
    contribution: float | None = None  # its weighted share of the chosen option's fused score
    veto: bytes = b""  # the options its vote forbids (bits, as in TurnVotes.veto)


class ArbiterReport(Message, frozen=True, kw_only=True):
    """Published every arbiter cycle: what came in, what was counted, what won.

    ``status`` is ``"ok"`` when a command was sent and ``"no_valid_votes"``
    when none was. Curves are float32 bytes over ``space`` (over ``axes``,
    row-major, for an n-D space); ``chosen_bin`` is -1 and ``command`` is None
    when no command was sent, and for an n-D space, where ``chosen_index`` and
    ``decision`` carry the choice. ``latency_s`` maps
    each counted behavior to the time from its vote's stamp to the command.
    ``core`` and ``config`` name the core that decided and its configuration, so
    ``damn replay --rearbitrate`` rebuilds any core a recording holds, exactly.
    """

    arbiter: str
    seq: int
    stamp_ns: int
    strategy: str
    status: str
    mode: str = ""
    weights_version: int = -1
    space: SpaceSpec | None = None
    behaviors: list[BehaviorEntry] = []
    weighted: bytes = b""
    smoothed: bytes = b""
    chosen_bin: int = -1
    command: float | None = None
    latency_s: dict[str, float] = {}
    # Any space (added in v1 with defaults; the 1-D fields above stay for 1-D cores):
    axes: list[SpaceSpec] = []  # the axes of an n-D command space (empty: ``space``)
    chosen_index: list[int] = []  # index of the winning option along each axis
    decision: dict[str, float] = {}  # the command sent, by value name (e.g. curvature, speed)
    candidates: list[BehaviorEntry] = []  # processes waiting to take a name over (hot swap)
    pose: Pose2D | None = None  # the vehicle pose this cycle decided for (None: none yet)
    core: str = ""  # the core that decided, "module:Class" ("": a sender before this field)
    config: dict[str, Any] = {}  # its configuration (JSON-like), so a replay rebuilds it
    vetoed: bytes = b""  # the options the counted vetoes forbade this cycle (bits over `space`)


class NodeStatus(Message, frozen=True, kw_only=True):
    """A process describing itself (answered on its status queryable)."""

    name: str
    role: str
    host: str
    pid: int
    started_ns: int
    stats: dict[str, int] = {}
    info: dict[str, str] = {}
