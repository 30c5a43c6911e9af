"""Obstacle avoidance: vote for arcs that are free, against arcs that run into obstacles.

The paper's obstacle-avoidance behavior in its simplest form: for every candidate curvature,
how far can the vehicle drive along that arc before its body (a disc) touches an obstacle
point seen by the range sensor? Short free distance -> vote against, long -> vote for.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from behaviors.seek_goal import ordered
from damn import Input, Inputs, TurnBehavior, clearance_votes
from damn.behavior import Ballot
from damn.messages import RangeScan, VehicleState

#: Curvatures below this magnitude (1/m) are treated as straight lines (turn radius > 1000 km).
_STRAIGHT: float = 1e-6


def arc_free_distances(
    curvatures: ArrayLike,
    points_xy: ArrayLike,
    *,
    vehicle_radius: float,
    max_distance: float,
) -> NDArray[np.float64]:
    """Closed-form arc length (m) each curvature can be driven before an obstacle is in reach.

    Same model and conventions as :func:`damn.spaces.arc_collision_distances` (a disc of
    ``vehicle_radius`` m starting at the origin heading +x, curvature 1/m positive left,
    obstacle points (N, 2) in the vehicle frame, result capped at ``max_distance``, 0 when a
    point is already within reach) but exact and without sampling: the disc centre moves on a
    circle of radius ``R = 1/|k|`` around ``(0, 1/k)``, and a point at distance ``rho`` from
    that centre is within reach over the arc angles ``phi_p ± Delta`` with
    ``sin^2(Delta/2) = (r^2 - (rho - R)^2) / (4 R rho)``; the first contact is at arc length
    ``R (phi_p - Delta)``. It is fully vectorized over (K curvatures x N points): about
    0.1 ms for 51 x 61, against a few ms for the sampled-and-bisected library function.
    """
    ks = np.atleast_1d(np.asarray(curvatures, dtype=np.float64))
    pts = np.asarray(points_xy, dtype=np.float64).reshape(-1, 2)
    r = float(vehicle_radius)
    out = np.full(ks.shape, float(max_distance), dtype=np.float64)
    if pts.shape[0] == 0 or ks.size == 0:
        return out
    px = pts[:, 0][None, :]  # (1, N)
    py = pts[:, 1][None, :]
    near = (px * px + py * py) <= r * r  # already within reach: distance 0 on every arc
    k = ks[:, None]  # (K, 1)
    kappa = np.abs(k)
    straight = kappa < _STRAIGHT
    with np.errstate(divide="ignore", invalid="ignore"):
        # Mirror right turns onto left turns: qy = sign(k) * py, curvature kappa = |k|.
        qy = np.where(k < 0.0, -py, py)
        big_r = 1.0 / np.where(straight, 1.0, kappa)  # turn radius R (m); dummy for straight
        rho = np.hypot(px, qy - big_r)  # distance of the point from the turn centre
        rho_minus_r = (px * px + qy * qy - 2.0 * qy * big_r) / (rho + big_r)  # stable rho - R
        ratio = (r * r - rho_minus_r**2) / (4.0 * big_r * rho)
        reach = ratio >= 0.0
        delta = 2.0 * np.arcsin(np.sqrt(np.clip(ratio, 0.0, 1.0)))
        phi = np.arctan2(px * kappa, 1.0 - qy * kappa)  # arc angle of the point, in (-pi, pi]
        phi = np.where(phi < 0.0, phi + 2.0 * math.pi, phi)
        s_arc = np.where(reach, np.maximum(phi - delta, 0.0) * big_r, np.inf)
        # Straight line: contact when |y| <= r, at x - sqrt(r^2 - y^2) ahead.
        half = np.sqrt(np.maximum(r * r - py * py, 0.0))
        s_line = np.where((np.abs(py) <= r) & (px > 0.0), px - half, np.inf)
    s = np.where(straight, s_line, s_arc)
    s = np.where(near, 0.0, s)
    np.minimum(out, np.min(s, axis=1), out=out)
    return out


def scan_points(scan: RangeScan, state: VehicleState | None = None) -> NDArray[np.float64]:
    """Obstacle points (N, 2, m) of ``scan``: beams with a return (``0 <= range < max_range``).

    In the scan's own (sensor = vehicle) frame, or -- when ``state`` is given and its pose is
    in the same frame as the scan's -- moved into the vehicle frame at ``state.pose``, so the
    votes are for the pose the runtime stamps them with (:meth:`RangeScan.points`).
    """
    return scan.points(state.pose if state is not None else None)


class AvoidObstacles(TurnBehavior):
    """Votes over curvature from the free distance along each arc, seen in the range scan.

    Each beam with a return is an obstacle point; for every curvature of the turn space the
    vehicle (a disc of ``vehicle_radius``) is swept along the arc and the arc length before
    it would touch a point is measured (capped at ``max_distance``) with
    :func:`arc_free_distances`, the closed form of the model of
    :func:`damn.arc_collision_distances` (~0.2 ms per vote for 61 beams x 51 arcs). Votes are :func:`damn.clearance_votes` of those distances: -1 for arcs
    blocked within ``stop_distance`` (fully against), +1 for arcs free for at least
    ``safe_distance``, linear in between. Needs the scan; the vehicle state is optional (when
    present the scan points are moved to the latest pose, the pose the votes are stamped
    with). Votes None until a scan arrives.

    Params:
        vehicle_radius: radius of the disc swept along each arc (m), default 0.45.
        stop_distance: free distance at or below which an arc gets -1 (m), default 1.0.
        safe_distance: free distance from which an arc gets +1 (m), default 5.0; capped at
            ``max_distance`` when that is shorter.
        max_distance: how far along each arc to look (m); default None = the scan's
            ``max_range``.
        veto_distance: arcs blocked within this free distance (m) are vetoed, not only
            voted against: the arbiter never chooses them, whatever the other behaviors'
            weights (default None: no veto). Below ``stop_distance`` is the usual choice.
        bins, max_curvature, rate_hz (default 10 Hz), ttl_s, ... : see TurnBehavior.
    """

    scan = Input(RangeScan, "sensor/scan")

    def __init__(
        self,
        name: str,
        *,
        vehicle_radius: float = 0.45,
        stop_distance: float = 1.0,
        safe_distance: float = 5.0,
        max_distance: float | None = None,
        veto_distance: float | None = None,
        rate_hz: float = 10.0,
        **kwargs: Any,
    ) -> None:
        super().__init__(name, rate_hz=rate_hz, **kwargs)
        if not (math.isfinite(vehicle_radius) and vehicle_radius > 0.0):
            raise ValueError(f"vehicle_radius must be > 0 m, got {vehicle_radius!r}")
        ordered(stop_distance, safe_distance, ("stop_distance", "safe_distance"))
        if max_distance is not None and not (
            math.isfinite(max_distance) and max_distance > stop_distance
        ):
            raise ValueError(f"max_distance must exceed stop_distance (m), got {max_distance!r}")
        self.vehicle_radius = float(vehicle_radius)
        self.stop_distance = float(stop_distance)
        self.safe_distance = float(safe_distance)
        self.max_distance = None if max_distance is None else float(max_distance)
        if veto_distance is not None and not (math.isfinite(veto_distance) and veto_distance >= 0):
            raise ValueError(f"veto_distance must be >= 0 m, got {veto_distance!r}")
        self.veto_distance = None if veto_distance is None else float(veto_distance)
        self._curvatures = self.space.values

    def free_distances(self, inputs: Inputs) -> tuple[NDArray[np.float64], float] | None:
        """Free arc length (m) per curvature option and the look-ahead used (m); None
        without a scan."""
        scan = inputs[self.scan]
        if scan is None:
            return None
        points = scan_points(scan, inputs.state)
        max_d = self.max_distance if self.max_distance is not None else float(scan.max_range)
        d = arc_free_distances(
            self._curvatures, points, vehicle_radius=self.vehicle_radius, max_distance=max_d
        )
        return d, max_d

    def vote(self, inputs: Inputs) -> NDArray[np.float64] | Ballot | None:
        found = self.free_distances(inputs)
        if found is None:
            return None
        d, max_d = found
        # A free arc shows at most max_d of clearance: make that count as safe.
        safe = max(min(self.safe_distance, max_d), self.stop_distance + 1e-6)
        votes = clearance_votes(d, stop_distance=self.stop_distance, safe_distance=safe)
        votes[d <= self.stop_distance] = -1.0
        if self.veto_distance is None:
            return votes
        return Ballot(votes, d <= self.veto_distance)
