"""The parts every vote is made of: a pose, the vote header, a command-space axis.

Layer 2; see :mod:`damn.messages`.
"""

from __future__ import annotations

import math
from typing import Any

import msgspec

from damn.kinds import check_kind_name
from damn.wire import (
    WireError,
    check_finite,
)

# --------------------------------------------------------------------------- parts


class Pose2D(msgspec.Struct, frozen=True, kw_only=True):
    """A planar pose: position (m) and heading (rad, CCW from +x) in ``frame``."""

    x: float
    y: float
    theta: float
    frame: str = "odom"

    def check(self) -> None:
        check_finite("pose", self.x, self.y, self.theta)


class VoteHeader(msgspec.Struct, frozen=True, kw_only=True):
    """Carried by every vote: who, which, when, for which pose, and for how long.

    ``stamp_ns`` is when the vote was computed; ``pose`` is the vehicle pose it
    was computed for; the vote is obsolete ``ttl_s`` seconds after ``stamp_ns``.
    """

    source: str
    seq: int
    stamp_ns: int
    pose: Pose2D
    ttl_s: float = 1.0
    instance: str = ""  # which process sent it ("host:pid"); tells two same-name senders apart

    def check(self) -> None:
        if not self.source:
            raise WireError("schema", "header.source is empty")
        if not math.isfinite(self.ttl_s):
            raise WireError("nonfinite", f"header.ttl_s is {self.ttl_s}")
        if self.ttl_s <= 0:
            raise WireError("range", f"header.ttl_s must be > 0, got {self.ttl_s}")
        p = self.pose
        if not (math.isfinite(p.x) and math.isfinite(p.y) and math.isfinite(p.theta)):
            raise WireError("nonfinite", f"pose is ({p.x}, {p.y}, {p.theta})")


class SpaceSpec(msgspec.Struct, frozen=True, kw_only=True):
    """One axis of a discretized command space: ``n`` options evenly spaced from ``lo``
    to ``hi``.

    ``kind`` names what the options are: ``"curvature"`` (1/m, positive turns left),
    ``"speed"`` (m/s), ``"pan"`` / ``"tilt"`` (rad, as in :class:`PanTiltCommand`), or a
    kind a package registered (:mod:`damn.kinds`). The wire checks only that it is a
    well-formed name, so any receiver decodes it; an arbiter counts votes over its own
    axes only.
    """

    kind: str
    lo: float
    hi: float
    n: int

    def check(self) -> None:
        try:
            check_kind_name(self.kind)
        except ValueError as e:
            raise WireError("schema", str(e)) from None
        check_finite("space", self.lo, self.hi)
        if not self.lo < self.hi:
            raise WireError("range", f"space.lo {self.lo} must be < space.hi {self.hi}")
        if not 2 <= self.n <= 100_000:
            raise WireError("range", f"space.n must be in [2, 100000], got {self.n}")


def space_spec(space: Any) -> SpaceSpec:
    """The wire description of a 1-D command space (a :class:`damn.spaces.CommandSpace`)."""
    return SpaceSpec(kind=space.kind, lo=space.lo, hi=space.hi, n=space.n)


def axes_of(space: Any) -> list[SpaceSpec]:
    """The wire axes of a :class:`damn.spaces.Space` (or anything with ``axes``)."""
    return [space_spec(a) for a in space.axes]
