"""Arc geometry for curvature options (layer 1, pure numpy): how far each curvature
can be driven before an obstacle comes within reach (:func:`arc_collision_distances`),
the distances that :func:`damn.spaces.clearance_votes` turns into votes.

Units: curvature in 1/m (positive turns left, toward +y of the vehicle frame), distances
and arc lengths in meters, obstacles as (x, y) in the vehicle frame.
"""

from __future__ import annotations

import math
from typing import Final

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["arc_collision_distances"]

# Upper bound on the number of float64 elements materialized at once by
# arc_collision_distances (about 32 MB); larger problems are processed in chunks.
_MAX_CHUNK_ELEMENTS: Final[int] = 4_000_000
# Bisection steps refining a contact inside one sampling interval (interval / 2**30).
_BISECT_STEPS: Final[int] = 30


def _arc_points(
    curvatures: NDArray[np.float64], s: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Positions (x, y), each of shape (K, S), after arc length ``s`` on each curvature.

    Uses x = sin(k s)/k = s*sinc(k s/pi) and y = (1 - cos(k s))/k = (k s^2/2)*sinc(k s/(2 pi))^2,
    which are exact, free of division by k, and reduce to the straight line (s, 0) at k = 0.
    """
    ks = curvatures[:, None] * s[None, :]
    x = s[None, :] * np.sinc(ks / np.pi)
    y = 0.5 * curvatures[:, None] * (s * s)[None, :] * np.sinc(ks / (2.0 * np.pi)) ** 2
    return x, y


def _min_clearance(
    curvatures: NDArray[np.float64], s: NDArray[np.float64], obs: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Distance from the arc point of each curvature ``curvatures[m]`` at its own arc length
    ``s[m]`` to the nearest obstacle; all arrays are (M,) except ``obs`` (N, 2)."""
    ks = curvatures * s
    x = s * np.sinc(ks / np.pi)
    y = 0.5 * curvatures * s * s * np.sinc(ks / (2.0 * np.pi)) ** 2
    dx = x[:, None] - obs[None, :, 0]
    dy = y[:, None] - obs[None, :, 1]
    return np.asarray(np.sqrt(np.min(dx * dx + dy * dy, axis=1)), dtype=np.float64)


def _bisect_contact(
    curvatures: NDArray[np.float64],
    s_free: NDArray[np.float64],
    s_hit: NDArray[np.float64],
    obs: NDArray[np.float64],
    radius: float,
) -> NDArray[np.float64]:
    """Refine the contact arc length inside [s_free, s_hit] for each curvature by bisection.

    Invariant: the clearance at ``lo`` is > radius and at ``hi`` is <= radius. Returns ``lo``
    (the last arc length known to be free), within ``(s_hit - s_free) / 2**_BISECT_STEPS`` of
    the contact.
    """
    lo = s_free.copy()
    hi = s_hit.copy()
    for _ in range(_BISECT_STEPS):
        mid = 0.5 * (lo + hi)
        hit = _min_clearance(curvatures, mid, obs) <= radius
        hi = np.where(hit, mid, hi)
        lo = np.where(hit, lo, mid)
    return lo


def arc_collision_distances(
    curvatures: ArrayLike,
    obstacles_xy: ArrayLike,
    *,
    vehicle_radius: float,
    max_distance: float,
    step: float | None = None,
) -> NDArray[np.float64]:
    """Arc length (m) each curvature can be driven before an obstacle comes within reach.

    The vehicle is a disc of radius ``vehicle_radius`` (m) at the origin heading along +x
    (use :func:`points_to_vehicle_frame` for world-frame obstacles). For each curvature ``k``
    (1/m; positive turns LEFT, toward +y) the center follows ``x = sin(k s)/k``,
    ``y = (1 - cos(k s))/k`` (the straight line ``y = 0`` for ``k = 0``). The result is the
    arc length ``s`` at which some obstacle point first lies within ``vehicle_radius`` of the
    center, or ``max_distance`` if none does within ``max_distance``; an obstacle already
    within reach gives 0.

    The arc is sampled every ``step`` m (default ``vehicle_radius / 2``); the first blocked
    sample is then refined by bisection against the exact arc, and the last arc length known
    to be free is returned (conservative by well under a millimeter). Because of sampling, an
    obstacle that only grazes the path between two samples can be missed, but only if it never
    comes closer than ``sqrt(vehicle_radius^2 - (h/2)^2)`` for sample spacing ``h`` (about 97%
    of the radius with the default step). Feed the result to :func:`clearance_votes` to get
    obstacle-avoidance votes.

    ``curvatures`` is a scalar or 1-D array (K,); ``obstacles_xy`` is (N, 2) in meters (N may
    be 0). Returns a (K,) float64 array. Raises ValueError on bad shapes or non-finite input.
    """
    ks = np.atleast_1d(np.asarray(curvatures, dtype=np.float64))
    if ks.ndim != 1:
        raise ValueError(f"curvatures must be a scalar or 1-D array, got shape {ks.shape}")
    if not np.all(np.isfinite(ks)):
        raise ValueError("curvatures must be finite")
    obs = np.asarray(obstacles_xy, dtype=np.float64)
    if obs.size == 0:
        obs = obs.reshape(0, 2)
    if obs.ndim != 2 or obs.shape[1] != 2:
        raise ValueError(f"obstacles_xy must have shape (N, 2), got {obs.shape}")
    if not np.all(np.isfinite(obs)):
        raise ValueError("obstacles_xy must be finite")
    if not (math.isfinite(vehicle_radius) and vehicle_radius > 0.0):
        raise ValueError(f"vehicle_radius must be positive and finite, got {vehicle_radius!r}")
    if not (math.isfinite(max_distance) and max_distance > 0.0):
        raise ValueError(f"max_distance must be positive and finite, got {max_distance!r}")
    h = vehicle_radius / 2.0 if step is None else float(step)
    if not (math.isfinite(h) and h > 0.0):
        raise ValueError(f"step must be positive and finite, got {step!r}")

    result = np.full(ks.shape, float(max_distance), dtype=np.float64)
    if obs.shape[0] == 0 or ks.size == 0:
        return result

    # Samples 0 = s_0 < s_1 < ... < s_{S-1} = max_distance, spacing <= h.
    n_samples = math.ceil(max_distance / h) + 1
    s = np.linspace(0.0, float(max_distance), n_samples, dtype=np.float64)
    r = float(vehicle_radius)

    per_curvature = n_samples * obs.shape[0]
    chunk = max(1, _MAX_CHUNK_ELEMENTS // per_curvature)
    for start in range(0, ks.size, chunk):
        kc = ks[start : start + chunk]
        x, y = _arc_points(kc, s)
        # clearance[k, j] = distance from the path sample j of curvature k to the nearest
        # obstacle point (shape (Kc, S)); computed per obstacle to bound memory.
        clearance = np.full(x.shape, np.inf, dtype=np.float64)
        obs_chunk = max(1, _MAX_CHUNK_ELEMENTS // max(1, x.size))
        for o0 in range(0, obs.shape[0], obs_chunk):
            o = obs[o0 : o0 + obs_chunk]
            dx = x[:, :, None] - o[None, None, :, 0]
            dy = y[:, :, None] - o[None, None, :, 1]
            np.minimum(clearance, np.sqrt(np.min(dx * dx + dy * dy, axis=2)), out=clearance)
        blocked = clearance <= r
        hit_any = blocked.any(axis=1)
        first = np.argmax(blocked, axis=1)  # first blocked sample (meaningful where hit_any)
        out = np.full(kc.shape, float(max_distance), dtype=np.float64)
        out[hit_any & (first == 0)] = 0.0  # already within reach at the start
        refine = np.flatnonzero(hit_any & (first > 0))
        if refine.size:
            j = first[refine]
            out[refine] = _bisect_contact(kc[refine], s[j - 1], s[j], obs, r)
        result[start : start + chunk] = out
    return result
