"""Goal seeking: vote for the arc that points at a goal position (pure pursuit).

Also home of the small geometry helpers the other steering behaviors share:
:func:`pursuit_curvature` (pure pursuit toward a world point), :func:`wrap_angle`,
:func:`parse_point` and :func:`default_bump_width`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from damn import CommandSpace, Inputs, TurnBehavior, bump
from damn.geometry import wrap_angle
from damn.messages import Pose2D, VehicleState

#: Default bump width as a fraction of the space's ``max_curvature`` (see ``width`` params).
BUMP_WIDTH_FRACTION = 0.25


def pursuit_curvature(pose: Pose2D, tx: float, ty: float, lookahead: float | None = None) -> float:
    """Pure-pursuit curvature (1/m, positive left) from ``pose`` toward world point (tx, ty).

    ``k = 2 sin(alpha) / L`` where ``alpha`` is the bearing of the target in the vehicle frame
    (rad) and ``L`` the distance to it (m), or ``min(distance, lookahead)`` when ``lookahead``
    is given. A target more than 90 degrees off the heading (behind) gets ``k = ±2 / L`` --
    the hardest turn pure pursuit asks for at 90 degrees -- toward its side (left when
    exactly behind), so the vehicle turns around instead of driving away. The result is not
    clipped; callers clip it into their command space. A target at the pose gives 0.
    """
    dx = tx - pose.x
    dy = ty - pose.y
    dist = math.hypot(dx, dy)
    if dist < 1e-9:
        return 0.0
    length = dist if lookahead is None else min(dist, lookahead)
    alpha = wrap_angle(math.atan2(dy, dx) - pose.theta)
    if abs(alpha) > 0.5 * math.pi:
        return math.copysign(2.0 / length, alpha)
    return 2.0 * math.sin(alpha) / length


def clip_to_space(space: CommandSpace, value: float) -> float:
    """``value`` clipped into ``[space.lo, space.hi]``."""
    return min(max(value, space.lo), space.hi)


def default_bump_width(space: CommandSpace, width: float | None) -> float:
    """``width`` (1/m) if given, else ``BUMP_WIDTH_FRACTION`` of the space's half range.

    With the demo space (±0.5 1/m) the default is 0.125 1/m: the vote is +1 on the desired
    arc, about +0.2 one width away and -0.7 two widths away, broad enough that the arbiter
    can trade a little goal progress for clearance from an obstacle-avoidance behavior.
    """
    w = BUMP_WIDTH_FRACTION * 0.5 * (space.hi - space.lo) if width is None else float(width)
    if not (math.isfinite(w) and w > 0.0):
        raise ValueError(f"bump width must be positive and finite (1/m), got {width!r}")
    return w


def parse_point(value: Sequence[float], what: str) -> tuple[float, float]:
    """A JSON-ish ``[x, y]`` (m) as a float pair; ValueError naming ``what`` otherwise."""
    try:
        x, y = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be [x, y] in meters, got {value!r}") from None
    if not (math.isfinite(x) and math.isfinite(y)):
        raise ValueError(f"{what} must be finite, got {value!r}")
    return x, y


def positive(value: float, what: str) -> float:
    """``value`` as a float if it is finite and > 0, else ValueError naming ``what``."""
    v = float(value)
    if not (math.isfinite(v) and v > 0.0):
        raise ValueError(f"{what} must be positive and finite, got {value!r}")
    return v


def ordered(near: float, far: float, names: tuple[str, str]) -> tuple[float, float]:
    """``(near, far)`` as floats if ``0 <= near < far`` (both finite, m), else ValueError
    naming both parameters."""
    if not (math.isfinite(near) and math.isfinite(far) and 0.0 <= near < far):
        raise ValueError(f"need 0 <= {names[0]} < {names[1]} (m), got {near!r}, {far!r}")
    return float(near), float(far)


def goal_from(goal: Sequence[float] | None, scenario: str | None) -> tuple[float, float]:
    """The goal (m, world frame): ``goal`` if given, else the goal of ``scenario``."""
    if goal is not None:
        return parse_point(goal, "goal")
    if scenario is not None:
        from damn.sim import load_scenario

        gx, gy = load_scenario(scenario).goal
        return float(gx), float(gy)
    raise ValueError("give goal [x, y] (m) or a scenario name/path to take the goal from")


class SeekGoal(TurnBehavior):
    """Votes for the curvature that points the vehicle at a goal (pure pursuit).

    Desired curvature ``k = 2 sin(alpha) / L`` with ``alpha`` the goal bearing in the vehicle
    frame and ``L = min(distance to goal, lookahead)``; a goal behind the vehicle asks for
    ``±2/L`` (turn around toward its side). ``k`` is clipped into the turn space and the
    votes are a Gaussian bump around it (:func:`damn.bump`). Votes None until the vehicle
    state arrives, and None once within ``arrive_radius`` of the goal (nothing to seek).

    Params:
        goal: ``[x, y]`` goal position, world frame (m). Or ``scenario``.
        scenario: bundled scenario name or TOML path whose goal to use when ``goal`` is None.
        lookahead: cap on ``L`` (m), default 4.0; smaller turns harder toward the goal.
        width: bump width (1/m); default ``0.25 * max_curvature`` (0.125 1/m for ±0.5).
        arrive_radius: go silent within this distance of the goal (m), default 0.3.
        bins, max_curvature, rate_hz (default 10 Hz), ttl_s, ... : see TurnBehavior.
    """

    def __init__(
        self,
        name: str,
        *,
        goal: Sequence[float] | None = None,
        scenario: str | None = None,
        lookahead: float = 4.0,
        width: float | None = None,
        arrive_radius: float = 0.3,
        **kwargs: Any,
    ) -> None:
        super().__init__(name, **kwargs)
        self.goal = goal_from(goal, scenario)
        self.lookahead = positive(lookahead, "lookahead")
        self.width = default_bump_width(self.space, width)
        self.arrive_radius = float(arrive_radius)

    def desired_curvature(self, pose: Pose2D) -> float | None:
        """The clipped pure-pursuit curvature (1/m) toward the goal, None when arrived."""
        gx, gy = self.goal
        if math.hypot(gx - pose.x, gy - pose.y) <= self.arrive_radius:
            return None
        return clip_to_space(self.space, pursuit_curvature(pose, gx, gy, self.lookahead))

    def vote(self, inputs: Inputs) -> NDArray[np.float64] | None:
        state = inputs.get("state")
        if not isinstance(state, VehicleState):
            return None
        k = self.desired_curvature(state.pose)
        if k is None:
            return None
        return bump(self.space, k, self.width)
