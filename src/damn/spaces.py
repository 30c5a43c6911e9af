"""Command spaces and vote-shaping helpers for behavior authors.

A DAMN behavior does not send a single command; it sends one vote in [-1, +1] for every
option of a discrete command space (Rosenblatt, "DAMN Arbiters", Turn Arbiter). This module
describes those spaces (:class:`CommandSpace`, :func:`curvature_space`, :func:`speed_space`,
the 2-D :class:`GridSpace` / :func:`grid_space` for arbiters that choose two commands
jointly, e.g. curvature x speed, and :class:`Space`, any number of axes of any registered
kind, :mod:`damn.kinds`) and provides the small numerical tools behaviors use to turn
what they perceive into votes:

* :func:`bump` and :func:`bump2d` -- a smooth preference centered on a desired command (goal
  seeking, road following, teleoperation);
* :func:`clearance_votes` -- votes from per-option distance-to-collision (obstacle avoidance);
* :func:`arc_collision_distances` and :func:`points_to_vehicle_frame` -- the geometry that
  produces those distances for curvature options;
* :func:`clip_votes` -- sanitizing arbitrary arrays into valid votes.

Units: curvature in 1/m (positive turns LEFT, toward +y of the vehicle frame), speed in m/s,
distances in meters, angles in radians. Everything here is pure numpy: no I/O, no asyncio.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

import numpy as np
from numpy.typing import ArrayLike, NDArray

from damn.arcs import arc_collision_distances
from damn.geometry import points_to_vehicle_frame
from damn.kinds import kind_info

__all__ = [
    "KNOWN_KINDS",
    "CommandSpace",
    "GridSpace",
    "Space",
    "arc_collision_distances",
    "bump",
    "bump2d",
    "clearance_votes",
    "clip_votes",
    "curvature_space",
    "grid_space",
    "points_to_vehicle_frame",
    "speed_space",
]

#: The built-in command-space kinds: steering curvature (1/m), speed (m/s), and a camera
#: head's pan and tilt (rad, as in PanTiltCommand). The list is open: a package registers
#: more with :func:`damn.kinds.register_kind`, and :func:`damn.kinds.known_kinds` lists all.
KNOWN_KINDS: Final[frozenset[str]] = frozenset({"curvature", "speed", "pan", "tilt"})


@dataclass(frozen=True, slots=True)
class CommandSpace:
    """A fixed, evenly spaced set of command options that behaviors vote on.

    Use one instance per arbiter (e.g. the turn arbiter's curvatures, the speed arbiter's
    speeds); every behavior voting to that arbiter must send exactly ``n`` votes, vote ``i``
    being for option ``values[i]``. ``kind`` is a registered kind (:mod:`damn.kinds`):
    ``"curvature"`` (``lo``/``hi`` in 1/m), ``"speed"`` (in m/s), ``"pan"``/``"tilt"``
    (rad) or one a package registered. Options run from ``lo`` to ``hi`` inclusive.

    Invariants (checked in ``__post_init__``): ``kind`` is registered, ``lo`` and ``hi`` are
    finite with ``lo < hi``, and ``n >= 2``; so ``step > 0`` and ``values`` is strictly
    increasing with ``values[0] == lo`` and ``values[-1] == hi``.
    """

    kind: str
    lo: float
    hi: float
    n: int

    def __post_init__(self) -> None:
        kind_info(self.kind)  # ValueError naming the registered kinds
        if isinstance(self.n, bool) or not isinstance(self.n, int | np.integer):
            raise ValueError(f"n must be an integer number of options, got {self.n!r}")
        if self.n < 2:
            raise ValueError(f"a command space needs at least 2 options, got n={self.n}")
        if not (math.isfinite(self.lo) and math.isfinite(self.hi)):
            raise ValueError(f"bounds must be finite, got lo={self.lo!r}, hi={self.hi!r}")
        if not self.lo < self.hi:
            raise ValueError(f"lo must be smaller than hi, got lo={self.lo!r}, hi={self.hi!r}")

    @property
    def values(self) -> NDArray[np.float64]:
        """The ``n`` option values, ``np.linspace(lo, hi, n)``, as a new float64 array.

        Use it to evaluate a behavior's preference at every option (``votes = f(space.values)``).
        A fresh array is returned on every access, so callers may modify it freely; the space
        itself stays immutable (and a plain dataclass of four scalars).
        """
        return np.linspace(float(self.lo), float(self.hi), int(self.n), dtype=np.float64)

    @property
    def step(self) -> float:
        """Spacing between adjacent options, ``(hi - lo) / (n - 1)``, in the space's units."""
        return (self.hi - self.lo) / (self.n - 1)

    def index_of(self, value: float) -> float:
        """Fractional option index of ``value``, clipped to ``[0, n - 1]``.

        Use it to place a continuous command (e.g. a desired curvature) on the vote grid;
        values outside ``[lo, hi]`` map to the nearest end. Raises ValueError for NaN.
        """
        v = float(value)
        if math.isnan(v):
            raise ValueError("cannot index a NaN command value")
        idx = (v - self.lo) / self.step
        return float(min(max(idx, 0.0), float(self.n - 1)))

    def value_at(self, fractional_index: float) -> float:
        """Command value at a (possibly fractional) option index, by linear interpolation.

        This is the inverse of :meth:`index_of` and is how a sub-bin peak position becomes the
        command sent to the vehicle. The index is clipped to ``[0, n - 1]`` so the result is
        always inside ``[lo, hi]``; an integral index returns exactly ``values[index]``.
        Raises ValueError for NaN.
        """
        f = float(fractional_index)
        if math.isnan(f):
            raise ValueError("cannot evaluate a NaN option index")
        f = min(max(f, 0.0), float(self.n - 1))
        if f.is_integer():
            i = int(f)
            # Exactly what np.linspace computes for element i (the last one is hi).
            return (
                self.hi if i == self.n - 1 else i * ((self.hi - self.lo) / (self.n - 1)) + self.lo
            )
        # lo + f * step written so that f == n - 1 lands on hi (up to rounding).
        return float(self.lo + (self.hi - self.lo) * (f / (self.n - 1)))

    def nearest_index(self, value: float) -> int:
        """Index of the option closest to ``value`` (clipped into the space; halves round up).

        Use it when a behavior wants to vote for the single option nearest a command.
        """
        return math.floor(self.index_of(value) + 0.5)

    def contains_value(self, value: float) -> bool:
        """True when ``value`` lies in the closed range ``[lo, hi]`` (NaN is never contained).

        Use it to check that a command (e.g. a fused result) is one the vehicle may execute.
        """
        v = float(value)
        return bool(self.lo <= v <= self.hi)


def curvature_space(n: int = 51, max_curvature: float = 0.125) -> CommandSpace:
    """Symmetric steering space of ``n`` curvatures from ``-max_curvature`` to ``+max_curvature``.

    Curvature is 1/turn-radius in 1/m; positive curvature turns left. The defaults (51 options,
    +/-0.125 1/m, i.e. a 0.005 1/m step with 0 as the middle option) reproduce the turn arbiter
    of the paper's Figure 3. Use an odd ``n`` so that driving straight is an option.
    """
    if not (math.isfinite(max_curvature) and max_curvature > 0.0):
        raise ValueError(f"max_curvature must be positive and finite, got {max_curvature!r}")
    return CommandSpace("curvature", -float(max_curvature), float(max_curvature), n)


def speed_space(n: int = 21, max_speed: float = 2.0, min_speed: float = 0.0) -> CommandSpace:
    """Speed space of ``n`` speeds in m/s from ``min_speed`` to ``max_speed`` (inclusive).

    Use it for a speed arbiter; the defaults give 0.0 .. 2.0 m/s in 0.1 m/s steps. Raises
    ValueError unless ``min_speed < max_speed`` (both finite).
    """
    return CommandSpace("speed", float(min_speed), float(max_speed), n)


@dataclass(frozen=True, slots=True)
class GridSpace:
    """A 2-D command space: every pair of options of two 1-D axes ``x`` and ``y``.

    Use it for an arbiter that chooses two commands jointly, e.g. curvature (1/m) x speed
    (m/s), so that behaviors can express couplings such as "turn sharply only when slow".
    Option ``(ix, iy)`` is the command ``(x.values[ix], y.values[iy])``; each axis keeps its
    own units.

    Votes over a grid are an array of shape :attr:`shape` ``== (nx, ny)``, indexed
    ``votes[ix, iy]``. When flattened they are row-major (numpy's "C" order): flat index
    ``ix * ny + iy`` (see :meth:`flat_index`), which is ``votes.reshape(-1)``.

    Invariants (checked in ``__post_init__``): ``x`` and ``y`` are :class:`CommandSpace`
    instances, so each axis has at least 2 options and strictly increasing values.
    """

    x: CommandSpace
    y: CommandSpace

    def __post_init__(self) -> None:
        for name, axis in (("x", self.x), ("y", self.y)):
            if not isinstance(axis, CommandSpace):
                raise ValueError(
                    f"GridSpace axis {name} must be a CommandSpace, got {type(axis).__name__} "
                    f"{axis!r}"
                )

    @property
    def shape(self) -> tuple[int, int]:
        """``(nx, ny)``: the shape of one behavior's vote array over this grid."""
        return (int(self.x.n), int(self.y.n))

    @property
    def n(self) -> int:
        """Total number of options, ``nx * ny`` (the length of one flattened vote array)."""
        return int(self.x.n) * int(self.y.n)

    @property
    def values(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The option values of each axis, ``(x.values, y.values)``: 1-D arrays (nx,), (ny,).

        Fresh arrays on every access (see :attr:`CommandSpace.values`).
        """
        return (self.x.values, self.y.values)

    @property
    def mesh(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The command of every option as two (nx, ny) arrays ``(X, Y)``, ``X[ix, iy] ==
        x.values[ix]`` and ``Y[ix, iy] == y.values[iy]`` (``np.meshgrid(..., indexing="ij")``).

        Use it to evaluate a behavior's preference at every option: ``votes = f(*grid.mesh)``.
        """
        xs, ys = np.meshgrid(self.x.values, self.y.values, indexing="ij")
        return (np.asarray(xs, dtype=np.float64), np.asarray(ys, dtype=np.float64))

    def index_of(self, vx: float, vy: float) -> tuple[float, float]:
        """Fractional option indices ``(ix, iy)`` of the command ``(vx, vy)``, each clipped to
        its axis (see :meth:`CommandSpace.index_of`). Raises ValueError for NaN."""
        return (self.x.index_of(vx), self.y.index_of(vy))

    def value_at(self, fx: float, fy: float) -> tuple[float, float]:
        """Command ``(vx, vy)`` at (possibly fractional) option indices, by linear interpolation
        along each axis; the inverse of :meth:`index_of` (see :meth:`CommandSpace.value_at`).

        This is how a sub-bin 2-D peak becomes the command pair sent to the vehicle; integral
        indices give exactly ``(x.values[fx], y.values[fy])``. Raises ValueError for NaN.
        """
        return (self.x.value_at(fx), self.y.value_at(fy))

    def nearest_index(self, vx: float, vy: float) -> tuple[int, int]:
        """Indices ``(ix, iy)`` of the option closest to ``(vx, vy)`` along each axis (clipped
        into the grid; halves round up). Use it to vote for the single nearest option."""
        return (self.x.nearest_index(vx), self.y.nearest_index(vy))

    def flat_index(self, ix: int, iy: int) -> int:
        """Row-major flat index ``ix * ny + iy`` of option ``(ix, iy)`` in a flattened
        (nx * ny,) vote array. Raises ValueError if the option is outside the grid."""
        nx, ny = self.shape
        if not (0 <= ix < nx and 0 <= iy < ny):
            raise ValueError(f"option ({ix}, {iy}) is outside the {nx}x{ny} grid")
        return int(ix) * ny + int(iy)

    def contains_value(self, vx: float, vy: float) -> bool:
        """True when each component lies in its axis' closed range (NaN is never contained).

        Use it to check that a fused command pair is one the vehicle may execute.
        """
        return self.x.contains_value(vx) and self.y.contains_value(vy)


def grid_space(x: CommandSpace | None = None, y: CommandSpace | None = None) -> GridSpace:
    """2-D command space over the axes ``x`` and ``y``; by default curvature x speed.

    Omitted axes default to :func:`curvature_space` (51 curvatures, +/-0.125 1/m) for ``x``
    and :func:`speed_space` (0.0 .. 2.0 m/s in 21 steps) for ``y``. Raises ValueError if an
    axis is not a :class:`CommandSpace`.
    """
    return GridSpace(curvature_space() if x is None else x, speed_space() if y is None else y)


MAX_AXES: Final[int] = 4
"""The most axes a :class:`Space` may have (the wire allows as many; a fused n-D array
of more than four axes is rarely what a behavior author meant)."""


@dataclass(frozen=True, slots=True)
class Space:
    """A command space of any number of axes: every combination of their options.

    The axes are 1-D :class:`CommandSpace` s of distinct registered kinds (a command names
    its values by kind: ``{"heading": 0.3, "speed": 1.2}``). Votes over a space are an
    array of shape :attr:`shape`, indexed ``votes[i0, i1, ...]``; flattened row-major
    (numpy's "C" order), as they travel in :class:`~damn.messages.Votes`. A 1-D space is
    one axis, a :class:`GridSpace` is the 2-D case (``Space.of(grid)``).

    Invariants (checked in ``__post_init__``): 1 to :data:`MAX_AXES` axes, each a
    CommandSpace, no kind twice.
    """

    axes: tuple[CommandSpace, ...]

    def __post_init__(self) -> None:
        if not isinstance(self.axes, tuple):
            object.__setattr__(self, "axes", tuple(self.axes))
        if not 1 <= len(self.axes) <= MAX_AXES:
            raise ValueError(f"a space has 1 to {MAX_AXES} axes, got {len(self.axes)}")
        for i, axis in enumerate(self.axes):
            if not isinstance(axis, CommandSpace):
                raise ValueError(f"axis {i} must be a CommandSpace, got {axis!r}")
        kinds = [a.kind for a in self.axes]
        twice = sorted({k for k in kinds if kinds.count(k) > 1})
        if twice:
            raise ValueError(f"a space names each kind once; {twice[0]!r} is on two axes")

    @classmethod
    def of(cls, value: object) -> Space:
        """A Space from a Space, a CommandSpace (one axis), a GridSpace (x, y), or a list
        of axes, each a CommandSpace or a table ``{kind, lo, hi, n}`` (a deployment's
        ``space = [{kind = "heading", lo = -3.14, hi = 3.14, n = 72}, ...]``)."""
        if isinstance(value, Space):
            return value
        if isinstance(value, CommandSpace):
            return cls((value,))
        if isinstance(value, GridSpace):
            return cls((value.x, value.y))
        if isinstance(value, list | tuple):
            axes: list[CommandSpace] = []
            for i, a in enumerate(value):
                if isinstance(a, CommandSpace):
                    axes.append(a)
                elif isinstance(a, dict):
                    extra = set(a) - {"kind", "lo", "hi", "n"}
                    if extra or not {"kind", "lo", "hi", "n"} <= set(a):
                        raise ValueError(
                            f"space[{i}] needs exactly kind, lo, hi and n, got {sorted(a)}"
                        )
                    axes.append(
                        CommandSpace(str(a["kind"]), float(a["lo"]), float(a["hi"]), a["n"])
                    )
                else:
                    raise ValueError(f"space[{i}] must be a CommandSpace or a table, got {a!r}")
            return cls(tuple(axes))
        raise ValueError(f"not a command space: {value!r}")

    @property
    def shape(self) -> tuple[int, ...]:
        """The shape of one behavior's vote array over this space: each axis' ``n``."""
        return tuple(int(a.n) for a in self.axes)

    @property
    def n(self) -> int:
        """Total number of options (the length of one flattened vote array)."""
        return math.prod(self.shape)

    @property
    def kinds(self) -> tuple[str, ...]:
        """Each axis' kind, in axis order (the keys of a command's values)."""
        return tuple(a.kind for a in self.axes)

    @property
    def mesh(self) -> tuple[NDArray[np.float64], ...]:
        """The command of every option, one array of :attr:`shape` per axis
        (``np.meshgrid(..., indexing="ij")``): ``votes = f(*space.mesh)``."""
        grids = np.meshgrid(*(a.values for a in self.axes), indexing="ij")
        return tuple(np.asarray(g, dtype=np.float64) for g in grids)

    def value_at(self, *position: float) -> tuple[float, ...]:
        """The command at (possibly fractional) indices, one per axis, each clipped to
        its axis (see :meth:`CommandSpace.value_at`)."""
        if len(position) != len(self.axes):
            raise ValueError(f"{len(position)} indices for a {len(self.axes)}-axis space")
        return tuple(a.value_at(f) for a, f in zip(self.axes, position, strict=True))

    def nearest_index(self, *values: float) -> tuple[int, ...]:
        """The indices of the option nearest ``values`` (one per axis, clipped)."""
        if len(values) != len(self.axes):
            raise ValueError(f"{len(values)} values for a {len(self.axes)}-axis space")
        return tuple(a.nearest_index(v) for a, v in zip(self.axes, values, strict=True))

    def contains_value(self, *values: float) -> bool:
        """True when each value lies in its axis' closed range (NaN never does)."""
        return len(values) == len(self.axes) and all(
            a.contains_value(v) for a, v in zip(self.axes, values, strict=True)
        )

    def __str__(self) -> str:
        return " x ".join(f"{a.kind}[{a.lo:g}, {a.hi:g}]/{a.n}" for a in self.axes)


def bump(space: CommandSpace, desired: float, width: float) -> NDArray[np.float64]:
    """Gaussian-shaped votes favoring ``desired``: ``2*exp(-(v - desired)^2 / (2*width^2)) - 1``.

    The vote is +1 at ``desired`` and falls smoothly toward -1 away from it; ``width`` (same
    units as the space, e.g. 1/m) sets how tolerant the behavior is. This is the vote shape of
    the paper's Figure 3 (a, b). ``desired`` may lie outside the space. Returns ``space.n``
    votes in [-1, +1]; raises ValueError for a non-positive or non-finite width or a
    non-finite ``desired``.
    """
    if not (math.isfinite(width) and width > 0.0):
        raise ValueError(f"width must be positive and finite, got {width!r}")
    if not math.isfinite(desired):
        raise ValueError(f"desired must be finite, got {desired!r}")
    d = space.values - float(desired)
    votes = 2.0 * np.exp(-(d * d) / (2.0 * float(width) ** 2)) - 1.0
    # exp(...) is in [0, 1], so votes are in [-1, 1] already; clip guards rounding only.
    return np.clip(votes, -1.0, 1.0).astype(np.float64, copy=False)


def _finite_pair(name: str, pair: tuple[float, float]) -> tuple[float, float]:
    """``pair`` as two finite floats; ValueError naming ``name`` otherwise."""
    try:
        a, b = (float(v) for v in pair)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a pair of numbers (x, y), got {pair!r}") from None
    if not (math.isfinite(a) and math.isfinite(b)):
        raise ValueError(f"{name} must be finite, got {pair!r}")
    return a, b


def bump2d(
    grid: GridSpace, desired: tuple[float, float], width: tuple[float, float]
) -> NDArray[np.float64]:
    """2-D Gaussian votes favoring the command pair ``desired = (vx, vy)``.

    The vote at option ``(ix, iy)`` is ``2*exp(-(dx^2 / (2*wx^2) + dy^2 / (2*wy^2))) - 1``
    with ``dx = x.values[ix] - vx``, ``dy = y.values[iy] - vy`` and ``width = (wx, wy)``, each
    in its axis' units -- the product of two 1-D Gaussians, i.e. an axis-aligned elliptical
    preference. It is +1 at ``desired`` and falls toward -1 away from it; on a row or column
    through ``desired`` it equals :func:`bump` of that axis exactly. ``desired`` may lie
    outside the grid. Returns (nx, ny) votes in [-1, +1]; raises ValueError for non-positive
    or non-finite widths or a non-finite ``desired``.
    """
    wx, wy = _finite_pair("width", width)
    if not (wx > 0.0 and wy > 0.0):
        raise ValueError(f"width must be positive and finite, got {width!r}")
    vx, vy = _finite_pair("desired", desired)
    dx = grid.x.values - vx
    dy = grid.y.values - vy
    # Same expression as bump() per axis, so a zero offset on one axis reproduces bump().
    ex = (dx * dx) / (2.0 * wx**2)  # (nx,), dimensionless
    ey = (dy * dy) / (2.0 * wy**2)  # (ny,), dimensionless
    votes = 2.0 * np.exp(-(ex[:, None] + ey[None, :])) - 1.0
    # exp(...) is in [0, 1], so votes are in [-1, 1] already; clip guards rounding only.
    return np.clip(votes, -1.0, 1.0).astype(np.float64, copy=False)


def clip_votes(a: ArrayLike) -> NDArray[np.float64]:
    """Return ``a`` as float64 votes clipped into [-1, +1], with NaN mapped to -1.

    Use it on anything computed by a behavior before sending it to an arbiter. NaN is treated
    as "no information, assume the worst" and becomes a vote of -1 (against); +inf becomes
    +1 and -inf becomes -1. The input is not modified; any shape is accepted.
    """
    arr = np.array(a, dtype=np.float64, copy=True)
    arr[np.isnan(arr)] = -1.0
    return np.clip(arr, -1.0, 1.0)


def clearance_votes(
    distances: ArrayLike, *, stop_distance: float, safe_distance: float
) -> NDArray[np.float64]:
    """Votes from per-option free distance (m): -1 at or below ``stop_distance``, +1 at or
    beyond ``safe_distance``, linear in between.

    Use it in an obstacle-avoidance behavior, typically with the output of
    :func:`arc_collision_distances`. NaN distances are treated as blocked (-1); +inf as free.
    Requires ``0 <= stop_distance < safe_distance`` (finite), otherwise ValueError.
    """
    if not (math.isfinite(stop_distance) and math.isfinite(safe_distance)):
        raise ValueError(
            f"stop_distance and safe_distance must be finite, got {stop_distance!r}, "
            f"{safe_distance!r}"
        )
    if stop_distance < 0.0:
        raise ValueError(f"stop_distance must be >= 0 m, got {stop_distance!r}")
    if not stop_distance < safe_distance:
        raise ValueError(
            f"stop_distance ({stop_distance!r} m) must be smaller than "
            f"safe_distance ({safe_distance!r} m)"
        )
    d = np.asarray(distances, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        frac = (d - stop_distance) / (safe_distance - stop_distance)
    # frac in [0, 1] maps linearly onto [-1, +1]; outside is clipped; NaN -> -1 (blocked).
    return clip_votes(2.0 * frac - 1.0)
