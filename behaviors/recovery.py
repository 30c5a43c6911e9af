"""Recovery behaviors: back out of a dead end along reverse arcs, the DAMN way.

The mode manager switches to a recovery mode when the vehicle makes no progress
(:class:`damn.modes.Recovery`); in that mode these two carry the weight and the
normal drivers have none (an exclusive group keeps them apart):

* :class:`BackOut` -- votes over curvature for the reverse arc to back along: one
  that is free behind the vehicle and from whose end the way forward toward the
  goal is open.
* :class:`Reverse` -- asks for a bounded reverse speed (a negative maximum for the
  speed arbiter's min-of-max rule) while the ground behind is free, 0 when it is not.

The range sensor looks forward only, so both remember what it saw on the way in
(:class:`ScanMemory`): the ground behind a vehicle that drove forward into a dead
end was in front of it a moment ago.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from behaviors.avoid import arc_free_distances
from behaviors.seek_goal import goal_from, ordered, positive
from behaviors.speed import ramp
from damn import Input, Inputs, SpeedBehavior, TurnBehavior
from damn.geometry import points_to_vehicle_frame, points_to_world_frame
from damn.messages import Pose2D, RangeScan

_MIRROR = np.array([-1.0, 1.0])
"""Backing along curvature ``k`` is driving forward along ``k`` with x mirrored."""


class ScanMemory:
    """World-frame obstacle points from recent scans, one per ``cell_m`` cell.

    The newest ``max_cells`` cells are kept (a cell seen again moves to the end).
    """

    def __init__(self, *, cell_m: float = 0.1, max_cells: int = 4000) -> None:
        self.cell_m = positive(cell_m, "cell_m")
        if max_cells < 1:
            raise ValueError(f"max_cells must be >= 1, got {max_cells!r}")
        self.max_cells = int(max_cells)
        self._cells: dict[tuple[int, int], tuple[float, float]] = {}

    def __len__(self) -> int:
        return len(self._cells)

    def add(self, scan: RangeScan) -> None:
        pts = scan.points(None)
        if not len(pts):
            return
        p = scan.pose
        world = points_to_world_frame(pts, p.x, p.y, p.theta)
        keys = np.floor(world / self.cell_m).astype(np.int64)
        for (i, j), (x, y) in zip(keys.tolist(), world.tolist(), strict=True):
            self._cells.pop((i, j), None)
            self._cells[(i, j)] = (x, y)
        while len(self._cells) > self.max_cells:
            del self._cells[next(iter(self._cells))]

    def around(self, pose: Pose2D, radius: float) -> NDArray[np.float64]:
        """The remembered points within ``radius`` (m) of ``pose``, in its vehicle frame."""
        if not self._cells:
            return np.zeros((0, 2))
        pts = points_to_vehicle_frame(
            np.array(list(self._cells.values())), pose.x, pose.y, pose.theta
        )
        return pts[np.hypot(pts[:, 0], pts[:, 1]) <= radius]


def reverse_ends(
    curvatures: NDArray[np.float64], lengths: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Pose ``(x, y, theta)`` per curvature (vehicle frame) after backing ``lengths`` (m)
    along it: the circle of the forward arc, run the other way."""
    k = np.asarray(curvatures, dtype=np.float64)
    s = np.asarray(lengths, dtype=np.float64)
    straight = np.abs(k) < 1e-9
    kk = np.where(straight, 1.0, k)
    x = np.where(straight, -s, -np.sin(kk * s) / kk)
    y = np.where(straight, 0.0, (1.0 - np.cos(kk * s)) / kk)
    return np.column_stack([x, y, -k * s])


class BackOut(TurnBehavior):
    """Votes for the reverse arc to back along, out of a dead end.

    For ``candidates`` curvatures spread over the turn space (votes for the others
    are interpolated between them): how far the vehicle (a disc of
    ``vehicle_radius``) can back along it among the remembered obstacle points
    (:func:`~behaviors.avoid.arc_free_distances` on the mirrored points), at most
    ``back_m``; from the pose at the end of that, the best of ``forward_bins`` forward
    arcs, each driven as far as it is free (up to ``look_m``, less ``stop_distance``),
    says how much nearer the goal the vehicle would get. Votes rank that gain from -1
    (the worst) to +1 (the best); an arc free for less than ``min_back_m`` behind gets -1.
    Votes None until scan and state arrive.

    Params:
        goal: ``[x, y]`` (m, world). Or ``scenario`` (name or TOML path) for its goal.
        vehicle_radius (m, 0.5), back_m (m, 1.2), min_back_m (m, 0.3), look_m (m, 5.0),
        stop_distance (m, 0.5), candidates (11), forward_bins (15), memory_cells (4000).
        bins, max_curvature, rate_hz (default 5 Hz), ttl_s, ... : see TurnBehavior.
    """

    scan = Input(RangeScan, "sensor/scan")

    def __init__(
        self,
        name: str = "back_out",
        *,
        goal: Sequence[float] | None = None,
        scenario: str | None = None,
        vehicle_radius: float = 0.5,
        back_m: float = 1.2,
        min_back_m: float = 0.3,
        look_m: float = 5.0,
        stop_distance: float = 0.5,
        candidates: int = 11,
        forward_bins: int = 15,
        memory_cells: int = 4000,
        rate_hz: float = 5.0,
        **kwargs: Any,
    ) -> None:
        super().__init__(name, rate_hz=rate_hz, **kwargs)
        self.goal = goal_from(goal, scenario)
        self.radius = positive(vehicle_radius, "vehicle_radius")
        self.back_m = positive(back_m, "back_m")
        self.min_back_m = positive(min_back_m, "min_back_m")
        self.look_m = positive(look_m, "look_m")
        self.stop_distance, _ = ordered(stop_distance, self.look_m, ("stop_distance", "look_m"))
        for what, n in (("candidates", candidates), ("forward_bins", forward_bins)):
            if n < 2:
                raise ValueError(f"{what} must be >= 2, got {n!r}")
        self.candidates = np.linspace(self.space.lo, self.space.hi, int(candidates))
        self.forward = np.linspace(self.space.lo, self.space.hi, int(forward_bins))
        self.memory = ScanMemory(max_cells=memory_cells)

    def gains(self, pts: NDArray[np.float64], goal: tuple[float, float]) -> NDArray[np.float64]:
        """Per candidate curvature: metres nearer ``goal`` (vehicle frame) after backing
        out and then driving the best free forward arc; ``-inf`` where backing is blocked."""
        ks = self.candidates
        behind = arc_free_distances(
            ks, pts * _MIRROR, vehicle_radius=self.radius, max_distance=self.back_m + 1.0
        )
        lengths = np.clip(behind - 0.1, 0.0, self.back_m)
        ends = reverse_ends(ks, lengths)
        gx, gy = goal
        d_now = math.hypot(gx, gy)
        out = np.full(ks.size, -np.inf)
        for i, (x, y, th) in enumerate(ends):
            if behind[i] < self.min_back_m:
                continue
            local = points_to_vehicle_frame(pts, x, y, th)
            free = arc_free_distances(
                self.forward, local, vehicle_radius=self.radius, max_distance=self.look_m
            )
            s = np.clip(free - self.stop_distance, 0.0, None)
            ahead = reverse_ends(self.forward, -s)  # forward arcs: negative backing
            c, sn = math.cos(th), math.sin(th)
            wx = x + c * ahead[:, 0] - sn * ahead[:, 1]
            wy = y + sn * ahead[:, 0] + c * ahead[:, 1]
            out[i] = d_now - float(np.min(np.hypot(gx - wx, gy - wy)))
        return out

    def vote(self, inputs: Inputs) -> NDArray[np.float64] | None:
        scan, state = inputs[self.scan], inputs.state
        if scan is None or state is None:
            return None
        self.memory.add(scan)
        pose = state.pose
        pts = self.memory.around(pose, self.back_m + self.look_m + self.radius + 1.0)
        goal = points_to_vehicle_frame(np.array([self.goal]), pose.x, pose.y, pose.theta)[0]
        g = self.gains(pts, (float(goal[0]), float(goal[1])))
        ok = np.isfinite(g)
        votes = np.full(g.size, -1.0)
        if ok.any():
            lo, hi = float(np.min(g[ok])), float(np.max(g[ok]))
            votes[ok] = 1.0 if hi - lo < 1e-9 else -1.0 + 2.0 * (g[ok] - lo) / (hi - lo)
        return np.interp(self.space.values, self.candidates, votes)


class Reverse(SpeedBehavior):
    """Asks to back at ``speed`` m/s while the ground behind is free.

    Its maximum is ``-speed`` (reverse), ramped toward 0 as the nearest remembered
    obstacle behind along the vehicle's current curvature comes within
    ``slow_distance``, and 0 at ``stop_distance``. ``min_speed`` defaults to
    ``-speed``. Votes None until scan and state arrive.

    Params:
        speed: the reverse speed (m/s, > 0), default 0.4.
        vehicle_radius (m, 0.5), stop_distance (m, 0.3), slow_distance (m, 1.2),
        memory_cells (4000).
        bins, max_speed (m/s), rate_hz (default 10 Hz), ttl_s, ... : see SpeedBehavior.
    """

    scan = Input(RangeScan, "sensor/scan")

    def __init__(
        self,
        name: str = "reverse",
        *,
        speed: float = 0.4,
        vehicle_radius: float = 0.5,
        stop_distance: float = 0.3,
        slow_distance: float = 1.2,
        memory_cells: int = 4000,
        **kwargs: Any,
    ) -> None:
        v = positive(speed, "speed")
        kwargs.setdefault("min_speed", -v)
        super().__init__(name, **kwargs)
        if -v < self.space.lo:
            raise ValueError(f"speed {v} m/s is beyond min_speed {self.space.lo} m/s")
        self.stop_distance, self.slow_distance = ordered(
            stop_distance, slow_distance, ("stop_distance", "slow_distance")
        )
        self.speed = v
        self.radius = positive(vehicle_radius, "vehicle_radius")
        self.memory = ScanMemory(max_cells=memory_cells)

    def behind(self, pts: NDArray[np.float64], curvature: float) -> float:
        """Free distance (m) backing along ``curvature`` and beside it (+-0.1 1/m)."""
        ks = np.array([curvature - 0.1, curvature, curvature + 0.1])
        d = arc_free_distances(
            ks, pts * _MIRROR, vehicle_radius=self.radius, max_distance=self.slow_distance
        )
        return float(np.min(d))

    def vote(self, inputs: Inputs) -> float | None:
        scan, state = inputs[self.scan], inputs.state
        if scan is None or state is None:
            return None
        self.memory.add(scan)
        pts = self.memory.around(state.pose, self.slow_distance + self.radius + 1.0)
        d = self.behind(pts, state.curvature)
        return -ramp(d, self.stop_distance, self.slow_distance, self.speed)
