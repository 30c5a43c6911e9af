"""Scripted behaviors: fixed vote shapes and route advisors, for tests, benchmarks and experiments.

``Bump`` votes a Gaussian bump around ``desired`` curvature. Knobs make it
misbehave on purpose: go silent (alive but no votes) after ``silent_after_s``,
claim a vote pose offset by ``pose_offset_m``, or stamp votes
``stamp_offset_s`` into the future.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from behaviors.seek_goal import SeekGoal
from damn import Inputs, SpeedBehavior, TurnBehavior, bump
from damn.clock import NS
from damn.messages import Pose2D


class Bump(TurnBehavior):
    """Votes ``2*exp(-(k - desired)^2 / (2 width^2)) - 1`` over curvature."""

    def __init__(
        self,
        name: str,
        *,
        desired: float = 0.0,
        width: float = 0.055,
        silent_after_s: float | None = None,
        pose_offset_m: float = 0.0,
        stamp_offset_s: float = 0.0,
        **kwargs: Any,
    ) -> None:
        super().__init__(name, **kwargs)
        self.desired = desired
        self.width = width
        self.silent_after_s = silent_after_s
        self.pose_offset_m = pose_offset_m
        self.stamp_offset_s = stamp_offset_s
        self._votes = bump(self.space, desired, width)

    def vote(self, inputs: Inputs) -> NDArray[np.float64] | None:
        if self.silent_after_s is not None:
            elapsed = (self.clock.now_ns() - self.started_ns) / NS
            if elapsed > self.silent_after_s:
                return None
        return self._votes

    def stamp_ns(self) -> int:
        return super().stamp_ns() + int(self.stamp_offset_s * NS)

    def vote_pose(self) -> Pose2D:
        pose = super().vote_pose()
        return Pose2D(x=pose.x + self.pose_offset_m, y=pose.y, theta=pose.theta, frame=pose.frame)


class FixedSpeed(SpeedBehavior):
    """Always accepts at most ``max_accepted`` m/s."""

    def __init__(self, name: str, *, max_accepted: float = 1.0, **kwargs: Any) -> None:
        super().__init__(name, **kwargs)
        self.max_accepted = max_accepted

    def vote(self, inputs: Inputs) -> float:
        return self.max_accepted


class Waypoint(SeekGoal):
    """Seeks a waypoint (``goal``) until it is reached or behind the vehicle, then goes
    silent: a route advisor ("pass the obstacle on this side") rather than a destination.
    """

    def desired_curvature(self, pose: Pose2D) -> float | None:
        gx, gy = self.goal
        bearing = math.atan2(gy - pose.y, gx - pose.x) - pose.theta
        if math.cos(bearing) <= 0.0:  # behind: passed
            return None
        return super().desired_curvature(pose)
