"""What a person reads at a glance, as plain geometry (layer 6, numpy only).

Shared by the live view (:mod:`damn.operator.view`, which turns it into
Foxglove scene entities) and the pictures of a run (:mod:`damn.operator.plot`):

- :func:`arc` — the path of a curvature option ahead of the vehicle;
- :func:`vote_color` — a vote in [-1, +1] as a color (red against, grey
  indifferent, green for);
- :func:`scan_world` — a scan's returns in the world frame;
- :func:`footprint_world` — a camera head's footprint on the ground;
- :func:`contributions` — each behavior's share of the chosen option
  (``BehaviorEntry.contribution`` where the arbiter set it, else its
  normalized weight times its own vote at the chosen bin, as the protocol
  defines it);
- :func:`vote_curves` — one arbiter cycle as plot-ready arrays;
- :class:`Trajectory` — the vehicle's path, bounded.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any

import numpy as np
from numpy.typing import NDArray

from damn.camera import HeadModel
from damn.geometry import scan_points
from damn.messages import ArbiterReport, HeadState, Pose2D, RangeScan, unpack_f32

__all__ = [
    "Trajectory",
    "arc",
    "contributions",
    "footprint_world",
    "options",
    "scan_world",
    "to_world",
    "vote_color",
    "vote_curves",
]


def to_world(points: NDArray[np.float64], pose: Pose2D) -> NDArray[np.float64]:
    """Vehicle-frame points (N, 2) in the world frame of ``pose``."""
    c, s = math.cos(pose.theta), math.sin(pose.theta)
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    return np.column_stack((pose.x + c * p[:, 0] - s * p[:, 1], pose.y + s * p[:, 0] + c * p[:, 1]))


def arc(curvature: float, length: float, n: int = 16) -> NDArray[np.float64]:
    """``n`` points (vehicle frame) along the arc of ``curvature`` (1/m, + left) from the
    vehicle, ``length`` metres long; negative lengths go backwards."""
    s = np.linspace(0.0, length, n)
    if abs(curvature) < 1e-9:
        return np.column_stack((s, np.zeros_like(s)))
    r = 1.0 / curvature
    return np.column_stack((r * np.sin(s / r), r * (1.0 - np.cos(s / r))))


def vote_color(v: float, alpha: float = 1.0) -> tuple[float, float, float, float]:
    """A vote as RGBA in [0, 1]: -1 red, 0 grey, +1 green (NaN: grey)."""
    if not math.isfinite(v):
        v = 0.0
    v = max(-1.0, min(1.0, v))
    grey = 0.6
    if v >= 0:
        return (grey * (1 - v), grey + (0.8 - grey) * v, grey * (1 - v), alpha)
    a = -v
    return (grey + (0.85 - grey) * a, grey * (1 - a), grey * (1 - a), alpha)


def scan_world(scan: RangeScan) -> NDArray[np.float64]:
    """The returns of ``scan`` (N, 2) in the world frame of its pose."""
    p = scan.pose
    return scan_points(
        unpack_f32(scan.ranges),
        scan.angle_min,
        scan.angle_increment,
        scan.max_range,
        origin=(p.x, p.y, p.theta),
    )


def footprint_world(model: HeadModel, head: HeadState, pose: Pose2D) -> NDArray[np.float64]:
    """The camera's footprint (N, 2) on the ground, world frame, at ``pose``."""
    return to_world(model.footprint(head.pan, head.tilt, samples=4), pose)


def options(report: ArbiterReport) -> NDArray[np.float64]:
    """The option values of a 1-D report's space (empty without one)."""
    sp = report.space
    if sp is None:
        return np.zeros(0)
    return np.linspace(sp.lo, sp.hi, sp.n)


def contributions(report: ArbiterReport) -> dict[str, float]:
    """Each counted behavior's share of the chosen option's fused score.

    The arbiter's own ``contribution`` when it set one; otherwise (the turn and
    speed cores) weight / sum of valid weights x the behavior's vote at the
    chosen bin (the protocol's definition; before smoothing). Empty when the
    cycle chose nothing or the votes were not reported.
    """
    valid = [b for b in report.behaviors if b.status == "valid"]
    if any(b.contribution is not None for b in valid):
        return {b.name: float(b.contribution) for b in valid if b.contribution is not None}
    total = sum(b.weight for b in valid)
    k = report.chosen_bin
    if k < 0 or total <= 0:
        return {}
    out = {}
    for b in valid:
        if b.votes:
            v = unpack_f32(b.votes)
            if k < v.size:
                out[b.name] = float(b.weight / total * v[k])
    return out


def vote_curves(report: ArbiterReport) -> dict[str, Any]:
    """One cycle as plot-ready arrays: the options, each behavior's votes, the fused curves.

    ``{"arbiter", "seq", "stamp_ns", "status", "mode", "options", "weighted",
    "smoothed", "command", "chosen_bin", "votes": {name: [...]}, "weights":
    {name: w}, "status_of": {name: status}, "max_speed": {name: v},
    "contribution": {name: c}}`` (arrays as lists of floats; empty when absent).
    """
    return {
        "arbiter": report.arbiter,
        "seq": report.seq,
        "stamp_ns": report.stamp_ns,
        "status": report.status,
        "mode": report.mode,
        "options": [float(x) for x in options(report)],
        "weighted": [float(x) for x in unpack_f32(report.weighted)],
        "smoothed": [float(x) for x in unpack_f32(report.smoothed)],
        "command": report.command,
        "chosen_bin": report.chosen_bin,
        "votes": {
            b.name: [float(x) for x in unpack_f32(b.votes)] for b in report.behaviors if b.votes
        },
        "weights": {b.name: b.weight for b in report.behaviors},
        "status_of": {b.name: b.status for b in report.behaviors},
        "max_speed": {b.name: b.max_speed for b in report.behaviors if b.max_speed is not None},
        "contribution": contributions(report),
    }


class Trajectory:
    """The vehicle's path: a point every ``spacing_m`` at most, the last ``max_points``."""

    def __init__(self, spacing_m: float = 0.05, max_points: int = 20_000) -> None:
        self.spacing_m = spacing_m
        self.points: deque[tuple[float, float]] = deque(maxlen=max_points)

    def add(self, pose: Pose2D) -> bool:
        """Add a pose; True when it was far enough from the last point to be kept."""
        if self.points:
            x, y = self.points[-1]
            if math.hypot(pose.x - x, pose.y - y) < self.spacing_m:
                return False
        self.points.append((pose.x, pose.y))
        return True
