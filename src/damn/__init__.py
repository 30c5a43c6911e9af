"""damn: DAMN, the Distributed Architecture for Mobile Navigation, over Zenoh.

Layers, bottom to top; a module imports only from layers below it
(``tests/test_layering.py`` checks this, and ruff keeps ``zenoh`` inside
``damn.transport.zenoh_session``):

1. ``spaces``, ``fusion``, ``geometry``, ``camera``, ``figure3``, ``version``, ``scenarios`` — pure
   numpy: command spaces, fusion math, plane and camera-footprint geometry; the bundled
   scenario files.
2. ``messages``, ``topics``, ``wiring`` — msgspec wire types, the key-expression scheme,
   declared ports.
3. ``settings``, ``transport`` — Zenoh settings; bytes on keys: Zenoh, and in-memory.
4. ``clock``, ``bus``, ``node`` — typed pub/sub, the node runtime.
5. ``behavior``, ``arbiters``, ``arbiter``, ``modes``, ``gate``, ``bridge``, ``pantilt``, ``sim`` — the
   components: behaviors, arbiter cores and their node, the mode manager, the
   safety gate, the vehicle and pan-tilt bridges, the simulator.
6. ``deploy``, ``demo``, ``figure4``, ``figure5``, ``record``, ``testing``, ``cli`` —
   deployments and their supervisor, the demo, the field-of-regard and path-arbiter
   figures, recordings, test helpers, the ``damn`` command.

A package's submodules share its layer (``arbiters.store`` is layer 5).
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
from damn.behavior import (
    Behavior,
    GridBehavior,
    Input,
    Inputs,
    RegionBehavior,
    SpeedBehavior,
    TurnBehavior,
    UtilityBehavior,
)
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
    "RegionBehavior",
    "SafetyGate",
    "SimClock",
    "SpeedBehavior",
    "SpeedCore",
    "Statistics",
    "SystemClock",
    "Topics",
    "TurnBehavior",
    "TurnCore",
    "UtilityBehavior",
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
