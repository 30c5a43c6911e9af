"""The speed rule and the baselines DAMN is contrasted with (layer 1, numpy only).

:func:`min_of_max` is the paper's speed rule; :func:`preferred_commands`,
:func:`weighted_average_command` and :func:`priority_select` are motor-schema averaging
and priority arbitration, for comparison with command fusion. Re-exported by
:mod:`damn.fusion`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from damn.fusion.line import NoValidVotes, as_weights, best_option, normalized_positive
from damn.spaces import CommandSpace


def min_of_max(max_values: Sequence[float]) -> float | None:
    """Rosenblatt's speed rule: the minimum over behaviors of each one's highest acceptable
    speed (m/s), so the most cautious behavior governs. Returns None when no behavior has
    spoken (empty input); ``+inf`` means "no limit". Raises ValueError on NaN.
    """
    if len(max_values) == 0:
        return None
    vals = [float(x) for x in max_values]
    if any(math.isnan(x) for x in vals):
        raise ValueError(f"maximum speeds must not be NaN, got {vals}")
    return min(vals)


def preferred_commands(space: CommandSpace, votes: ArrayLike) -> NDArray[np.float64]:
    """Each behavior's single best option, ``space.values[best_option(votes[i])]``, per row.

    ``votes`` is (N, space.n); returns (N,) command values (ties go to the option nearest
    the middle of the space, see :func:`best_option`). Use it to
    inspect what each behavior wants, or to feed :func:`weighted_average_command` or a
    priority scheme for comparison with DAMN fusion. Raises ValueError on a shape mismatch.
    """
    v = np.asarray(votes, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != space.n:
        raise ValueError(
            f"votes shape {v.shape} does not match the command space: expected (N, {space.n})"
        )
    if v.shape[0] == 0:
        return np.zeros(0, dtype=np.float64)
    idx = [best_option(row) for row in v]
    return np.asarray(space.values[idx], dtype=np.float64)


def weighted_average_command(preferred: ArrayLike, weights: ArrayLike) -> float:
    """Motor-schema style baseline: the weighted average of each behavior's preferred command.

    The paper criticizes this kind of vector addition because the average may satisfy none of
    the behaviors (e.g. steering between two gaps straight into an obstacle); it is provided
    for comparison with :func:`fuse`. ``preferred`` and ``weights`` are (N,); behaviors with
    zero weight are ignored. Raises ValueError on shape mismatch, non-finite commands or
    negative/non-finite weights, and :class:`NoValidVotes` if no weight is positive.
    """
    p = np.asarray(preferred, dtype=np.float64)
    if p.ndim != 1:
        raise ValueError(f"preferred must be a 1-D array, got shape {p.shape}")
    w = as_weights(weights, p.shape[0])
    rows, wn = normalized_positive(w)
    selected = p[rows]
    if not np.all(np.isfinite(selected)):
        raise ValueError("preferred commands must be finite")
    return float(np.dot(wn, selected))


def priority_select(priorities: Sequence[float]) -> int:
    """Priority-arbitration baseline (Subsumption/GAPPS style): the index of the behavior with
    the highest priority, which alone would be obeyed (first one on ties).

    Provided for comparison with DAMN's command fusion, which lets all behaviors contribute.
    Raises :class:`NoValidVotes` when empty and ValueError on NaN priorities.
    """
    if len(priorities) == 0:
        raise NoValidVotes("no behaviors to select from")
    vals = [float(p) for p in priorities]
    if any(math.isnan(p) for p in vals):
        raise ValueError(f"priorities must not be NaN, got {vals}")
    best = 0
    for i, p in enumerate(vals):
        if p > vals[best]:  # strict: keeps the first on ties
            best = i
    return best
