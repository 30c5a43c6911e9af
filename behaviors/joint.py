"""Behaviors that vote over (curvature, speed) pairs, for the joint arbiter.

Over a grid a behavior can say what separate turn and speed votes cannot:
:class:`JointAvoid` accepts a speed on an arc only if the vehicle can stop
within the arc's free distance at that speed ("fast on open arcs, slow on
tight ones"); :class:`JointSeek` wants the arc toward the goal at a cruise
speed, slowing down on the final approach. ``deployments/joint.toml`` runs them
with :class:`damn.arbiters.joint.JointCore`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from behaviors.avoid import arc_free_distances, scan_points
from behaviors.seek_goal import clip_to_space, goal_from, positive, pursuit_curvature
from damn import GridBehavior, Input, Inputs, bump2d
from damn.messages import RangeScan


class JointAvoid(GridBehavior):
    """Votes for (curvature, speed) pairs the vehicle can stop in, from the range scan.

    For every curvature the free arc length ``d`` (m) is measured as in
    :class:`behaviors.avoid.AvoidObstacles`; at speed ``v`` (m/s) the vehicle needs
    ``stop_distance + v * horizon_s`` of it. The vote is ``+1`` with ``margin`` (m) to
    spare, ``-1`` when the need is not met, linear in between. Votes None until a scan.

    Params: vehicle_radius (m, 0.45), stop_distance (m, 1.0), horizon_s (s, 2.0),
    margin (m, 2.0), and the grid (see GridBehavior).
    """

    scan = Input(RangeScan, "sensor/scan")

    def __init__(
        self,
        name: str,
        *,
        vehicle_radius: float = 0.45,
        stop_distance: float = 1.0,
        horizon_s: float = 2.0,
        margin: float = 2.0,
        **kwargs: Any,
    ) -> None:
        super().__init__(name, **kwargs)
        self.vehicle_radius = positive(vehicle_radius, "vehicle_radius")
        self.stop_distance = positive(stop_distance, "stop_distance")
        self.horizon_s = positive(horizon_s, "horizon_s")
        self.margin = positive(margin, "margin")

    def vote(self, inputs: Inputs) -> NDArray[np.float64] | None:
        scan = inputs[self.scan]
        if scan is None:
            return None
        ks, vs = self.space.values
        d = arc_free_distances(
            ks,
            scan_points(scan, inputs.state),
            vehicle_radius=self.vehicle_radius,
            max_distance=float(scan.max_range),
        )
        need = self.stop_distance + vs * self.horizon_s  # (speeds,)
        spare = d[:, None] - need[None, :]  # (curvatures, speeds), m
        votes = np.clip(2.0 * spare / self.margin - 1.0, -1.0, 1.0)
        # Standing still is always safe, but says nothing for or against the arc.
        votes[:, vs <= 0.0] = np.maximum(votes[:, vs <= 0.0], 0.0)
        return votes


class JointSeek(GridBehavior):
    """Votes for the arc toward the goal (pure pursuit) at ``cruise`` m/s.

    A Gaussian over the grid around (pursuit curvature, desired speed) with widths
    ``width_k`` (1/m) and ``width_v`` (m/s); the desired speed falls linearly to 0
    within ``slow_radius`` (m) of the goal. Silent within ``arrive_radius`` (m).

    Params: goal [x, y] (m) or scenario, cruise (m/s, 1.2), lookahead (m, 4.0),
    width_k (1/m, a quarter of max_curvature), width_v (m/s, 0.5),
    slow_radius (m, 3.0), arrive_radius (m, 0.3), and the grid.
    """

    def __init__(
        self,
        name: str,
        *,
        goal: Sequence[float] | None = None,
        scenario: str | None = None,
        cruise: float = 1.2,
        lookahead: float = 4.0,
        width_k: float | None = None,
        width_v: float = 0.5,
        slow_radius: float = 3.0,
        arrive_radius: float = 0.3,
        **kwargs: Any,
    ) -> None:
        super().__init__(name, **kwargs)
        self.goal = goal_from(goal, scenario)
        self.cruise = positive(cruise, "cruise")
        self.lookahead = positive(lookahead, "lookahead")
        self.width_k = positive(
            width_k if width_k is not None else 0.25 * self.space.x.hi, "width_k"
        )
        self.width_v = positive(width_v, "width_v")
        self.slow_radius = positive(slow_radius, "slow_radius")
        self.arrive_radius = float(arrive_radius)

    def vote(self, inputs: Inputs) -> NDArray[np.float64] | None:
        state = inputs.state
        if state is None:
            return None
        pose, (gx, gy) = state.pose, self.goal
        dist = math.hypot(gx - pose.x, gy - pose.y)
        if dist <= self.arrive_radius:
            return None
        k = clip_to_space(self.space.x, pursuit_curvature(pose, gx, gy, self.lookahead))
        v = self.cruise * min(1.0, dist / self.slow_radius)
        return bump2d(self.space, (k, v), (self.width_k, self.width_v))
