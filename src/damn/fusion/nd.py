"""Command fusion over a space of any number of axes (layer 1, numpy only).

The same pipeline as the 1-D turn arbiter's (:mod:`damn.fusion.line`), once for any
:class:`~damn.spaces.Space`: the normalized weighted sum of the votes, a separable
Gaussian smoothing (one 1-D pass per axis, same kernel and "nearest" edges), the
maximum (ties: nearest the center, then first in row-major order), and a three-point
parabola through it along each axis. :func:`fuse_nd` returns a :class:`FusionResultND`.

A one-axis space takes the 1-D path (:class:`~damn.fusion.line.Fuser`), so its result
is bit for bit :func:`~damn.fusion.line.fuse`'s. The 2-D names (:func:`fuse2d`,
:func:`smooth2d`, :func:`interpolate_peak2d` over a :class:`~damn.spaces.GridSpace`)
are this module's n-D functions for two axes, kept for their callers.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from damn.fusion.line import AllVetoed, fuse, gaussian_kernel, weighted_sum_uniform
from damn.spaces import CommandSpace, GridSpace, Space


def _sigmas(sigma_bins: float | Sequence[float], ndim: int) -> tuple[float, ...]:
    """``sigma_bins`` as one width per axis (bins), each finite and >= 0 (else ValueError);
    a single number applies to every axis."""
    if not isinstance(sigma_bins, int | float | np.number):
        if len(sigma_bins) != ndim:
            raise ValueError(
                f"sigma_bins must be a number or {ndim} numbers (one per axis), got {sigma_bins!r}"
            )
        out = tuple(float(s) for s in sigma_bins)
    else:
        out = (float(sigma_bins),) * ndim
    for s in out:
        if not (math.isfinite(s) and s >= 0.0):
            raise ValueError(f"sigma_bins must be finite and >= 0, got {sigma_bins!r}")
    return out


def _smooth_axis0(c: NDArray[np.float64], sigma_bins: float) -> NDArray[np.float64]:
    """1-D smoothing along axis 0 of an array of any rank, for every other index at once.

    Same kernel and "nearest" edges as :func:`~damn.fusion.line.smooth`. Symmetric taps are
    added pairwise (``kernel[r+k] * (left + right)``), so the result is exactly
    mirror-symmetric: smoothing ``c[::-1]`` gives exactly the mirror of smoothing ``c``."""
    if sigma_bins == 0.0:
        return c.copy()
    kernel = gaussian_kernel(sigma_bins)
    r = (kernel.size - 1) // 2  # kernel radius in bins
    n = c.shape[0]
    padded = np.concatenate(
        (np.repeat(c[:1], r, axis=0), c, np.repeat(c[-1:], r, axis=0)), axis=0
    )  # "nearest": padded[r + i] == c[i]; the end rows are replicated r times
    out = kernel[r] * padded[r : r + n]
    for k in range(1, r + 1):  # over kernel taps (<= 4 sigma), never over bins
        out += kernel[r + k] * (padded[r - k : r - k + n] + padded[r + k : r + k + n])
    return np.asarray(out, dtype=np.float64)


def smooth_nd(curve: ArrayLike, sigma_bins: float | Sequence[float]) -> NDArray[np.float64]:
    """Separable Gaussian smoothing of a vote array of any rank: the 1-D smoothing along
    axis 0, then axis 1, and so on. ``sigma_bins`` is one width (bins) for every axis or one
    per axis; 0 leaves that axis as it is. Constant arrays are unchanged and mirroring the
    input along an axis mirrors the output exactly. Returns a new C-contiguous float64 array
    of the input's shape; ValueError for an empty array or a negative/non-finite sigma."""
    c = np.asarray(curve, dtype=np.float64)
    if c.ndim == 0 or c.size == 0:
        raise ValueError(f"curve must be a non-empty array, got shape {c.shape}")
    out = c
    for axis, s in enumerate(_sigmas(sigma_bins, c.ndim)):
        if axis == 0:
            out = _smooth_axis0(out, s)
        else:  # the same pass along another axis, on a view with that axis first
            out = _smooth_axis0(out.swapaxes(0, axis), s).swapaxes(0, axis)
    return np.ascontiguousarray(out, dtype=np.float64)  # a new array: each pass makes one


@dataclass(frozen=True, slots=True)
class PeakND:
    """Maximum of a sampled n-D curve: ``index`` is the argmax option (one index per axis),
    ``position`` its sub-bin location (each within ``index +/- 0.5``, equal to the index on
    that axis' edges), ``value`` the curve's value at ``index``."""

    index: tuple[int, ...]
    position: tuple[float, ...]
    value: float


def _vertex_offset(a: float, b: float, c: float) -> float:
    """Vertex offset in bins, in [-0.5, 0.5], of the parabola through (-1, a), (0, b), (1, c)
    where b >= a and b >= c; 0 for a flat top.

    Written so that swapping a and c negates the result exactly (mirror symmetry)."""
    denom = (a + c) - 2.0 * b  # <= 0 because b is the maximum; 0 means a flat top
    if denom == 0.0:
        return 0.0
    offset = 0.5 * (a - c) / denom
    if not math.isfinite(offset):  # only on overflow with huge (~1e308) samples
        return 0.0
    return min(max(offset, -0.5), 0.5)


def _peak_nd(c: NDArray[np.float64]) -> PeakND:
    """:func:`interpolate_peak_nd` without input checks (for curves finite by construction)."""
    shape = c.shape
    flat = int(c.argmax())  # the first maximum in row-major order
    value = float(c.flat[flat])
    if np.count_nonzero(c == value) > 1:  # tied maxima: the one nearest the center
        top = np.argwhere(c == value)  # (m, ndim), in row-major order
        # Squared distance to the center in half-bins: exact integers, so ties are exact.
        d2 = (2 * top[:, 0] - (shape[0] - 1)) ** 2
        for k in range(1, len(shape)):
            d2 += (2 * top[:, k] - (shape[k] - 1)) ** 2
        index = tuple(int(i) for i in top[int(np.argmin(d2))])  # argmin: the first on ties
    else:
        rest, idx = flat, []
        for n in reversed(shape):
            rest, i = divmod(rest, n)
            idx.append(i)
        index = tuple(reversed(idx))
    position = []
    for k, (i, n) in enumerate(zip(index, shape, strict=True)):
        f = float(i)
        if 0 < i < n - 1:
            below = (*index[:k], i - 1, *index[k + 1 :])
            above = (*index[:k], i + 1, *index[k + 1 :])
            f += _vertex_offset(float(c[below]), value, float(c[above]))
        position.append(f)
    return PeakND(index=index, position=tuple(position), value=value)


def interpolate_peak_nd(curve: ArrayLike) -> PeakND:
    """Locate the maximum of a sampled curve of any rank with sub-bin precision per axis.

    The argmax is, among exactly tied maxima, the one nearest the center (Euclidean, in
    bins), then the first in row-major order; so a flat array means the middle option on
    every axis. Then a three-point parabola through the maximum along each axis gives that
    axis' offset, ``0.5 * (a - c) / (a - 2b + c)`` clipped to [-0.5, 0.5] (the index on an
    edge or for a flat top). A separable paraboloid sampled with its vertex inside gives the
    vertex exactly (up to rounding). ``-inf`` marks an option that may never be the peak (a
    vetoed one): no offset moves toward it. ValueError for an empty curve, NaN or ``+inf``,
    or a curve that is ``-inf`` everywhere."""
    c = np.asarray(curve, dtype=np.float64)
    if c.ndim == 0 or c.size == 0:
        raise ValueError(f"curve must be a non-empty array, got shape {c.shape}")
    if np.isnan(c).any() or (c == math.inf).any() or not np.isfinite(c).any():
        raise ValueError("curve must be finite (or -inf where an option is excluded)")
    return _peak_nd(c)


@dataclass(frozen=True, eq=False)
class FusionResultND:
    """Everything :func:`fuse_nd` computed over a :class:`~damn.spaces.Space`.

    * ``weighted`` (space.shape): normalized weighted sum of the votes, read-only;
    * ``smoothed`` (space.shape): the smoothed sum, read-only;
    * ``peak_index``: the option (one index per axis) of the smoothed maximum;
    * ``peak_position``: the fractional indices actually commanded;
    * ``command``: the command, one value per axis in the axes' units, inside the space;
    * ``score``: smoothed vote at ``peak_index`` -- how strongly the behaviors agree.

    Compared by identity (arrays make value equality ambiguous).
    """

    weighted: NDArray[np.float64]
    smoothed: NDArray[np.float64]
    peak_index: tuple[int, ...]
    peak_position: tuple[float, ...]
    command: tuple[float, ...]
    score: float


def fuse_nd(
    space: Space,
    votes: ArrayLike,
    weights: ArrayLike,
    *,
    sigma_bins: float | Sequence[float] = 1.0,
    interpolate: bool = True,
    veto: NDArray[np.bool_] | None = None,
) -> FusionResultND:
    """Fuse votes over a space of any number of axes: weighted sum -> separable Gaussian
    smoothing -> peak with a parabola per axis.

    ``veto`` (a bool mask of the space's shape, or flat) forbids options: the peak is then
    the best option not vetoed, with no sub-bin offset along an axis whose neighbor there is
    vetoed; :class:`~damn.fusion.line.AllVetoed` when every option is.

    ``votes`` is (N, *space.shape), or (N, space.n) flattened row-major; ``weights`` (N,).
    ``sigma_bins`` is one smoothing width (bins) or one per axis (0: none on that axis).
    With ``interpolate=True`` the command is taken at the sub-bin peak; otherwise exactly
    at the best option. A one-axis space is :func:`~damn.fusion.line.fuse`, bit for bit.
    Raises ValueError on malformed input and :class:`~damn.fusion.line.NoValidVotes` if
    no behavior has a positive weight (including N == 0).
    """
    return _fuse_axes(space.axes, votes, weights, sigma_bins, interpolate, "space", veto)


def _fuse_axes(
    axes: tuple[CommandSpace, ...],
    votes: ArrayLike,
    weights: ArrayLike,
    sigma_bins: float | Sequence[float],
    interpolate: bool,
    what: str,
    veto: NDArray[np.bool_] | None = None,
) -> FusionResultND:
    """:func:`fuse_nd` over ``axes`` (``what`` names them in errors: space, grid)."""
    v = np.asarray(votes, dtype=np.float64)
    shape = tuple(int(a.n) for a in axes)
    n = math.prod(shape)
    if v.ndim == len(shape) + 1 and v.shape[1:] == shape:
        flat = v.reshape(v.shape[0], n)  # row-major
    elif v.ndim == 2 and v.shape[1] == n:
        flat = v
    else:
        dims = "x".join(str(k) for k in shape)
        raise ValueError(
            f"votes shape {v.shape} does not match the {dims} {what}: expected "
            f"(N, {', '.join(str(k) for k in shape)}) or (N, {n})"
        )
    sigmas = _sigmas(sigma_bins, len(shape))  # validate before doing any work
    if len(shape) == 1 and (veto is None or not veto.any()):  # the 1-D fast path
        r = fuse(axes[0], flat, weights, sigma_bins=sigmas[0], interpolate=interpolate)
        return FusionResultND(
            weighted=r.weighted,
            smoothed=r.smoothed,
            peak_index=(r.peak_index,),
            peak_position=(r.peak_position,),
            command=(r.command,),
            score=r.score,
        )
    weighted = weighted_sum_uniform(flat, weights).reshape(shape)
    smoothed = smooth_nd(weighted, sigmas)
    if veto is not None and veto.any():
        mask = np.asarray(veto, dtype=bool).reshape(shape)
        if mask.all():
            raise AllVetoed("every option is vetoed")
        # -inf on the vetoed options: never the peak, and a parabola through one gives
        # no offset (_vertex_offset: not finite -> 0), so none moves toward a vetoed one.
        peak = _peak_nd(np.where(mask, -math.inf, smoothed))
        peak = PeakND(peak.index, peak.position, float(smoothed[peak.index]))
    else:
        peak = _peak_nd(smoothed)  # finite: the weighted sum refused non-finite votes
    if interpolate:
        position = peak.position
        command = tuple(a.value_at(f) for a, f in zip(axes, position, strict=True))
    else:
        position = tuple(float(i) for i in peak.index)
        command = tuple(float(a.values[i]) for a, i in zip(axes, peak.index, strict=True))
    weighted.flags.writeable = False
    smoothed.flags.writeable = False
    return FusionResultND(weighted, smoothed, peak.index, position, command, peak.value)


# --- the 2-D names, over a GridSpace ------------------------------------------------------


Peak2D = PeakND
"""The maximum of a 2-D curve (:class:`PeakND` with two indices)."""
FusionResult2D = FusionResultND
"""What :func:`fuse2d` computed (:class:`FusionResultND` over two axes)."""


def smooth2d(curve2d: ArrayLike, sigma_bins: float | tuple[float, float]) -> NDArray[np.float64]:
    """:func:`smooth_nd` of a 2-D array (``sigma_bins``: one width or ``(sigma_x, sigma_y)``);
    ValueError for an array that is not 2-D."""
    c = np.asarray(curve2d, dtype=np.float64)
    if c.ndim != 2 or c.size == 0:
        raise ValueError(f"curve2d must be a non-empty 2-D array, got shape {c.shape}")
    if isinstance(sigma_bins, tuple | list) and len(sigma_bins) != 2:
        raise ValueError(
            f"sigma_bins must be a number or a pair (sigma_x, sigma_y), got {sigma_bins!r}"
        )
    return smooth_nd(c, sigma_bins)


def interpolate_peak2d(curve2d: ArrayLike) -> PeakND:
    """:func:`interpolate_peak_nd` of a 2-D array; ValueError for one that is not 2-D."""
    c = np.asarray(curve2d, dtype=np.float64)
    if c.ndim != 2 or c.size == 0:
        raise ValueError(f"curve2d must be a non-empty 2-D array, got shape {c.shape}")
    return interpolate_peak_nd(c)


def fuse2d(
    grid: GridSpace,
    votes: ArrayLike,
    weights: ArrayLike,
    *,
    sigma_bins: float | tuple[float, float] = 1.0,
    interpolate: bool = True,
) -> FusionResultND:
    """:func:`fuse_nd` over the two axes of ``grid`` (e.g. curvature x speed): ``votes``
    (N, nx, ny) or (N, nx * ny) row-major (flat index ``ix * ny + iy``)."""
    if isinstance(sigma_bins, tuple | list) and len(sigma_bins) != 2:
        raise ValueError(
            f"sigma_bins must be a number or a pair (sigma_x, sigma_y), got {sigma_bins!r}"
        )
    return _fuse_axes((grid.x, grid.y), votes, weights, sigma_bins, interpolate, "grid")
