"""damn: DAMN, the Distributed Architecture for Mobile Navigation, over Zenoh.

Layers, bottom to top; a module imports only from layers below it
(``tests/test_layering.py`` checks this, and ruff keeps ``zenoh`` inside
``damn.transport.zenoh_session``):

1. ``kinds``, ``spaces``, ``arcs``, ``fusion``, ``geometry``, ``camera``, ``figure3``, ``version``, ``scenarios``, ``extras`` —
   pure numpy: the registry of command-space kinds, command
   spaces, arc geometry, fusion math, plane and camera-footprint geometry; the bundled
   scenario files; which optional dependency (extra) a feature needs.
2. ``wire``, ``messages``, ``control``, ``topics``, ``wiring`` — the message base, its registry
   and codecs; msgspec wire types (data, and the control plane's requests and replies);
   the key-expression scheme; declared ports.
3. ``settings``, ``transport`` — Zenoh settings; bytes on keys: Zenoh, and in-memory.
4. ``clock``, ``bus``, ``node``, ``group`` — typed pub/sub, the node runtime
   (one node a process, or several in one group process).
5. ``behavior``, ``arbiters``, ``arbiter``, ``modes``, ``gate``, ``bridge``, ``pantilt``, ``sim`` — the
   components: behaviors, arbiter cores and their node, the mode manager, the
   safety gate, the vehicle and pan-tilt bridges, the simulator.
6. ``deploy``, ``demo``, ``figure4``, ``figure5``, ``record``, ``operator``, ``testing``, ``cli`` —
   deployments and their supervisor, the demo, the field-of-regard and path-arbiter
   figures, recordings, the operator's view (Foxglove, ``damn top``, re-deciding a
   recording, pictures of a run), test helpers, the ``damn`` command.

A package's submodules share its layer (``arbiters.store`` is layer 5).
Only the names below are the public API; everything else may change.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # what a type checker sees; at run time each name is imported on first use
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
        fuse_nd,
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
    from damn.kinds import register_kind
    from damn.messages import SCHEMA_VERSION, Codec, WireError
    from damn.node import Node, run_node, serve
    from damn.settings import ZenohSettings
    from damn.spaces import (
        CommandSpace,
        GridSpace,
        Space,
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

# name -> module: ``import damn`` stays cheap (a node process, the router, the CLI import
# only the layers they use; ``damn.X`` pulls in its module on first access, PEP 562).
_LAZY: dict[str, str] = {
    "ArbiterConfig": "damn.arbiters",
    "ArbiterCore": "damn.arbiters",
    "ArbiterNode": "damn.arbiters",
    "CoreConfig": "damn.arbiters",
    "Decision": "damn.arbiters",
    "DriveCore": "damn.arbiters",
    "SpeedCore": "damn.arbiters",
    "TurnCore": "damn.arbiters",
    "VoteStore": "damn.arbiters",
    "Behavior": "damn.behavior",
    "GridBehavior": "damn.behavior",
    "Input": "damn.behavior",
    "Inputs": "damn.behavior",
    "RegionBehavior": "damn.behavior",
    "SpeedBehavior": "damn.behavior",
    "TurnBehavior": "damn.behavior",
    "UtilityBehavior": "damn.behavior",
    "Bus": "damn.bus",
    "Statistics": "damn.bus",
    "Clock": "damn.clock",
    "ManualClock": "damn.clock",
    "Rate": "damn.clock",
    "SimClock": "damn.clock",
    "SystemClock": "damn.clock",
    "FusionResult": "damn.fusion",
    "FusionResult2D": "damn.fusion",
    "NoValidVotes": "damn.fusion",
    "fuse": "damn.fusion",
    "fuse2d": "damn.fusion",
    "fuse_nd": "damn.fusion",
    "register_kind": "damn.kinds",
    "interpolate_peak": "damn.fusion",
    "interpolate_peak2d": "damn.fusion",
    "min_of_max": "damn.fusion",
    "smooth": "damn.fusion",
    "smooth2d": "damn.fusion",
    "weighted_sum": "damn.fusion",
    "BridgeCounters": "damn.gate",
    "BridgeDriver": "damn.gate",
    "CommandDriver": "damn.gate",
    "GateCounters": "damn.gate",
    "GatedBridge": "damn.gate",
    "GatePolicy": "damn.gate",
    "GateState": "damn.gate",
    "SafetyGate": "damn.gate",
    "SCHEMA_VERSION": "damn.messages",
    "Codec": "damn.messages",
    "WireError": "damn.messages",
    "Node": "damn.node",
    "run_node": "damn.node",
    "serve": "damn.node",
    "ZenohSettings": "damn.settings",
    "CommandSpace": "damn.spaces",
    "GridSpace": "damn.spaces",
    "Space": "damn.spaces",
    "arc_collision_distances": "damn.spaces",
    "bump": "damn.spaces",
    "bump2d": "damn.spaces",
    "clearance_votes": "damn.spaces",
    "clip_votes": "damn.spaces",
    "curvature_space": "damn.spaces",
    "grid_space": "damn.spaces",
    "speed_space": "damn.spaces",
    "Topics": "damn.topics",
    "__version__": "damn.version",
}


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'damn' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # once: later lookups do not come here
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_LAZY})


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
    "Space",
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
    "fuse_nd",
    "grid_space",
    "interpolate_peak",
    "interpolate_peak2d",
    "min_of_max",
    "register_kind",
    "run_node",
    "serve",
    "smooth",
    "smooth2d",
    "speed_space",
    "weighted_sum",
]
