"""Command fusion: the arithmetic of DAMN arbiters, as stable pure functions.

The turn arbiter of Rosenblatt's DAMN collects, from every behavior, one vote in [-1, +1]
per option of a command space, computes a *normalized weighted sum* of those votes, smooths
it, and sends the command at the (sub-bin interpolated) maximum -- see the paper's Figure 3.
The pipeline is exposed step by step so it can be used offline (e.g. in notebooks) exactly
as the running arbiters use it:

* :func:`weighted_sum` -> :func:`smooth` -> :func:`interpolate_peak`, or all at once
  :func:`fuse` (returns a :class:`FusionResult`, bit for bit what the three steps give);
  a :class:`Fuser` is :func:`fuse` set up once for one space, which an arbiter calls
  every cycle (:meth:`Fuser.fuse_valid` for votes and weights checked on receipt);
* the same pipeline over a :class:`~damn.spaces.Space` of any number of axes:
  :func:`smooth_nd` -> :func:`interpolate_peak_nd`, or :func:`fuse_nd` (returns a
  :class:`FusionResultND`; one axis takes the 1-D path); over a 2-D
  :class:`~damn.spaces.GridSpace` (e.g. curvature x speed) the same functions are named
  :func:`smooth2d`, :func:`interpolate_peak2d` and :func:`fuse2d`;
* :func:`min_of_max` -- the paper's speed rule (slowest of each behavior's maximum speed);
* :func:`preferred_commands`, :func:`weighted_average_command` and :func:`priority_select`
  -- the baselines DAMN is contrasted with (motor-schema averaging, priority arbitration).

One module a part: :mod:`~damn.fusion.line` (1-D), :mod:`~damn.fusion.nd` (any number of
axes), :mod:`~damn.fusion.baselines` (the speed rule and the baselines).

All functions are pure (inputs are never modified), use numpy only, and raise ValueError on
malformed input; :class:`NoValidVotes` (a ValueError) signals that no behavior has a say.
"""

from __future__ import annotations

from damn.fusion.baselines import (
    min_of_max,
    preferred_commands,
    priority_select,
    weighted_average_command,
)
from damn.fusion.line import (
    AllVetoed,
    Fuser,
    FusionResult,
    NoValidVotes,
    Peak,
    best_option,
    fuse,
    interpolate_peak,
    smooth,
    weighted_sum,
)
from damn.fusion.nd import (
    FusionResult2D,
    FusionResultND,
    Peak2D,
    PeakND,
    fuse2d,
    fuse_nd,
    interpolate_peak2d,
    interpolate_peak_nd,
    smooth2d,
    smooth_nd,
)

__all__ = [
    "AllVetoed",
    "Fuser",
    "FusionResult",
    "FusionResult2D",
    "FusionResultND",
    "NoValidVotes",
    "Peak",
    "Peak2D",
    "PeakND",
    "best_option",
    "fuse",
    "fuse2d",
    "fuse_nd",
    "interpolate_peak",
    "interpolate_peak2d",
    "interpolate_peak_nd",
    "min_of_max",
    "preferred_commands",
    "priority_select",
    "smooth",
    "smooth2d",
    "smooth_nd",
    "weighted_average_command",
    "weighted_sum",
]
