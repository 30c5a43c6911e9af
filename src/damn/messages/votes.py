"""Votes: what behaviors send to arbiters (any space, the built-in spaces, ground
regions, world utilities). Layer 2; see :mod:`damn.messages`.
"""

from __future__ import annotations

from typing import Literal

import msgspec
import numpy as np
from numpy.typing import NDArray

from damn.messages.parts import SpaceSpec, VoteHeader
from damn.wire import (
    Message,
    WireError,
    check_array,
    check_finite,
    check_mask,
    check_unit_range,
    check_unit_votes,
    unpack_f32,
)

# --------------------------------------------------------------------------- any space


MAX_OPTIONS = 1_000_000
"""The most options (the product of the axes' ``n``) one Votes or GridVotes may have."""


class Votes(Message, frozen=True, kw_only=True):
    """Votes in [-1, +1] for every option of a command space of any number of axes.

    ``axes`` are the space's axes in order (distinct kinds); ``votes`` holds one float32
    per option, row-major: the vote for option ``(i0, i1, ...)`` is at flat index
    ``((i0 * axes[1].n) + i1) * axes[2].n + ...`` (numpy's "C" order). One axis is a 1-D
    space (``TurnVotes`` is ``Votes`` with one ``curvature`` axis); two are a grid
    (``GridVotes`` is ``Votes`` with axes ``[x, y]``).
    """

    header: VoteHeader
    axes: list[SpaceSpec]
    votes: bytes
    veto: bytes = b""  # the options forbidden, a bit per option, row-major (as TurnVotes.veto)

    def check(self) -> None:
        self.header.check()
        if not 1 <= len(self.axes) <= 8:
            raise WireError("schema", f"Votes needs 1 to 8 axes, got {len(self.axes)}")
        kinds = [a.kind for a in self.axes]
        if len(set(kinds)) != len(kinds):
            raise WireError("schema", f"Votes names a kind on two axes: {kinds}")
        n = 1
        for a in self.axes:
            a.check()
            n *= a.n
        if n > MAX_OPTIONS:
            raise WireError("range", f"the axes hold {n} options, at most {MAX_OPTIONS}")
        check_unit_votes("votes", self.votes, n)
        check_mask("veto", self.veto, n)

    @property
    def shape(self) -> tuple[int, ...]:
        """The vote array's shape: each axis' ``n``."""
        return tuple(a.n for a in self.axes)

    def array(self) -> NDArray[np.float64]:
        """The votes as a float64 array of :attr:`shape`."""
        return unpack_f32(self.votes).reshape(self.shape)


# --------------------------------------------------------------------------- votes


_BUILTIN_KINDS = frozenset({"curvature", "speed", "pan", "tilt"})


def _builtin_kind(space: SpaceSpec) -> None:
    """TurnVotes and SpeedVotes are over the built-in kinds only (as they always were on
    the wire); a space of any other kind travels as :class:`Votes`."""
    if space.kind not in _BUILTIN_KINDS:
        raise WireError(
            "schema", f"space.kind {space.kind!r} is not built in: send Votes for a new kind"
        )


class TurnVotes(Message, frozen=True, kw_only=True):
    """Votes in [-1, +1] for each curvature option of ``space`` (float32 bytes), and the
    options the behavior forbids (``veto``: a bit per option, :func:`~damn.wire.pack_mask`;
    empty: none). An arbiter never chooses a vetoed option, whatever the weights."""

    header: VoteHeader
    space: SpaceSpec
    votes: bytes
    veto: bytes = b""

    def check(self) -> None:
        self.header.check()
        _builtin_kind(self.space)
        self.space.check()
        check_unit_votes("votes", self.votes, self.space.n)
        check_mask("veto", self.veto, self.space.n)

    def array(self) -> NDArray[np.float64]:
        """The votes as a float64 array of length ``space.n``."""
        return unpack_f32(self.votes)


class SpeedVotes(Message, frozen=True, kw_only=True):
    """A speed behavior's vote: the highest speed it accepts, and/or votes over bins.

    ``max_speed`` (m/s) feeds the min-of-max rule; ``votes`` over ``space``
    feed the vote-over-bins mode. At least one of the two must be present. A
    negative ``max_speed`` asks to reverse at least that fast; an arbiter clips
    the minimum to its own ``[min_speed, max_speed]``, so one without reverse
    (``min_speed`` 0, the default) stops instead.
    """

    header: VoteHeader
    max_speed: float | None = None
    space: SpaceSpec | None = None
    votes: bytes = b""

    def check(self) -> None:
        self.header.check()
        if self.max_speed is None and self.space is None:
            raise WireError("schema", "SpeedVotes needs max_speed or space+votes")
        if self.max_speed is not None:
            check_finite("max_speed", self.max_speed)
        if self.space is not None:
            _builtin_kind(self.space)
            self.space.check()
            check_unit_votes("votes", self.votes, self.space.n)
        elif self.votes:
            raise WireError("schema", "votes given without a space")


MAX_GRID_OPTIONS = MAX_OPTIONS
"""The most options (``x.n * y.n``) a GridVotes may have."""


class GridVotes(Message, frozen=True, kw_only=True):
    """Votes in [-1, +1] for every option of a 2-D command space ``x`` by ``y``.

    ``votes`` holds ``x.n * y.n`` float32 values, row-major: the vote for the
    option (``x`` value ``ix``, ``y`` value ``iy``) is at index ``ix * y.n + iy``
    (e.g. curvature by speed, for an arbiter that chooses both jointly).
    """

    header: VoteHeader
    x: SpaceSpec
    y: SpaceSpec
    votes: bytes
    veto: bytes = b""  # the options forbidden, a bit per option, row-major (as TurnVotes.veto)

    def check(self) -> None:
        self.header.check()
        self.x.check()
        self.y.check()
        n = self.x.n * self.y.n
        if n > MAX_GRID_OPTIONS:
            raise WireError("range", f"x.n * y.n must be <= {MAX_GRID_OPTIONS}, got {n}")
        check_unit_votes("votes", self.votes, n)
        check_mask("veto", self.veto, n)

    def array(self) -> NDArray[np.float64]:
        """The votes as a float64 array of shape ``(x.n, y.n)``."""
        return unpack_f32(self.votes).reshape(self.x.n, self.y.n)


class Region(msgspec.Struct, frozen=True, kw_only=True):
    """A world-frame ground polygon (float32 x,y pairs, m) with a vote in [-1, +1]."""

    points: bytes
    value: float


MAX_REGIONS = 1024
"""Most regions in one RegionVotes (more: refused, ``length``)."""
MAX_REGION_POINTS = 4096
"""Most vertices in one RegionVotes, all regions together (more: refused, ``length``)."""


class RegionVotes(Message, frozen=True, kw_only=True):
    """Field-of-regard votes: where on the ground a camera should (not) look.

    A behavior's new RegionVotes replaces all its previous regions; at most
    :data:`MAX_REGIONS` regions and :data:`MAX_REGION_POINTS` vertices in all.
    """

    header: VoteHeader
    regions: list[Region]

    def check(self) -> None:
        self.header.check()
        if len(self.regions) > MAX_REGIONS:
            raise WireError("length", f"{len(self.regions)} regions, at most {MAX_REGIONS}")
        total = sum(len(r.points) for r in self.regions) // 8
        if total > MAX_REGION_POINTS:
            raise WireError("length", f"{total} vertices in all, at most {MAX_REGION_POINTS}")
        for i, r in enumerate(self.regions):
            pts = check_array(f"regions[{i}].points", r.points)
            if pts.size < 6 or pts.size % 2:
                raise WireError("length", f"regions[{i}] needs >= 3 (x, y) points")
            check_finite(f"regions[{i}].value", r.value)
            if not -1.0 <= r.value <= 1.0:
                raise WireError("range", f"regions[{i}].value {r.value} outside [-1, +1]")


MAX_UTILITY_ELEMENTS = 20_000
"""Most elements in one UtilityVotes (more: refused, ``length``)."""


class UtilityVotes(Message, frozen=True, kw_only=True):
    """Path-arbiter votes: utility of world locations, with position uncertainty.

    Element ``i`` is at (``x[i]``, ``y[i]``) (world frame, m), of extent
    ``radius`` (m), utility ``utility[i]`` in [-1, +1], and a Gaussian position
    uncertainty of standard deviation ``sigma[i]`` (m): its utility field is a
    Gaussian of variance ``radius**2 + sigma[i]**2``. All four arrays are
    float32 bytes of equal length, at most :data:`MAX_UTILITY_ELEMENTS`.
    ``kind`` says how an element counts along a trajectory: ``"event"`` once,
    at the trajectory's closest approach (an obstacle hit, the goal reached),
    ``"path"`` per metre driven near it (a road). A new vote replaces all of
    the behavior's previous elements.
    """

    header: VoteHeader
    x: bytes
    y: bytes
    utility: bytes
    sigma: bytes
    radius: float = 0.5
    kind: Literal["event", "path"] = "event"

    def check(self) -> None:
        self.header.check()
        n = len(self.x) // 4
        if n > MAX_UTILITY_ELEMENTS:
            raise WireError("length", f"{n} elements, at most {MAX_UTILITY_ELEMENTS}")
        check_array("x", self.x, n)
        check_array("y", self.y, n)
        check_unit_range("utility", check_array("utility", self.utility, n))
        s = check_array("sigma", self.sigma, n)
        if s.size and s.min() < 0:
            raise WireError("range", "sigma must be >= 0")
        check_finite("radius", self.radius)
        if self.radius <= 0:
            raise WireError("range", f"radius must be > 0, got {self.radius}")
