"""Speed behaviors: each states the highest speed it accepts (the arbiter takes the minimum).

* :class:`Cruise` -- a constant mission speed.
* :class:`SlowNearObstacles` -- slower as the nearest obstacle ahead gets closer.
* :class:`CurvatureLimit` -- bounded lateral acceleration on the current turn.
* :class:`GoalApproach` -- slow down, creep and stop at the goal.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from behaviors.avoid import arc_free_distances
from behaviors.seek_goal import goal_from, ordered, positive
from damn import Input, Inputs, SpeedBehavior
from damn.geometry import beam_angles, wrap_angles
from damn.messages import RangeScan, VehicleState, unpack_f32


def ramp(d: float, d0: float, d1: float, v1: float) -> float:
    """0 at or below ``d0``, ``v1`` at or beyond ``d1``, linear in between."""
    if d <= d0:
        return 0.0
    if d >= d1:
        return v1
    return v1 * (d - d0) / (d1 - d0)


class Cruise(SpeedBehavior):
    """Always accepts at most ``speed`` m/s: the mission's cruise speed.

    Params:
        speed: the cruise speed (m/s, >= 0); default None = ``max_speed``.
        bins, max_speed (m/s), rate_hz (default 10 Hz), ttl_s, ... : see SpeedBehavior.
    """

    def __init__(self, name: str, *, speed: float | None = None, **kwargs: Any) -> None:
        super().__init__(name, **kwargs)
        value = float(self.space.hi if speed is None else speed)
        if not (math.isfinite(value) and value >= 0.0):
            raise ValueError(f"speed must be >= 0 m/s, got {speed!r}")
        self.speed = value

    def vote(self, inputs: Inputs) -> float:
        return self.speed


class SlowNearObstacles(SpeedBehavior):
    """Accepts a speed that falls with the range of the nearest obstacle ahead.

    From the range scan, the nearest return among beams within ``±cone`` rad of straight
    ahead, ``d`` (m), gives ``max_speed * (d - stop_distance) / (slow_distance -
    stop_distance)`` clipped to ``[0, max_speed]``: 0 at or inside ``stop_distance``,
    ``max_speed`` from ``slow_distance`` on (and when nothing is in the cone). Votes None
    until a scan arrives.

    Params:
        cone: half-angle of the forward cone (rad), default 0.6.
        stop_distance: range at or below which it accepts 0 m/s (m), default 0.8.
        slow_distance: range from which it accepts ``max_speed`` (m), default 4.0.
        corridor: if given, a return counts only when it also lies within this lateral
            distance (m) of the vehicle's centerline, so obstacles being passed beside
            the vehicle do not slow it; default None (the cone alone).
        arc_radius: if given (m), and while the vehicle state is known, the range is also
            no more than the free distance along the arc the vehicle is on (its measured
            curvature, +-0.05 1/m) for a disc of this radius
            (:func:`~behaviors.avoid.arc_free_distances`, plus ``arc_radius``, so it
            compares as a range): a turning vehicle slows for what lies on its curve,
            which a straight cone or corridor misses; default None (off).
        bins, max_speed (m/s), rate_hz (default 10 Hz), ttl_s, ... : see SpeedBehavior.
    """

    scan = Input(RangeScan, "sensor/scan")

    def __init__(
        self,
        name: str,
        *,
        cone: float = 0.6,
        stop_distance: float = 0.8,
        slow_distance: float = 4.0,
        corridor: float | None = None,
        arc_radius: float | None = None,
        **kwargs: Any,
    ) -> None:
        super().__init__(name, **kwargs)
        self.cone = positive(cone, "cone")
        self.corridor = None if corridor is None else positive(corridor, "corridor")
        self.arc_radius = None if arc_radius is None else positive(arc_radius, "arc_radius")
        self.stop_distance, self.slow_distance = ordered(
            stop_distance, slow_distance, ("stop_distance", "slow_distance")
        )

    def nearest_ahead(self, scan: RangeScan) -> float:
        """Range (m) of the nearest return within the cone; ``inf`` when there is none."""
        r = unpack_f32(scan.ranges)
        a = wrap_angles(beam_angles(scan.angle_min, scan.angle_increment, r.size))
        hit = (np.abs(a) <= self.cone) & np.isfinite(r) & (r < scan.max_range)
        if self.corridor is not None:
            hit &= np.abs(r * np.sin(a)) <= self.corridor
        return float(np.min(r[hit])) if hit.any() else math.inf

    def along_arc(self, scan: RangeScan, state: VehicleState) -> float:
        """Free distance (m) along the vehicle's current arc (see ``arc_radius``): how far
        the disc moves before it touches a return (0: touching)."""
        assert self.arc_radius is not None
        k = state.curvature
        d = arc_free_distances(
            [k - 0.05, k, k + 0.05],
            scan.points(state.pose),
            vehicle_radius=self.arc_radius,
            max_distance=self.slow_distance,
        )
        return float(np.min(d))

    def vote(self, inputs: Inputs) -> float | None:
        scan = inputs[self.scan]
        if scan is None:
            return None
        d = self.nearest_ahead(scan)
        state = inputs.state
        if self.arc_radius is not None and state is not None:
            d = min(d, self.along_arc(scan, state) + self.arc_radius)  # as a range
        return ramp(d, self.stop_distance, self.slow_distance, self.space.hi)


class CurvatureLimit(SpeedBehavior):
    """Accepts ``sqrt(a_lat_max / |k|)`` m/s for the vehicle's current curvature ``k``.

    Lateral acceleration on an arc is ``v^2 |k|``, so this keeps it below ``a_lat_max``;
    capped at ``max_speed`` (also for ``k = 0``). ``k`` is the measured curvature from the
    vehicle state. Votes None until the state arrives.

    Params:
        a_lat_max: lateral acceleration limit (m/s^2), default 0.8.
        bins, max_speed (m/s), rate_hz (default 10 Hz), ttl_s, ... : see SpeedBehavior.
    """

    def __init__(self, name: str, *, a_lat_max: float = 0.8, **kwargs: Any) -> None:
        super().__init__(name, **kwargs)
        self.a_lat_max = positive(a_lat_max, "a_lat_max")

    def limit(self, curvature: float) -> float:
        """The speed limit (m/s) for ``curvature`` (1/m)."""
        k = abs(curvature)
        if k * self.space.hi**2 <= self.a_lat_max:
            return float(self.space.hi)
        return math.sqrt(self.a_lat_max / k)

    def vote(self, inputs: Inputs) -> float | None:
        state = inputs.get("state")
        if not isinstance(state, VehicleState):
            return None
        return self.limit(state.curvature)


class GoalApproach(SpeedBehavior):
    """Accepts a speed that falls as the goal nears, creeping at the end and stopping on it.

    With ``d`` the distance to the goal (m): 0 within ``stop_radius``; otherwise
    ``max_speed * (d - stop_radius) / (slow_radius - stop_radius)``, at least ``creep`` and
    at most ``max_speed`` (so ``max_speed`` from ``slow_radius`` on). Votes None until the
    state arrives.

    Params:
        goal: ``[x, y]`` (m, world frame). Or ``scenario`` (name or TOML path) for its goal.
        stop_radius: accept 0 m/s within this distance of the goal (m), default 0.5.
        slow_radius: start slowing this far from the goal (m), default 4.0.
        creep: the lowest nonzero speed it asks for (m/s), default 0.3.
        bins, max_speed (m/s), rate_hz (default 10 Hz), ttl_s, ... : see SpeedBehavior.
    """

    def __init__(
        self,
        name: str,
        *,
        goal: Sequence[float] | None = None,
        scenario: str | None = None,
        stop_radius: float = 0.5,
        slow_radius: float = 4.0,
        creep: float = 0.3,
        **kwargs: Any,
    ) -> None:
        super().__init__(name, **kwargs)
        self.goal = goal_from(goal, scenario)
        self.stop_radius, self.slow_radius = ordered(
            stop_radius, slow_radius, ("stop_radius", "slow_radius")
        )
        if not (math.isfinite(creep) and creep >= 0.0):
            raise ValueError(f"creep must be >= 0 m/s, got {creep!r}")
        self.creep = min(float(creep), float(self.space.hi))

    def limit(self, distance: float) -> float:
        """The speed limit (m/s) at ``distance`` (m) from the goal."""
        if distance <= self.stop_radius:
            return 0.0
        v = ramp(distance, self.stop_radius, self.slow_radius, self.space.hi)
        return max(self.creep, v)

    def vote(self, inputs: Inputs) -> float | None:
        state = inputs.get("state")
        if not isinstance(state, VehicleState):
            return None
        return self.limit(math.hypot(self.goal[0] - state.pose.x, self.goal[1] - state.pose.y))
