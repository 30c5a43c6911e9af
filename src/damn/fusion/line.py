"""1-D command fusion (Figure 3): weighted sum -> Gaussian smoothing -> sub-bin peak.

Layer 1, numpy only; re-exported by :mod:`damn.fusion`. It also holds the primitives
the n-D pipeline (:mod:`damn.fusion.nd`) and the baselines share: the weight checks, the
weighted sums, the Gaussian kernel and the smoothing-width check.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from damn.spaces import CommandSpace


class NoValidVotes(ValueError):
    """Raised when nothing can be fused: no behavior with a positive weight, or no input.

    An arbiter catching it should fall back to its safe default (e.g. hold the last command
    or stop) rather than invent a command.
    """


class AllVetoed(NoValidVotes):
    """Raised when every option is vetoed: the arbiter sends its safe command instead."""


def as_weights(weights: ArrayLike, n: int) -> NDArray[np.float64]:
    """Validate a 1-D weight vector of length ``n`` (finite, >= 0) and return it as float64."""
    w = np.asarray(weights, dtype=np.float64)
    if w.shape != (n,):
        raise ValueError(f"weights must have shape ({n},) to match the votes, got {w.shape}")
    if not np.isfinite(w).all():
        raise ValueError(f"weights must be finite, got {w.tolist()}")
    if (w < 0.0).any():
        raise ValueError(f"weights must be >= 0, got {w.tolist()}")
    return w


# Up to this many behaviors, the weights are checked and summed as a Python list: a few
# hundred nanoseconds where each numpy reduction costs about a microsecond.
_LIST_WEIGHTS = 256


def _total(wp: NDArray[np.float64]) -> float:
    """Sum of positive weights, in one fixed order for a given vector (inf on overflow)."""
    return float(sum(wp.tolist())) if wp.size <= _LIST_WEIGHTS else float(wp.sum())


def _normalize(wp: NDArray[np.float64]) -> NDArray[np.float64]:
    """Positive, finite weights scaled to sum to 1 (a new array).

    ``wp / sum(wp)``; only when that sum overflows are they divided by their largest first,
    so huge weights still work. The same weights always give the same bits, whichever path
    (:func:`_fast_weights` or :func:`normalized_positive`) selected them."""
    total = _total(wp)
    if total < math.inf:
        wn: NDArray[np.float64] = wp / total
        return wn
    scaled: NDArray[np.float64] = wp / wp.max()
    out: NDArray[np.float64] = scaled / _total(scaled)
    return out


def normalized_positive(w: NDArray[np.float64]) -> tuple[NDArray[np.intp], NDArray[np.float64]]:
    """Rows with positive weight and their weights normalized to sum to 1.

    Raises NoValidVotes when no weight is positive."""
    rows = np.flatnonzero(w > 0.0)
    if rows.size == 0:
        raise NoValidVotes("no behavior has a positive weight; nothing to fuse")
    return rows, _normalize(w[rows])


def _fast_weights(w: NDArray[np.float64]) -> NDArray[np.float64] | None:
    """The normalized weights when every one is positive and their sum finite (the common
    case, checked on a Python list), else None (then take the checked general path)."""
    if not 0 < w.shape[0] <= _LIST_WEIGHTS:
        return None
    wl = w.tolist()
    total = sum(wl)  # NaN or inf (or an overflow) fails the test below
    if not (min(wl) > 0.0 and total < math.inf):
        return None
    wn: NDArray[np.float64] = w / total
    return wn


def _shape_error(v: NDArray[np.float64], w: NDArray[np.float64]) -> ValueError:
    return ValueError(
        f"weights shape {w.shape} does not match votes shape {v.shape}: expected ({v.shape[0]},)"
    )


def _select(
    v: NDArray[np.float64], w_in: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The rows of ``v`` with a positive weight and their normalized weights.

    ``v`` is (N, K) float64 and ``w_in`` float64; raises ValueError (shape, non-finite or
    negative weights) or NoValidVotes like :func:`weighted_sum`."""
    if w_in.shape != (v.shape[0],):
        raise _shape_error(v, w_in)
    wn = _fast_weights(w_in)
    if wn is not None:
        return v, wn
    w = as_weights(w_in, v.shape[0])
    rows, wn = normalized_positive(w)
    return (v if rows.size == v.shape[0] else v[rows]), wn


# The 2-D weighted sum as one einsum: unlike a BLAS matrix-vector product (whose SIMD
# blocks and tail columns round differently), it does the same arithmetic for every option.
_WSUM = "i,ij->j"


def _check_finite(out: NDArray[np.float64]) -> None:
    """Refuse non-finite votes, seen in the (K,) result: with positive weights a NaN or an
    infinity in any counted row makes its column non-finite. The fast path is one dot
    product (NaN or infinite unless every value is finite and below 1e154)."""
    if not math.isfinite(out.dot(out)) and not np.isfinite(out).all():
        raise ValueError("votes must be finite; sanitize them with damn.spaces.clip_votes")


def weighted_sum(votes: ArrayLike, weights: ArrayLike) -> NDArray[np.float64]:
    """Normalized weighted sum of behaviors' votes: ``sum_i w_i v_i / sum_i w_i``.

    ``votes`` is (N, K): one row of K votes (each nominally in [-1, +1]; not clipped here) per
    behavior; ``weights`` is (N,). Only behaviors with ``w_i > 0`` take part, and weights are
    renormalized over the rows given, so pass only the behaviors whose votes are currently
    valid. The result is (K,) and, for votes in [-1, +1], stays in [-1, +1]. This is step (c)
    of the paper's Figure 3, and exactly the ``weighted`` curve :func:`fuse` computes: one
    vector-matrix product of the normalized weights with the counted rows (BLAS), so it is
    monotone in every vote and column ``j`` depends on column ``j`` of the votes only.

    Raises ValueError on shape mismatch (the message names both shapes), on non-finite votes
    (sanitize with :func:`damn.spaces.clip_votes`), and on negative or non-finite weights;
    raises :class:`NoValidVotes` when no weight is positive (including N == 0).
    """
    return _weighted_sum(votes, weights, uniform=False)


def weighted_sum_uniform(votes: ArrayLike, weights: ArrayLike) -> NDArray[np.float64]:
    """:func:`weighted_sum` as an einsum doing the same multiply-adds in the same order for
    every option (a BLAS product rounds its SIMD blocks and its tail columns differently),
    so mirrored votes give an exactly mirrored sum (what the n-D fusion promises); same
    checks and errors."""
    return _weighted_sum(votes, weights, uniform=True)


def _weighted_sum(votes: ArrayLike, weights: ArrayLike, *, uniform: bool) -> NDArray[np.float64]:
    """:func:`weighted_sum` (BLAS) or, with ``uniform``, :func:`weighted_sum_uniform`."""
    v = np.asarray(votes, dtype=np.float64)
    w_in = np.asarray(weights, dtype=np.float64)
    if v.ndim != 2:
        raise ValueError(
            f"votes must be a 2-D (behaviors, options) array, got shape {v.shape} "
            f"(weights shape {w_in.shape})"
        )
    if v.shape[1] == 0:
        if w_in.shape != (v.shape[0],):
            raise _shape_error(v, w_in)
        raise ValueError(f"votes need at least one option, got shape {v.shape}")
    selected, wn = _select(v, w_in)
    out: NDArray[np.float64] = np.einsum(_WSUM, wn, selected) if uniform else wn @ selected
    _check_finite(out)
    return out


@functools.lru_cache(maxsize=64)
def gaussian_kernel(sigma_bins: float) -> NDArray[np.float64]:
    """Normalized Gaussian kernel with offsets |x| <= 4 sigma (in bins); sums to 1.

    Cached per sigma (arbiters call it every cycle with the same value); read-only."""
    radius = math.floor(4.0 * sigma_bins)
    x = np.arange(-radius, radius + 1, dtype=np.float64)
    k = np.exp(-0.5 * (x / sigma_bins) ** 2)
    out = np.asarray(k / k.sum(), dtype=np.float64)
    out.flags.writeable = False
    return out


def check_sigma(sigma_bins: float) -> float:
    if not (math.isfinite(sigma_bins) and sigma_bins >= 0.0):
        raise ValueError(f"sigma_bins must be finite and >= 0, got {sigma_bins!r}")
    return float(sigma_bins)


@functools.lru_cache(maxsize=64)
def _edges(n: int, r: int) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """Where the "nearest" edge values go in a padded buffer ``[r | n values | r]``, and
    where they come from: one gather-scatter fills both ends."""
    dst = np.concatenate((np.arange(r), np.arange(r + n, n + 2 * r))).astype(np.intp)
    src = np.concatenate((np.full(r, r), np.full(r, r + n - 1))).astype(np.intp)
    dst.flags.writeable = False
    src.flags.writeable = False
    return dst, src


def _smooth_into(
    buf: NDArray[np.float64],
    kernel: NDArray[np.float64] | None,
    edges: tuple[NDArray[np.intp], NDArray[np.intp]],
) -> NDArray[np.float64]:
    """Smooth the curve held in ``buf[r:-r]`` (``r`` the kernel's radius), a new array.

    ``buf`` has ``r`` spare slots at each end, filled here with the end values ("nearest"
    edges, ``edges`` from :func:`_edges`), so the smoothing is one correlation with the
    precomputed kernel; ``kernel`` None means no smoothing (a copy)."""
    if kernel is None:
        return buf.copy()
    if kernel.size > 1:
        dst, src = edges
        buf[dst] = buf[src]
    # The kernel is symmetric, so correlation equals convolution; "valid" gives n outputs.
    out: NDArray[np.float64] = np.correlate(buf, kernel, "valid")
    return out


def smooth(curve: ArrayLike, sigma_bins: float) -> NDArray[np.float64]:
    """Gaussian smoothing of a 1-D vote curve, ``sigma_bins`` being the std. dev. in bins.

    This is the smoothing of step (d) of the paper's Figure 3; it spreads support between
    neighboring options so that the fused maximum reflects a region of agreement rather than a
    single spike. The kernel covers offsets ``|x| <= 4 * sigma_bins`` bins and is normalized
    to sum to 1, so constant curves are unchanged. Edges use "nearest" handling: the first and
    last values are replicated beyond the ends (no shrinkage toward 0 at the borders).
    ``sigma_bins == 0`` returns an unsmoothed copy. Returns a new (K,) float64 array; raises
    ValueError for a non-1-D or empty curve or a negative/non-finite sigma.
    """
    c = np.asarray(curve, dtype=np.float64)
    if c.ndim != 1 or c.size == 0:
        raise ValueError(f"curve must be a non-empty 1-D array, got shape {c.shape}")
    sigma = check_sigma(sigma_bins)
    if sigma == 0.0:
        return c.copy()
    kernel = gaussian_kernel(sigma)
    r = (kernel.size - 1) // 2
    buf = np.empty(c.size + 2 * r)
    buf[r : r + c.size] = c
    return _smooth_into(buf, kernel, _edges(c.size, r))


@dataclass(frozen=True, slots=True)
class Peak:
    """Maximum of a sampled curve: ``index`` is the argmax bin, ``position`` the sub-bin
    (fractional index) location of the maximum, ``value`` the curve's value at ``index``.

    ``position`` is within ``index +/- 0.5`` and equals ``index`` at the curve's edges.
    """

    index: int
    position: float
    value: float


def interpolate_peak(curve: ArrayLike) -> Peak:
    """Locate the maximum of a sampled curve with sub-bin (parabolic) precision.

    Takes the argmax (on exact ties, the maximum nearest the middle of the curve, so a
    flat fused curve means "straight ahead" rather than "hard right", and mirrored curves
    give mirrored peaks), then fits a parabola through the samples
    ``(i-1, a)``, ``(i, b)``, ``(i+1, c)`` and moves to its vertex:
    ``offset = 0.5 * (a - c) / (a - 2b + c)``, clipped to [-0.5, 0.5]. At an edge bin, or if
    the three samples are collinear (zero denominator), ``position == index``. If the curve is
    a sampled parabola whose vertex lies inside the interior, the vertex is returned exactly
    (up to rounding). This is the paper's "sub-pixel interpolation" that avoids grid bias and
    bang-bang control. Raises ValueError for an empty, non-1-D or non-finite curve.
    """
    c = np.asarray(curve, dtype=np.float64)
    if c.ndim != 1 or c.size == 0:
        raise ValueError(f"curve must be a non-empty 1-D array, got shape {c.shape}")
    if not np.isfinite(c).all():
        raise ValueError("curve must be finite")
    return _peak(c)


def _peak_of(c: NDArray[np.float64]) -> tuple[int, float, float]:
    """(index, position, value) of :func:`interpolate_peak`, without input checks (for
    curves finite by construction)."""
    n = c.shape[0]
    i = int(c.argmax())  # the first maximum: any tie lies after it
    value = c.item(i)
    if i + 1 < n and c.item(i + 1 + int(c[i + 1 :].argmax())) == value:
        i = best_option(c, tol=0.0)  # tied maxima: the one nearest the middle
        value = c.item(i)
    if i == 0 or i == n - 1:
        return i, float(i), value
    a, cc = c.item(i - 1), c.item(i + 1)
    denom = a - 2.0 * value + cc
    # value is a maximum so a <= value and cc <= value, hence denom <= 0; 0 is a flat top.
    if denom == 0.0:
        return i, float(i), value
    offset = 0.5 * (a - cc) / denom
    offset = min(max(offset, -0.5), 0.5)
    return i, float(i + offset), value


def _peak(c: NDArray[np.float64]) -> Peak:
    """:func:`interpolate_peak` without input checks (for curves finite by construction)."""
    i, position, value = _peak_of(c)
    return Peak(index=i, position=position, value=value)


@dataclass(frozen=True, eq=False)
class FusionResult:
    """Everything :func:`fuse` computed, for commanding the vehicle and for inspection.

    * ``weighted`` (K,): normalized weighted sum of votes (Figure 3 c), read-only;
    * ``smoothed`` (K,): the smoothed sum (Figure 3 d), read-only;
    * ``peak_index``: bin of the smoothed maximum;
    * ``peak_position``: fractional bin index actually commanded;
    * ``command``: the command in the space's units (curvature 1/m or speed m/s), always in
      ``[space.lo, space.hi]``;
    * ``score``: smoothed vote at ``peak_index`` -- how strongly the behaviors agree.

    Compared by identity (arrays make value equality ambiguous).
    """

    weighted: NDArray[np.float64]
    smoothed: NDArray[np.float64]
    peak_index: int
    peak_position: float
    command: float
    score: float


class Fuser:
    """:func:`fuse` for one command space and smoothing width, set up once: what an arbiter
    calls every cycle.

    The Gaussian kernel, the option values and the buffer sizes are computed here, so a call
    is a handful of numpy operations on the whole (N, K) vote matrix: one product of the
    normalized weights with the votes (BLAS) into a buffer with room for the edges, one
    gather-scatter filling the edges, one correlation with the kernel, two argmaxes and the
    parabola in Python floats. No loop over behaviors or options runs in Python (except
    over the weights, a list of N floats, to check and sum them).

    ``fuser(votes, weights)`` is exactly ``fuse(space, votes, weights, sigma_bins=...,
    interpolate=...)``: same checks, same errors, same bits. :meth:`fuse_valid` skips the
    checks, for votes and weights checked once on receipt (an arbiter's vote store). A Fuser
    holds no per-call state, so it may be shared between threads. Raises ValueError for a
    negative or non-finite ``sigma_bins``.
    """

    __slots__ = (
        "_edges",
        "_kernel",
        "_lo",
        "_n",
        "_r",
        "_span",
        "_step",
        "_values",
        "interpolate",
        "sigma_bins",
        "space",
    )

    def __init__(
        self, space: CommandSpace, *, sigma_bins: float = 1.0, interpolate: bool = True
    ) -> None:
        self.space = space
        self.sigma_bins = check_sigma(sigma_bins)
        self.interpolate = bool(interpolate)
        n = self._n = int(space.n)
        self._kernel = gaussian_kernel(self.sigma_bins) if self.sigma_bins > 0.0 else None
        r = self._r = 0 if self._kernel is None else (self._kernel.size - 1) // 2
        self._edges = _edges(n, r)
        values = space.values
        values.flags.writeable = False
        self._values = values
        # CommandSpace.value_at's arithmetic, inlined (positions here are in [0, n - 1]).
        self._lo, self._span = float(space.lo), float(space.hi) - float(space.lo)
        self._step = self._span / (n - 1)

    def __call__(self, votes: ArrayLike, weights: ArrayLike) -> FusionResult:
        """:func:`fuse` with this fuser's space, smoothing and interpolation."""
        v = np.asarray(votes, dtype=np.float64)
        if v.ndim != 2 or v.shape[1] != self._n:
            raise ValueError(
                f"votes shape {v.shape} does not match the command space: expected (N, {self._n})"
            )
        selected, wn = _select(v, np.asarray(weights, dtype=np.float64))
        return self._run(selected, wn, check=True)

    def fuse_vetoed(
        self, votes: NDArray[np.float64], weights: ArrayLike, veto: NDArray[np.bool_]
    ) -> FusionResult:
        """:meth:`fuse_valid`, never choosing an option ``veto`` flags (a (K,) bool mask):
        the peak is the best option not vetoed (ties: nearest the middle), and the sub-bin
        offset never moves toward a vetoed neighbor (the position stays on the option
        then). ``weighted`` and ``smoothed`` are the curves without vetoes; with no option
        vetoed the result is :meth:`fuse_valid`'s, bit for bit. Raises :class:`AllVetoed`
        when every option is vetoed."""
        r = self.fuse_valid(votes, weights)
        if not veto.any():
            return r
        if veto.all():
            raise AllVetoed("every option is vetoed")
        c, n = r.smoothed, self._n
        i = r.peak_index
        toward = r.peak_position - i  # the sub-bin offset fuse_valid took
        if not veto[i] and not ((toward < 0.0 and veto[i - 1]) or (toward > 0.0 and veto[i + 1])):
            return r  # the choice does not touch a vetoed option
        if veto[i]:
            masked = np.where(veto, -math.inf, c)
            i = best_option(masked, tol=0.0)  # the best allowed; ties nearest the middle
        position = float(i)
        if self.interpolate and 0 < i < n - 1:
            a, b, cc = c.item(i - 1), c.item(i), c.item(i + 1)
            denom = a - 2.0 * b + cc
            if denom != 0.0 and a <= b and cc <= b:  # a local maximum: the parabola applies
                offset = min(max(0.5 * (a - cc) / denom, -0.5), 0.5)
                if not ((offset < 0.0 and veto[i - 1]) or (offset > 0.0 and veto[i + 1])):
                    position = i + offset
        command = self.space.value_at(position) if self.interpolate else self._values.item(i)
        return FusionResult(r.weighted, r.smoothed, i, position, command, c.item(i))

    def fuse_valid(self, votes: NDArray[np.float64], weights: ArrayLike) -> FusionResult:
        """:func:`fuse` of votes known to be valid, without checking them.

        ``votes`` is a (N, K) float64 array of finite votes (what a vote store keeps:
        checked when decoded), ``weights`` N positive weights (N >= 1). Only the weights
        are looked at, as a list: anything but N positive weights with a finite sum (or
        more than 256 behaviors) takes the checked path of :meth:`__call__`, which raises
        on invalid weights. The result has the same bits as :meth:`__call__` would give;
        for non-finite votes it is undefined."""
        w = np.asarray(weights, dtype=np.float64)
        wn = _fast_weights(w) if w.ndim == 1 else None
        if wn is None:
            return self(votes, w)
        return self._run(votes, wn, check=False)

    def _run(self, v: NDArray[np.float64], wn: NDArray[np.float64], *, check: bool) -> FusionResult:
        # _check_finite, _smooth_into and _peak_of, inlined: a call costs as much as a
        # numpy operation on these sizes.
        n, r, kernel = self._n, self._r, self._kernel
        buf = np.empty(n + 2 * r)  # the weighted sum, with r spare slots at each end
        weighted = buf[r : r + n]
        np.matmul(wn, v, out=weighted)
        if check and not math.isfinite(weighted.dot(weighted)):
            _check_finite(weighted)
        if kernel is None:
            smoothed = weighted.copy()
        else:
            if r:
                dst, src = self._edges
                buf[dst] = buf[src]  # "nearest" edges
            smoothed = np.correlate(buf, kernel, "valid")
        # The peak (see _peak_of): the first maximum; any tie lies after it.
        i = int(smoothed.argmax())
        score = smoothed.item(i)
        if i + 1 < n and smoothed.item(i + 1 + int(smoothed[i + 1 :].argmax())) == score:
            i = best_option(smoothed, tol=0.0)  # tied maxima: the one nearest the middle
            score = smoothed.item(i)
        position = float(i)
        if self.interpolate:
            if 0 < i < n - 1:
                a, c = smoothed.item(i - 1), smoothed.item(i + 1)
                denom = a - 2.0 * score + c
                if denom != 0.0:
                    position = i + min(max(0.5 * (a - c) / denom, -0.5), 0.5)
            # CommandSpace.value_at(position), for a position in [0, n - 1]
            if position == n - 1:
                command = self.space.hi
            elif position.is_integer():  # what np.linspace gives for option i
                command = position * self._step + self._lo
            else:
                command = self._lo + self._span * (position / (n - 1))
        else:
            command = self._values.item(i)
        weighted.setflags(write=False)
        smoothed.setflags(write=False)
        return FusionResult(weighted, smoothed, i, position, command, score)


_FUSERS: dict[tuple[int, float, bool], tuple[CommandSpace, Fuser]] = {}


def _fuser(space: CommandSpace, sigma_bins: float, interpolate: bool) -> Fuser:
    """The :class:`Fuser` :func:`fuse` uses for these settings, made once per space object
    (looked up by identity: hashing a dataclass costs more than the product itself)."""
    key = (id(space), sigma_bins, interpolate)
    hit = _FUSERS.get(key)
    if hit is not None and hit[0] is space:
        return hit[1]
    if len(_FUSERS) >= 64:
        _FUSERS.clear()
    fuser = Fuser(space, sigma_bins=sigma_bins, interpolate=interpolate)
    _FUSERS[key] = (space, fuser)  # holding the space keeps its id from being reused
    return fuser


def fuse(
    space: CommandSpace,
    votes: ArrayLike,
    weights: ArrayLike,
    *,
    sigma_bins: float = 1.0,
    interpolate: bool = True,
) -> FusionResult:
    """Run the turn arbiter's fusion: weighted sum -> Gaussian smoothing -> peak.

    ``votes`` is (N, space.n), ``weights`` is (N,) (see :func:`weighted_sum`); ``sigma_bins``
    is the smoothing width in bins (0 disables smoothing). With ``interpolate=True`` (the
    paper's behavior) the command is taken at the parabolic sub-bin peak of the smoothed
    curve; with ``interpolate=False`` it is exactly the value of the best bin. Use this in
    arbiters and to replay recorded votes offline. Raises ValueError on malformed input and
    :class:`NoValidVotes` if no behavior has a positive weight.

    The result's ``weighted`` is exactly :func:`weighted_sum` and ``smoothed`` exactly
    :func:`smooth` of it; an arbiter calling this every cycle can hold a :class:`Fuser`.
    """
    v = np.asarray(votes, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != space.n:
        raise ValueError(
            f"votes shape {v.shape} does not match the command space: expected (N, {space.n})"
        )
    w = np.asarray(weights, dtype=np.float64)
    wn = _fast_weights(w) if w.shape == (v.shape[0],) else None
    selected = v
    if wn is None:  # zero weights, or a malformed weight vector: the checked path
        selected, wn = _select(v, w)
    if not (math.isfinite(sigma_bins) and sigma_bins >= 0.0):
        check_sigma(sigma_bins)  # raises, naming the value (before the cache sees a NaN)
    return _fuser(space, float(sigma_bins), bool(interpolate))._run(selected, wn, check=True)


def best_option(votes: ArrayLike, tol: float = 1e-6) -> int:
    """Index of one behavior's own best option: its highest vote; among options within
    ``tol`` of that, the one nearest the middle of the space (straight ahead on a
    symmetric curvature space), so a behavior indifferent among many options does not
    steer hard to one side."""
    v = np.asarray(votes, dtype=np.float64)
    if v.ndim != 1 or v.size == 0:
        raise ValueError(f"votes must be a non-empty 1-D array, got shape {v.shape}")
    top = np.flatnonzero(v >= v.max() - tol)
    middle = (v.size - 1) / 2
    return int(top[np.argmin(np.abs(top - middle))])
