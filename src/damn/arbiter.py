"""The arbiters' former module: its names now live in :mod:`damn.arbiters`.

Kept so that deployment files and code naming ``damn.arbiter:ArbiterNode``
go on working.
"""

from __future__ import annotations

from damn.arbiters import (
    ArbiterConfig,
    ArbiterNode,
    CycleResult,
    DriveCore,
    Kind,
    SpeedCore,
    Strategy,
    TurnCore,
    angle_diff,
)

__all__ = [
    "ArbiterConfig",
    "ArbiterNode",
    "CycleResult",
    "DriveCore",
    "Kind",
    "SpeedCore",
    "Strategy",
    "TurnCore",
    "angle_diff",
]
