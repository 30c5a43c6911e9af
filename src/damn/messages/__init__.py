"""Wire types: every message that crosses the bus, as msgspec Structs (layer 2).

One module a concept -- :mod:`~damn.messages.parts` (pose, vote header, space axis),
:mod:`~damn.messages.votes`, :mod:`~damn.messages.commands`,
:mod:`~damn.messages.state`, :mod:`~damn.messages.reports` -- all re-exported here,
with the machinery of :mod:`damn.wire` (the :class:`Message` base and its registry of
tags, :class:`Codec`, the float32 array helpers, :class:`WireError`). The rules (tags,
schema version, field evolution, SI units, float32 arrays) are in :mod:`damn.wire`'s
docstring and in ``docs/protocol.md``.

Votes and commands over any command space are :class:`Votes` and :class:`Command`:
the space is a parameter (a list of axes, each a :class:`SpaceSpec` whose ``kind`` is
a name from :mod:`damn.kinds`), not a class. :class:`TurnVotes`, :class:`SpeedVotes`,
:class:`GridVotes` and their commands are the built-in spaces' own types, kept as they
are on the wire (``docs/protocol.md`` gives how each maps onto ``Votes``/``Command``).
A package adds a message type by subclassing :class:`Message`; nothing here is edited.
"""

from __future__ import annotations

from typing import Union

from damn.messages.commands import (
    Command,
    DriveCommand,
    EStop,
    Handover,
    PanTiltCommand,
    SpeedCommand,
    TeleopCommand,
    TurnCommand,
)
from damn.messages.parts import (
    Pose2D,
    SpaceSpec,
    VoteHeader,
    axes_of,
    space_spec,
)
from damn.messages.reports import (
    ArbiterReport,
    BehaviorEntry,
    BehaviorStatus,
    NodeStatus,
)
from damn.messages.state import (
    ClockTick,
    HeadState,
    ModeEvent,
    ModeState,
    RangeScan,
    SimStatus,
    VehicleState,
    WeightTable,
)
from damn.messages.votes import (
    MAX_GRID_OPTIONS,
    MAX_OPTIONS,
    MAX_REGION_POINTS,
    MAX_REGIONS,
    MAX_UTILITY_ELEMENTS,
    GridVotes,
    Region,
    RegionVotes,
    SpeedVotes,
    TurnVotes,
    UtilityVotes,
    Votes,
)
from damn.wire import (
    ANY_CODEC,
    MESSAGE_TYPES,
    SCHEMA_VERSION,
    WIRE_REASONS,
    AnyCodec,
    Codec,
    Message,
    WireError,
    WireReason,
    any_message,
    check_unit_votes,
    encode,
    from_builtins,
    in_unit_range,
    pack_f32,
    pack_mask,
    peek_type,
    to_builtins,
    unpack_f32,
    unpack_mask,
)

AnyMessage = Union[  # noqa: UP007 - a runtime Union of the tagged types
    Votes,
    Command,
    TurnVotes,
    SpeedVotes,
    GridVotes,
    RegionVotes,
    UtilityVotes,
    TurnCommand,
    SpeedCommand,
    DriveCommand,
    PanTiltCommand,
    WeightTable,
    ModeState,
    ModeEvent,
    VehicleState,
    HeadState,
    RangeScan,
    SimStatus,
    TeleopCommand,
    Handover,
    ClockTick,
    EStop,
    ArbiterReport,
    NodeStatus,
]
"""The built-in message types (a static Union, for type checkers); :data:`ANY_CODEC`
decodes these and every type a package registers."""

__all__ = [
    "ANY_CODEC",
    "MAX_GRID_OPTIONS",
    "MAX_OPTIONS",
    "MAX_REGIONS",
    "MAX_REGION_POINTS",
    "MAX_UTILITY_ELEMENTS",
    "MESSAGE_TYPES",
    "SCHEMA_VERSION",
    "WIRE_REASONS",
    "AnyCodec",
    "AnyMessage",
    "ArbiterReport",
    "BehaviorEntry",
    "BehaviorStatus",
    "ClockTick",
    "Codec",
    "Command",
    "DriveCommand",
    "EStop",
    "GridVotes",
    "Handover",
    "HeadState",
    "Message",
    "ModeEvent",
    "ModeState",
    "NodeStatus",
    "PanTiltCommand",
    "Pose2D",
    "RangeScan",
    "Region",
    "RegionVotes",
    "SimStatus",
    "SpaceSpec",
    "SpeedCommand",
    "SpeedVotes",
    "TeleopCommand",
    "TurnCommand",
    "TurnVotes",
    "UtilityVotes",
    "VehicleState",
    "VoteHeader",
    "Votes",
    "WeightTable",
    "WireError",
    "WireReason",
    "any_message",
    "axes_of",
    "check_unit_votes",
    "encode",
    "from_builtins",
    "in_unit_range",
    "pack_f32",
    "pack_mask",
    "peek_type",
    "space_spec",
    "to_builtins",
    "unpack_f32",
    "unpack_mask",
]
