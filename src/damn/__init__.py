"""damn: DAMN, the Distributed Architecture for Mobile Navigation, over Zenoh.

Layers, bottom to top; a module imports only from layers below it
(``tests/test_layering.py`` checks this, and ruff keeps ``zenoh`` inside
``damn.transport.zenoh_session``):

1. ``spaces``, ``fusion`` — pure numpy command spaces and fusion math.
2. ``messages``, ``topics`` — msgspec wire types and the key-expression scheme.
3. ``transport``, ``settings`` — bytes on keys: Zenoh, and in-memory for tests.
4. ``clock``, ``bus``, ``node`` — typed pub/sub, the node runtime.
5. ``behavior``, ``arbiter``, ``sim`` — user components.
6. ``cli``, ``figure3`` — the ``damn`` command and its demos.

Only the names below are the public API; everything else may change.
"""

from __future__ import annotations

from damn.arbiters import (
    ArbiterConfig,
    ArbiterCore,
    ArbiterNode,
    CoreConfig,
    Decision,
    DriveCore,
    SpeedCore,
    TurnCore,
    VoteStore,
)
from damn.behavior import Behavior, GridBehavior, Input, Inputs, SpeedBehavior, TurnBehavior
from damn.bus import Bus, Statistics
from damn.clock import Clock, ManualClock, Rate, SimClock, SystemClock
from damn.fusion import (
    FusionResult,
    FusionResult2D,
    NoValidVotes,
    fuse,
    fuse2d,
    interpolate_peak,
    interpolate_peak2d,
    min_of_max,
    smooth,
    smooth2d,
    weighted_sum,
)
from damn.gate import (
    BridgeCounters,
    BridgeDriver,
    CommandDriver,
    GateCounters,
    GatedBridge,
    GatePolicy,
    GateState,
    SafetyGate,
)
from damn.messages import SCHEMA_VERSION, Codec, WireError
from damn.node import Node, run_node, serve
from damn.settings import ZenohSettings
from damn.spaces import (
    CommandSpace,
    GridSpace,
    arc_collision_distances,
    bump,
    bump2d,
    clearance_votes,
    clip_votes,
    curvature_space,
    grid_space,
    speed_space,
)
from damn.topics import Topics
from damn.version import __version__

__all__ = [
    "SCHEMA_VERSION",
    "ArbiterConfig",
    "ArbiterCore",
    "ArbiterNode",
    "Behavior",
    "BridgeCounters",
    "BridgeDriver",
    "Bus",
    "Clock",
    "Codec",
    "CommandDriver",
    "CommandSpace",
    "CoreConfig",
    "Decision",
    "DriveCore",
    "FusionResult",
    "FusionResult2D",
    "GateCounters",
    "GatePolicy",
    "GateState",
    "GatedBridge",
    "GridBehavior",
    "GridSpace",
    "Input",
    "Inputs",
    "ManualClock",
    "NoValidVotes",
    "Node",
    "Rate",
    "SafetyGate",
    "SimClock",
    "SpeedBehavior",
    "SpeedCore",
    "Statistics",
    "SystemClock",
    "Topics",
    "TurnBehavior",
    "TurnCore",
    "VoteStore",
    "WireError",
    "ZenohSettings",
    "__version__",
    "arc_collision_distances",
    "bump",
    "bump2d",
    "clearance_votes",
    "clip_votes",
    "curvature_space",
    "fuse",
    "fuse2d",
    "grid_space",
    "interpolate_peak",
    "interpolate_peak2d",
    "min_of_max",
    "run_node",
    "serve",
    "smooth",
    "smooth2d",
    "speed_space",
    "weighted_sum",
]
