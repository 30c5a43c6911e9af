"""Camera-head geometry on the ground plane (layer 1: pure numpy).

A pan-tilt camera sits at ``(mount_x, mount_y)`` in the vehicle frame (x
forward, y left, m), ``height`` metres above flat ground. Angles follow
``PanTiltCommand``: pan about z, positive left; tilt positive *down* (a
right-hand rotation about y with y left, REP-103), so a camera looking 30°
down has ``tilt = +30°``. The camera is a pinhole with fields of view
``hfov`` x ``vfov``.

- :meth:`HeadModel.footprint`: the field of regard, the image's outline on
  the ground, clipped at ``range_max`` (rays at or above the horizon, or
  meeting the ground farther away, end ``range_max`` from the mount along
  their ground direction).
- :meth:`HeadModel.image_coords`: where ground points fall in the image
  (angles from the optical axis), for scoring with centre weighting.
- :meth:`HeadModel.aim` / :meth:`HeadModel.ground_point`: the pan and tilt
  that look at a ground point, and the ground point on the optical axis.
- :func:`fill_polygon`: which cells of a regular grid have their centre inside
  a polygon (scanline, even-odd), for rasterizing field-of-regard votes.

Worked example (``tests/test_regard.py``): height 2 m, 60° x 40°, pan 0, tilt
30° down: the footprint's corners are (1.678, ±1.416) m and (11.343, ±6.249) m,
since the image's bottom and top edges look 50° and 10° down (2 / tan 50° =
1.678, 2 / tan 10° = 11.343) and the corner rays spread sideways by tan 30°.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray


def _check(name: str, value: float, *, lo: float = 0.0, hi: float = math.inf) -> None:
    if not (math.isfinite(value) and lo < value < hi):
        raise ValueError(f"{name} must be in ({lo:g}, {hi:g}), got {value!r}")


@dataclass(frozen=True, slots=True)
class HeadModel:
    """Where a camera head is and what it sees (SI units, radians)."""

    height: float = 1.5
    mount_x: float = 0.0
    mount_y: float = 0.0
    hfov: float = math.radians(60.0)
    vfov: float = math.radians(40.0)
    range_min: float = 0.5
    range_max: float = 25.0

    def __post_init__(self) -> None:
        _check("height", self.height)
        _check("hfov", self.hfov, hi=math.pi)
        _check("vfov", self.vfov, hi=math.pi)
        _check("range_max", self.range_max)
        if not (math.isfinite(self.range_min) and 0.0 <= self.range_min < self.range_max):
            raise ValueError(f"range_min must be in [0, range_max), got {self.range_min!r}")
        if not (math.isfinite(self.mount_x) and math.isfinite(self.mount_y)):
            raise ValueError("mount_x and mount_y must be finite")

    # -- the camera's axes -------------------------------------------------------

    def axes(self, pan: float, tilt: float) -> NDArray[np.float64]:
        """Rows: forward (optical axis), left, up, as unit vectors in the vehicle frame."""
        cp, sp, ct, st = math.cos(pan), math.sin(pan), math.cos(tilt), math.sin(tilt)
        return np.array(
            [
                [ct * cp, ct * sp, -st],  # optical axis: tilt down lowers it
                [-sp, cp, 0.0],  # image left
                [st * cp, st * sp, ct],  # image up
            ]
        )

    def image_coords(
        self, dx: ArrayLike, dy: ArrayLike, pan: float, tilt: float
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]:
        """Angles (rad) of ground points from the optical axis: ``(left, up, in_front)``.

        ``dx``, ``dy`` are ground points relative to the mount (vehicle frame). A
        point is in the image when ``in_front`` and ``|left| <= hfov/2``,
        ``|up| <= vfov/2``; the angles are ``atan`` of the pinhole coordinates.
        """
        x = np.asarray(dx, dtype=np.float64)
        y = np.asarray(dy, dtype=np.float64)
        f, left, up = self.axes(pan, tilt)
        z = -self.height
        zc = f[0] * x + f[1] * y + f[2] * z
        front = zc > 1e-9
        safe = np.where(front, zc, 1.0)
        u = np.arctan((left[0] * x + left[1] * y) / safe)
        v = np.arctan((up[0] * x + up[1] * y + up[2] * z) / safe)
        return u, v, front

    def in_view(self, dx: ArrayLike, dy: ArrayLike, pan: float, tilt: float) -> NDArray[np.bool_]:
        """Which ground points (relative to the mount) are in the image and within range."""
        u, v, front = self.image_coords(dx, dy, pan, tilt)
        r = np.hypot(np.asarray(dx, dtype=np.float64), np.asarray(dy, dtype=np.float64))
        return (
            front
            & (np.abs(u) <= self.hfov / 2)
            & (np.abs(v) <= self.vfov / 2)
            & (r >= self.range_min)
            & (r <= self.range_max)
        )

    # -- the footprint -----------------------------------------------------------

    def footprint(self, pan: float, tilt: float, samples: int = 1) -> NDArray[np.float64]:
        """The field of regard in the vehicle frame: an (N, 2) polygon, counter-clockwise.

        With ``samples=1`` the four image corners: near right, far right, far left,
        near left. ``samples=k`` puts ``k`` points on each image edge (a better
        outline where ``range_max`` clips it).
        """
        if samples < 1:
            raise ValueError(f"samples must be >= 1, got {samples}")
        tu, tv = math.tan(self.hfov / 2), math.tan(self.vfov / 2)
        s = np.linspace(-1.0, 1.0, samples + 1)[:-1] if samples > 1 else np.array([-1.0])
        # Image-plane points (left, up), walking the border counter-clockwise seen
        # from above: bottom edge right->left is near, so go near-right, far-right...
        right = np.column_stack([-tu * np.ones_like(s), tv * s])  # up the right edge
        top = np.column_stack([tu * s, tv * np.ones_like(s)])  # far edge, right to left
        left = np.column_stack([tu * np.ones_like(s), -tv * s])  # down the left edge
        bottom = np.column_stack([-tu * s, -tv * np.ones_like(s)])  # near edge, left to right
        if samples == 1:
            img = np.array([[-tu, -tv], [-tu, tv], [tu, tv], [tu, -tv]])
        else:
            img = np.vstack([right, top, left, bottom])
        f, lf, up = self.axes(pan, tilt)
        rays = f[None, :] + img[:, :1] * lf[None, :] + img[:, 1:] * up[None, :]
        return self._ground(rays)

    def _ground(self, rays: NDArray[np.float64]) -> NDArray[np.float64]:
        """Ground points of rays from the mount, clipped at ``range_max`` (vehicle frame)."""
        out = np.empty((len(rays), 2))
        for i, (rx, ry, rz) in enumerate(rays):
            horiz = math.hypot(rx, ry)
            if horiz < 1e-12:  # straight down
                out[i] = (0.0, 0.0)
                continue
            dist = self.height * horiz / -rz if rz < 0 else math.inf
            dist = min(dist, self.range_max)
            out[i] = (rx / horiz * dist, ry / horiz * dist)
        out[:, 0] += self.mount_x
        out[:, 1] += self.mount_y
        return out

    # -- pointing ----------------------------------------------------------------

    def aim(self, x: float, y: float) -> tuple[float, float]:
        """Pan and tilt (rad) that put a ground point (vehicle frame) on the optical axis."""
        dx, dy = x - self.mount_x, y - self.mount_y
        r = math.hypot(dx, dy)
        return math.atan2(dy, dx), math.atan2(self.height, max(r, 1e-9))

    def ground_point(self, pan: float, tilt: float) -> tuple[float, float]:
        """Where the optical axis meets the ground (vehicle frame), at most ``range_max``
        away and at least ``range_min``."""
        r = self.height / math.tan(tilt) if tilt > 1e-9 else math.inf
        r = min(max(r, self.range_min), self.range_max)
        return self.mount_x + r * math.cos(pan), self.mount_y + r * math.sin(pan)


def fill_polygon(xs: ArrayLike, ys: ArrayLike, polygon: ArrayLike) -> NDArray[np.bool_]:
    """Which cells of the grid with centres ``xs`` (columns) by ``ys`` (rows) lie in
    ``polygon`` (an (N, 2) array, N >= 3, any orientation; even-odd rule).

    Returns a (len(ys), len(xs)) mask. Scanline: for each row the crossings of the
    polygon's edges are sorted and the cells between pairs filled, so the cost is
    rows x edges, not cells x edges.
    """
    xs = np.asarray(xs, dtype=np.float64)
    ys = np.asarray(ys, dtype=np.float64)
    p = np.asarray(polygon, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2 or len(p) < 3:
        raise ValueError(f"polygon must be an (N >= 3, 2) array, got shape {p.shape}")
    mask = np.zeros((len(ys), len(xs)), dtype=bool)
    if not len(xs) or not len(ys):
        return mask
    x0, y0 = p[:, 0], p[:, 1]
    x1, y1 = np.concatenate([x0[1:], x0[:1]]), np.concatenate([y0[1:], y0[:1]])
    rows = np.nonzero((ys >= p[:, 1].min()) & (ys <= p[:, 1].max()))[0]
    if not len(rows):
        return mask
    yc = ys[rows][:, None]
    # Half-open rule on y so a vertex on a scanline counts once.
    crosses = ((y0[None, :] <= yc) & (y1[None, :] > yc)) | (
        (y1[None, :] <= yc) & (y0[None, :] > yc)
    )
    dy = np.where(y1 != y0, y1 - y0, 1.0)
    xcross = x0[None, :] + (yc - y0[None, :]) * ((x1 - x0) / dy)[None, :]
    xcross = np.where(crosses, xcross, np.inf)
    xcross.sort(axis=1)
    # Each row's crossings alternate enter, exit (even-odd). A cell is inside when its
    # centre lies in [enter, exit]: toggle at the first centre >= enter and at the first
    # centre > exit, then the running parity along the row is the mask.
    step = xs[1] - xs[0] if len(xs) > 1 else 1.0
    nx = len(xs)
    k = np.arange(xcross.shape[1])[None, :]
    finite = np.isfinite(xcross)
    safe = np.where(finite, xcross, 0.0)
    col = np.where(
        k % 2 == 0,
        np.ceil((safe - xs[0]) / step - 1e-9),
        np.floor((safe - xs[0]) / step + 1e-9) + 1,
    )
    col = np.clip(col, 0, nx).astype(np.intp)
    toggles = np.zeros((len(rows), nx + 1), dtype=np.int32)
    r_idx = np.broadcast_to(np.arange(len(rows))[:, None], col.shape)
    np.add.at(toggles, (r_idx[finite], col[finite]), 1)
    mask[rows] = (np.cumsum(toggles[:, :nx], axis=1) % 2).astype(bool)
    return mask
