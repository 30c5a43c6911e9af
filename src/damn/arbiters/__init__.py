"""Arbiters: the vote store, the core protocol, the built-in cores and the node hosting them.

- :mod:`damn.arbiters.store` — :class:`VoteStore`, the receiver's rules for any vote type.
- :mod:`damn.arbiters.core` — :class:`ArbiterCore` (declare vote, command and config
  types; ``decide`` once per cycle) and :class:`Decision`.
- :mod:`damn.arbiters.steer` — the turn, speed and drive cores (the paper's first scheme).
- :mod:`damn.arbiters.regard` — the field-of-regard core (the second: a pan-tilt camera).
- :mod:`damn.arbiters.path` — the path core (the third: maximum expected utility).
- :mod:`damn.arbiters.joint` — joint curvature-speed fusion.
- :mod:`damn.arbiters.space` — fusion over any command space (:class:`SpaceCore`).
- :mod:`damn.arbiters.node` — :class:`ArbiterNode`, the process hosting any list of cores.
"""

from __future__ import annotations

from damn.geometry import angle_diff

from .core import ArbiterCore, CoreConfig, Decision
from .node import ArbiterNode, Kind
from .path import PathConfig, PathCore
from .regard import RegardConfig, RegardCore
from .space import SpaceConfig, SpaceCore
from .steer import ArbiterConfig, CycleResult, DriveCore, SpeedCore, Strategy, TurnCore
from .store import STORE_REASONS, Kept, Rules, Status, VoteStore

__all__ = [
    "STORE_REASONS",
    "ArbiterConfig",
    "ArbiterCore",
    "ArbiterNode",
    "CoreConfig",
    "CycleResult",
    "Decision",
    "DriveCore",
    "Kept",
    "Kind",
    "PathConfig",
    "PathCore",
    "RegardConfig",
    "RegardCore",
    "Rules",
    "SpaceConfig",
    "SpaceCore",
    "SpeedCore",
    "Status",
    "Strategy",
    "TurnCore",
    "VoteStore",
    "angle_diff",
]
