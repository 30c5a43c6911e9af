"""State: weight tables and modes, the vehicle, the head, range scans, the
simulator and its clock. Layer 2; see :mod:`damn.messages`.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

import damn.geometry as geometry
from damn.messages.parts import Pose2D
from damn.wire import (
    Message,
    WireError,
    check_array,
    check_finite,
    unpack_f32,
)

# --------------------------------------------------------------------------- modes


class WeightTable(Message, frozen=True, kw_only=True):
    """Per-behavior weights for one arbiter, from the mode manager.

    ``version`` increases with every new table; an arbiter keeps the table with
    the highest version. Behaviors not in ``weights`` get ``default_weight``.
    """

    arbiter: str
    mode: str
    version: int
    weights: dict[str, float]
    default_weight: float = 0.0

    def check(self) -> None:
        for name, w in self.weights.items():
            check_finite(f"weights[{name}]", w)
            if w < 0:
                raise WireError("range", f"weights[{name}] must be >= 0, got {w}")
        check_finite("default_weight", self.default_weight)
        if self.default_weight < 0:
            raise WireError("range", "default_weight must be >= 0")


class ModeState(Message, frozen=True, kw_only=True):
    """The mode manager's current mode."""

    mode: str
    version: int
    stamp_ns: int


class ModeEvent(Message, frozen=True, kw_only=True):
    """An event that may trigger a mode transition (e.g. ``goal_reached``)."""

    event: str
    source: str
    stamp_ns: int


# --------------------------------------------------------------------------- state


class VehicleState(Message, frozen=True, kw_only=True):
    """The vehicle as its bridge (or the simulator) measures it."""

    stamp_ns: int
    pose: Pose2D
    speed: float
    curvature: float

    def check(self) -> None:
        self.pose.check()
        check_finite("vehicle", self.speed, self.curvature)


class HeadState(Message, frozen=True, kw_only=True):
    """A pan-tilt head's measured angles (rad, as in PanTiltCommand) and rates
    (rad/s); ``fault`` is empty while the head answers as expected, else why not."""

    stamp_ns: int
    pan: float
    tilt: float
    pan_rate: float = 0.0
    tilt_rate: float = 0.0
    fault: str = ""

    def check(self) -> None:
        check_finite("head", self.pan, self.tilt, self.pan_rate, self.tilt_rate)


class RangeScan(Message, frozen=True, kw_only=True):
    """A planar range scan: beam ``i`` at ``angle_min + i * angle_increment`` (rad,
    vehicle frame), range in m (float32 bytes); ``max_range`` means no return."""

    stamp_ns: int
    pose: Pose2D
    angle_min: float
    angle_increment: float
    max_range: float
    ranges: bytes

    def check(self) -> None:
        self.pose.check()
        check_finite("scan", self.angle_min, self.angle_increment, self.max_range)
        check_array("ranges", self.ranges)

    def points(self, at: Pose2D | None = None) -> NDArray[np.float64]:
        """Obstacle points (N, 2, m) of the beams with a return, in the vehicle frame:
        the scan's own, or -- when ``at`` (a vehicle pose) is given in the scan pose's
        frame -- the frame of a vehicle at ``at``."""
        origin = None
        if at is not None and at.frame == self.pose.frame:
            p = self.pose
            origin = geometry.relative_pose((p.x, p.y, p.theta), (at.x, at.y, at.theta))
        return geometry.scan_points(
            unpack_f32(self.ranges),
            self.angle_min,
            self.angle_increment,
            self.max_range,
            origin=origin,
        )


class SimStatus(Message, frozen=True, kw_only=True):
    """The simulator's view of the mission (ground truth, for progress and scoring)."""

    stamp_ns: int
    scenario: str
    pose: Pose2D
    speed: float
    distance_to_goal: float
    goal_reached: bool
    collisions: int
    in_collision: bool
    min_clearance: float
    clearance: float
    distance_travelled: float
    timed_out: bool = False
    real_time_factor: float = 0.0  # simulated s per wall s so far (0: not paced on a wall clock)
    held_s: float = 0.0  # wall s the simulator waited for the other processes to catch up
    head_pan: float | None = None  # the simulated camera head (rad; None: no head)
    head_tilt: float | None = None
    route_seen: dict[str, float] = {}  # camera -> fraction of the route seen ahead in time
    obstacles_seen_at_m: dict[str, float] = {}  # camera -> mean distance obstacles were first seen
    area_seen_m2: dict[str, float] = {}  # camera -> ground area it has seen so far


class ClockTick(Message, frozen=True, kw_only=True):
    """The simulated clock (ns); nodes on simulated time follow it."""

    stamp_ns: int
    speedup: float = 1.0
