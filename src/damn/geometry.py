"""Plane geometry shared by every component (layer 1): angles, frames, scan points.

Conventions (docs/protocol.md): positions in m, angles in rad counter-clockwise;
the vehicle frame has x forward and y to the left. Pure numpy, no I/O.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "angle_diff",
    "beam_angles",
    "offset_polyline",
    "points_to_vehicle_frame",
    "points_to_world_frame",
    "relative_pose",
    "scan_points",
    "toward",
    "wrap_angle",
    "wrap_angles",
]

_TWO_PI = 2.0 * math.pi


def toward(cur: float, target: float, max_step: float | None) -> float:
    """``target``, or the value ``max_step`` from ``cur`` in its direction when it is
    farther (``None``: no limit). The one rate-limit step of every bridge and head."""
    if max_step is None:
        return target
    return cur + min(max(target - cur, -max_step), max_step)


def wrap_angle(a: float) -> float:
    """``a`` (rad) wrapped to [-pi, pi]."""
    return math.remainder(a, _TWO_PI)


def wrap_angles(a: ArrayLike) -> NDArray[np.float64]:
    """Angles (rad) wrapped to [-pi, pi), elementwise."""
    return np.remainder(np.asarray(a, dtype=np.float64) + math.pi, _TWO_PI) - math.pi


def angle_diff(a: float, b: float) -> float:
    """Smallest signed difference ``a - b`` (rad), in (-pi, pi]."""
    d = (a - b + math.pi) % _TWO_PI - math.pi
    return d if d != -math.pi else math.pi


def points_to_vehicle_frame(
    points_xy: ArrayLike, pose_x: float, pose_y: float, pose_theta: float
) -> NDArray[np.float64]:
    """Transform world-frame points (Nx2, m) into the frame of a vehicle at a given pose.

    The vehicle is at ``(pose_x, pose_y)`` (m) with heading ``pose_theta`` (rad,
    counterclockwise from the world +x axis). In the result the vehicle is at the origin
    heading along +x, with +y to its left. Returns an (N, 2) float64 array; raises
    ValueError if the input is not (N, 2).
    """
    pts = np.asarray(points_xy, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"points_xy must have shape (N, 2), got {pts.shape}")
    c = math.cos(pose_theta)
    s = math.sin(pose_theta)
    dx = pts[:, 0] - float(pose_x)
    dy = pts[:, 1] - float(pose_y)
    # Rotation by -theta: R(-theta) @ (dx, dy).
    return np.stack((c * dx + s * dy, -s * dx + c * dy), axis=1)


def points_to_world_frame(
    points_xy: ArrayLike, pose_x: float, pose_y: float, pose_theta: float
) -> NDArray[np.float64]:
    """The inverse of :func:`points_to_vehicle_frame`: points (Nx2, m) in the frame of a
    vehicle at ``(pose_x, pose_y, pose_theta)`` into the world frame. Returns an (N, 2)
    float64 array; raises ValueError if the input is not (N, 2)."""
    pts = np.asarray(points_xy, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"points_xy must have shape (N, 2), got {pts.shape}")
    c = math.cos(pose_theta)
    s = math.sin(pose_theta)
    x, y = pts[:, 0], pts[:, 1]
    return np.stack((pose_x + c * x - s * y, pose_y + s * x + c * y), axis=1)


def relative_pose(
    pose: tuple[float, float, float], seen_from: tuple[float, float, float]
) -> tuple[float, float, float]:
    """``pose`` (x, y, theta; world) expressed in the frame of ``seen_from`` (world)."""
    x, y, th = pose
    fx, fy, fth = seen_from
    c, s = math.cos(fth), math.sin(fth)
    dx, dy = x - fx, y - fy
    return c * dx + s * dy, -s * dx + c * dy, th - fth


def beam_angles(angle_min: float, angle_increment: float, n: int) -> NDArray[np.float64]:
    """The angles (rad) of ``n`` beams: ``angle_min + i * angle_increment``."""
    return angle_min + angle_increment * np.arange(n, dtype=np.float64)


def scan_points(
    ranges: ArrayLike,
    angle_min: float,
    angle_increment: float,
    max_range: float,
    *,
    origin: tuple[float, float, float] | None = None,
) -> NDArray[np.float64]:
    """Obstacle points (N, 2, m) of a planar scan: the beams with a return
    (finite, ``0 <= range < max_range``).

    In the sensor's frame, or in another frame when ``origin`` is the sensor's
    pose (x, y, theta) in it (see :func:`relative_pose`).
    """
    r = np.asarray(ranges, dtype=np.float64)
    angles = beam_angles(angle_min, angle_increment, r.size)
    hit = np.isfinite(r) & (r >= 0.0) & (r < max_range)
    rr = r[hit]
    aa = angles[hit]
    if origin is None:
        return np.stack((rr * np.cos(aa), rr * np.sin(aa)), axis=1)
    tx, ty, dth = origin
    aa = aa + dth
    return np.stack((tx + rr * np.cos(aa), ty + rr * np.sin(aa)), axis=1)


def offset_polyline(points: NDArray[np.float64], offset: float) -> NDArray[np.float64]:
    """A polyline (N, 2) moved sideways by ``offset`` (m, left of its direction positive),
    with mitred joins (a mitre at most 1/0.3 times the offset): road edges and bands."""
    e = np.diff(points, axis=0)
    e /= np.hypot(e[:, 0], e[:, 1])[:, None]
    nrm = np.stack((-e[:, 1], e[:, 0]), axis=1)  # left normals of the segments
    out = np.empty_like(points)
    out[0] = points[0] + offset * nrm[0]
    out[-1] = points[-1] + offset * nrm[-1]
    for i in range(1, len(points) - 1):
        m = nrm[i - 1] + nrm[i]
        m /= np.hypot(*m)
        out[i] = points[i] + m * (offset / max(float(m @ nrm[i]), 0.3))
    return out
