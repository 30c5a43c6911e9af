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

import importlib as _importlib
import typing as _typing

from damn.version import __version__

if _typing.TYPE_CHECKING:
    from damn.arbiter import ArbiterConfig, ArbiterNode, SpeedCore, TurnCore
    from damn.behavior import Inputs, SpeedBehavior, TurnBehavior
    from damn.bus import Bus, Statistics
    from damn.clock import Clock, ManualClock, Rate, SimClock, SystemClock
    from damn.fusion import (
        FusionResult,
        NoValidVotes,
        fuse,
        interpolate_peak,
        min_of_max,
        smooth,
        weighted_sum,
    )
    from damn.messages import SCHEMA_VERSION, Codec, WireError
    from damn.node import Node, run_node, serve
    from damn.settings import ZenohSettings
    from damn.spaces import (
        CommandSpace,
        arc_collision_distances,
        bump,
        clearance_votes,
        clip_votes,
        curvature_space,
        speed_space,
    )
    from damn.topics import Topics

# name -> the module that defines it; imported on first use (PEP 562), so a process
# that needs one behavior does not import the arbiter, pydantic models and the rest.
_EXPORTS: dict[str, str] = {
    "ArbiterConfig": "damn.arbiter",
    "ArbiterNode": "damn.arbiter",
    "SpeedCore": "damn.arbiter",
    "TurnCore": "damn.arbiter",
    "Inputs": "damn.behavior",
    "SpeedBehavior": "damn.behavior",
    "TurnBehavior": "damn.behavior",
    "Bus": "damn.bus",
    "Statistics": "damn.bus",
    "Clock": "damn.clock",
    "ManualClock": "damn.clock",
    "Rate": "damn.clock",
    "SimClock": "damn.clock",
    "SystemClock": "damn.clock",
    "FusionResult": "damn.fusion",
    "NoValidVotes": "damn.fusion",
    "fuse": "damn.fusion",
    "interpolate_peak": "damn.fusion",
    "min_of_max": "damn.fusion",
    "smooth": "damn.fusion",
    "weighted_sum": "damn.fusion",
    "SCHEMA_VERSION": "damn.messages",
    "Codec": "damn.messages",
    "WireError": "damn.messages",
    "Node": "damn.node",
    "run_node": "damn.node",
    "serve": "damn.node",
    "ZenohSettings": "damn.settings",
    "CommandSpace": "damn.spaces",
    "arc_collision_distances": "damn.spaces",
    "bump": "damn.spaces",
    "clearance_votes": "damn.spaces",
    "clip_votes": "damn.spaces",
    "curvature_space": "damn.spaces",
    "speed_space": "damn.spaces",
    "Topics": "damn.topics",
}


def __getattr__(name: str) -> object:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'damn' has no attribute {name!r}")
    value = getattr(_importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_EXPORTS})


__all__ = [
    "SCHEMA_VERSION",
    "ArbiterConfig",
    "ArbiterNode",
    "Bus",
    "Clock",
    "Codec",
    "CommandSpace",
    "FusionResult",
    "Inputs",
    "ManualClock",
    "NoValidVotes",
    "Node",
    "Rate",
    "SimClock",
    "SpeedBehavior",
    "SpeedCore",
    "Statistics",
    "SystemClock",
    "Topics",
    "TurnBehavior",
    "TurnCore",
    "WireError",
    "ZenohSettings",
    "__version__",
    "arc_collision_distances",
    "bump",
    "clearance_votes",
    "clip_votes",
    "curvature_space",
    "fuse",
    "interpolate_peak",
    "min_of_max",
    "run_node",
    "serve",
    "smooth",
    "speed_space",
    "weighted_sum",
]
