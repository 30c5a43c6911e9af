"""The simulated camera head and what cameras have seen (layer 5, pure; no bus).

- :class:`SimHead` is a pan-tilt unit: it moves toward its commanded angles at
  most at its pan and tilt rates, within its limits, as a real head does.
- :class:`Coverage` keeps, for one camera, the time each ground cell was first
  inside its footprint (no occlusion: flat ground, the field of regard as in
  :mod:`damn.camera`). From it and the vehicle's trajectory it scores a run:

  - ``route_seen``: the fraction of the route (the path the vehicle drove,
    sampled every ``cell_m``) that the camera saw while the vehicle was still at
    least ``lead_m`` of travel short of it;
  - ``obstacle_first_seen``: for each obstacle, the vehicle's distance to it
    when the camera first saw any of it (0 if never seen);
  - ``area_seen``: the ground area seen so far.

The simulator runs three cameras side by side on the same drive: the real
head (``head``, the one the pan-tilt bridge commands), a fixed forward camera
(``forward``) and a fixed sweep (``sweep``, pan a triangle wave of
``sweep_deg`` amplitude and ``sweep_period_s``), so one run compares the
field-of-regard arbiter against both.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from damn.camera import HeadModel, fill_polygon
from damn.geometry import points_to_world_frame, toward


@dataclass
class SimHead:
    """A rate-limited pan-tilt unit (rad, rad/s; tilt positive down)."""

    pan_rate: float = math.radians(90.0)
    tilt_rate: float = math.radians(60.0)
    pan_min: float = -math.radians(170.0)
    pan_max: float = math.radians(170.0)
    tilt_min: float = -math.radians(30.0)
    tilt_max: float = math.radians(90.0)
    pan: float = 0.0
    tilt: float = math.radians(20.0)
    target: tuple[float, float] | None = None
    rates: tuple[float, float] = (0.0, 0.0)

    def command(self, pan: float, tilt: float) -> None:
        if math.isfinite(pan) and math.isfinite(tilt):
            self.target = (
                min(max(pan, self.pan_min), self.pan_max),
                min(max(tilt, self.tilt_min), self.tilt_max),
            )

    def step(self, dt: float) -> None:
        if self.target is None:
            self.rates = (0.0, 0.0)
            return
        p = toward(self.pan, self.target[0], self.pan_rate * dt)
        t = toward(self.tilt, self.target[1], self.tilt_rate * dt)
        self.rates = ((p - self.pan) / dt, (t - self.tilt) / dt)
        self.pan, self.tilt = p, t


@dataclass
class Coverage:
    """First-seen times of the ground cells of one camera (world grid, ``cell_m``)."""

    bounds: tuple[float, float, float, float]  # xmin, ymin, xmax, ymax (m)
    cell_m: float = 0.5
    seen: NDArray[np.float64] = field(init=False)

    def __post_init__(self) -> None:
        x0, y0, x1, y1 = self.bounds
        self.nx = max(1, math.ceil((x1 - x0) / self.cell_m))
        self.ny = max(1, math.ceil((y1 - y0) / self.cell_m))
        self.xs = x0 + (np.arange(self.nx) + 0.5) * self.cell_m
        self.ys = y0 + (np.arange(self.ny) + 0.5) * self.cell_m
        self.seen = np.full((self.ny, self.nx), np.inf)

    def look(self, footprint_world: NDArray[np.float64], t: float) -> None:
        """Mark the cells inside a world-frame footprint polygon as seen at ``t`` (s)."""
        x0, y0 = self.bounds[0], self.bounds[1]
        c0 = max(0, math.floor((footprint_world[:, 0].min() - x0) / self.cell_m))
        c1 = min(self.nx, math.ceil((footprint_world[:, 0].max() - x0) / self.cell_m) + 1)
        r0 = max(0, math.floor((footprint_world[:, 1].min() - y0) / self.cell_m))
        r1 = min(self.ny, math.ceil((footprint_world[:, 1].max() - y0) / self.cell_m) + 1)
        if c1 <= c0 or r1 <= r0:
            return
        inside = fill_polygon(self.xs[c0:c1], self.ys[r0:r1], footprint_world)
        sub = self.seen[r0:r1, c0:c1]
        sub[inside & (sub > t)] = t

    def area_seen(self) -> float:
        """Ground area seen so far (m²)."""
        return float(np.isfinite(self.seen).sum()) * self.cell_m * self.cell_m

    def first_seen(self, x: NDArray[np.float64], y: NDArray[np.float64]) -> NDArray[np.float64]:
        """First-seen time of world points (inf: never, or outside the bounds)."""
        ix = np.floor((np.asarray(x) - self.bounds[0]) / self.cell_m).astype(np.intp)
        iy = np.floor((np.asarray(y) - self.bounds[1]) / self.cell_m).astype(np.intp)
        ok = (ix >= 0) & (ix < self.nx) & (iy >= 0) & (iy < self.ny)
        out = np.full(ix.shape, np.inf)
        out[ok] = self.seen[iy[ok], ix[ok]]
        return out

    def route_seen(self, trajectory: NDArray[np.float64], lead_m: float = 2.0) -> float:
        """Fraction of the driven route seen while the vehicle was ``lead_m`` short of it.

        ``trajectory`` is (N, 3): x, y, t. Route points are taken every ``cell_m`` of
        path length; a point at path length ``s`` counts when its first-seen time is
        at or before the time the vehicle was at ``s - lead_m`` (points within
        ``lead_m`` of the start are left out)."""
        if len(trajectory) < 2:
            return 0.0
        xy, t = trajectory[:, :2], trajectory[:, 2]
        s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
        if s[-1] <= lead_m:
            return 0.0
        at = np.arange(lead_m, s[-1], self.cell_m)
        px = np.interp(at, s, xy[:, 0])
        py = np.interp(at, s, xy[:, 1])
        due = np.interp(at - lead_m, s, t)
        return float(np.mean(self.first_seen(px, py) <= due))

    def obstacle_first_seen(
        self, trajectory: NDArray[np.float64], outlines: list[NDArray[np.float64]]
    ) -> list[float]:
        """Per obstacle outline (world polygon, or sampled circle): the vehicle's
        distance to it when any of its cells was first seen; 0 when never seen."""
        out = []
        for poly in outlines:
            x0, x1 = poly[:, 0].min(), poly[:, 0].max()
            y0, y1 = poly[:, 1].min(), poly[:, 1].max()
            gx = np.arange(x0, x1 + self.cell_m, self.cell_m / 2, dtype=np.float64)
            gy = np.arange(y0, y1 + self.cell_m, self.cell_m / 2, dtype=np.float64)
            inside = fill_polygon(gx, gy, poly)
            mx, my = np.meshgrid(gx, gy)
            pts_x = np.concatenate([mx[inside], poly[:, 0]])
            pts_y = np.concatenate([my[inside], poly[:, 1]])
            times = self.first_seen(pts_x, pts_y)
            k = int(np.argmin(times))
            if not math.isfinite(times[k]):
                out.append(0.0)
                continue
            i = min(int(np.searchsorted(trajectory[:, 2], times[k])), len(trajectory) - 1)
            vx, vy = trajectory[i, 0], trajectory[i, 1]
            out.append(float(np.min(np.hypot(poly[:, 0] - vx, poly[:, 1] - vy))))
        return out


def sweep_pan(t: float, amplitude: float, period: float) -> float:
    """A triangle wave between ``-amplitude`` and ``+amplitude`` (rad), ``period`` s."""
    phase = (t / period) % 1.0
    return amplitude * (4 * phase - 1 if phase < 0.5 else 3 - 4 * phase)


def world_footprint(
    model: HeadModel, pan: float, tilt: float, x: float, y: float, theta: float
) -> NDArray[np.float64]:
    """The footprint of a camera at (pan, tilt) on a vehicle at (x, y, theta), world frame."""
    return points_to_world_frame(model.footprint(pan, tilt, samples=4), x, y, theta)
