"""The field-of-regard arbiter (the paper's second scheme): where a pan-tilt camera looks.

Behaviors vote for ground regions (:class:`~damn.messages.RegionVotes`:
world-frame polygons, each with a value in [-1, +1]: look toward the goal,
don't look at known obstacles, look next to what is already mapped ...). The
core keeps them in a world-fixed vote map, re-expresses the map in the
vehicle frame every cycle, maps it into pan-tilt space and arbitrates there,
then keeps the camera on the chosen ground point as the vehicle moves.

1. **Vote map** (:class:`VoteMap`): a square window of ``map_size_m`` at
   ``cell_m``, fixed in the world and recentred (by whole cells) when the
   vehicle is more than ``recentre_m`` from its centre. One layer per
   behavior: its newest valid vote rasterized (cells whose centre is inside a
   polygon get the region's value; overlapping regions of one vote: the
   larger magnitude). A new vote replaces the behavior's layer; an expired
   one (``ttl_s``) stops counting, as in every arbiter.
2. **Pan-tilt space** (:class:`RegardScorer`): every map cell within
   ``[range_min, range_max]`` of the camera is binned by its bearing from the
   mount (``az_bin_deg``) and its depression below the horizon
   (``el_bin_deg``), weighted by its area. Panning turns the camera about z,
   so for each candidate tilt the score over all pans is one circular
   cross-correlation of that histogram with the camera's kernel: the pinhole
   image (``hfov`` x ``vfov``) seen from pan 0, each cell weighted toward the
   image centre by ``(1 - (u / (hfov/2))^2) (1 - (v / (vfov/2))^2)`` (``u``, ``v``:
   its angles from the optical axis; without it many candidates tie). The
   correlation is done with FFTs, for every behavior at once.
3. **Candidates** over a (pan, tilt) grid (``pan_step_deg`` x
   ``tilt_step_deg`` within the limits): the fused score is the weighted mean
   of the behaviors' scores, weights renormalized over the valid behaviors,
   scaled so a footprint full of +1 votes scores about 1. Then 2-D Gaussian
   smoothing (``smoothing_sigma_bins`` along pan, ``tilt_smoothing_sigma_bins``
   along tilt: the kernel is already broad along tilt, and more smoothing there
   pulls a peak near the tilt limit onto it) and a 2-D sub-bin peak.
4. **Choice with a margin**: the winner's ground point (optical axis on the
   ground) becomes the held target; a new winner replaces it only when it
   beats the held target's current score by ``switch_margin`` (a fraction)
   and the head has had time to get there and settle (slew at the pan/tilt
   rates plus ``settle_s``). No positive score, or no valid vote: the default
   look direction (``default_pan_deg``, ``default_tilt_deg``).
5. **Hold loop**: the node cycles at its ``rate_hz`` (e.g. 10 Hz); the core
   arbitrates at ``arbitrate_hz`` (e.g. 2.5 Hz) and on every other cycle only
   re-aims at the held world point from the current pose, so the camera keeps
   pointing at it while the vehicle drives and turns.

Every arbitration cycle reports (``report/<name>``): axes (pan, tilt), the
fused and smoothed score grids, the chosen index, ``decision`` (``pan``,
``tilt``, ``target_x``, ``target_y`` world, ``score``) and per behavior its
score grid (``votes``) and its weighted ``contribution`` to the chosen score.
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import msgspec
import numpy as np
from numpy.typing import NDArray
from pydantic import Field, model_validator

from damn.camera import HeadModel, fill_polygon
from damn.fusion import interpolate_peak2d, smooth2d
from damn.geometry import wrap_angle
from damn.messages import (
    BehaviorEntry,
    PanTiltCommand,
    Pose2D,
    RegionVotes,
    pack_f32,
    space_spec,
    unpack_f32,
)
from damn.spaces import CommandSpace, GridSpace

from .core import ArbiterCore, CoreConfig, Decision

MIN_SCORE = 1e-6
"""A best score at or below this (FFT round-off is ~1e-16) means nothing worth looking at."""


class RegardConfig(CoreConfig):
    """The head model, the candidates, the map and the choice (``[arbiters.regard]``)."""

    # The head model.
    height_m: float = Field(1.5, gt=0, allow_inf_nan=False, description="camera above ground")
    mount_x_m: float = Field(0.0, allow_inf_nan=False)
    mount_y_m: float = Field(0.0, allow_inf_nan=False)
    hfov_deg: float = Field(60.0, gt=0, lt=180, allow_inf_nan=False)
    vfov_deg: float = Field(40.0, gt=0, lt=180, allow_inf_nan=False)
    range_min_m: float = Field(0.5, ge=0, allow_inf_nan=False)
    range_max_m: float = Field(25.0, gt=0, allow_inf_nan=False, description="useful range")
    pan_min_deg: float = Field(-170.0, ge=-180, le=180, allow_inf_nan=False)
    pan_max_deg: float = Field(170.0, ge=-180, le=180, allow_inf_nan=False)
    tilt_min_deg: float = Field(0.0, ge=-89, le=89, allow_inf_nan=False, description="+ is down")
    tilt_max_deg: float = Field(60.0, ge=-89, le=89, allow_inf_nan=False)
    pan_rate_dps: float = Field(90.0, gt=0, allow_inf_nan=False)
    tilt_rate_dps: float = Field(60.0, gt=0, allow_inf_nan=False)
    settle_s: float = Field(0.3, ge=0, allow_inf_nan=False)
    # The candidates.
    pan_step_deg: float = Field(5.0, gt=0, allow_inf_nan=False)
    tilt_step_deg: float = Field(5.0, gt=0, allow_inf_nan=False)
    az_bin_deg: float = Field(1.0, gt=0, le=10, allow_inf_nan=False)
    el_bin_deg: float = Field(1.0, gt=0, le=10, allow_inf_nan=False)
    # The map.
    cell_m: float = Field(0.5, gt=0, allow_inf_nan=False)
    map_size_m: float = Field(100.0, gt=0, allow_inf_nan=False)
    recentre_m: float = Field(10.0, gt=0, allow_inf_nan=False)
    # The choice.
    arbitrate_hz: float = Field(2.5, gt=0, allow_inf_nan=False)
    smoothing_sigma_bins: float = Field(1.0, ge=0, allow_inf_nan=False, description="along pan")
    tilt_smoothing_sigma_bins: float = Field(0.5, ge=0, allow_inf_nan=False)
    switch_margin: float = Field(0.1, ge=0, allow_inf_nan=False)
    default_pan_deg: float = Field(0.0, allow_inf_nan=False)
    default_tilt_deg: float = Field(20.0, allow_inf_nan=False)

    @model_validator(mode="after")
    def _ordered(self) -> RegardConfig:
        if not self.pan_min_deg < self.pan_max_deg:
            raise ValueError(f"pan_min_deg {self.pan_min_deg} must be < pan_max_deg")
        if not self.tilt_min_deg < self.tilt_max_deg:
            raise ValueError(f"tilt_min_deg {self.tilt_min_deg} must be < tilt_max_deg")
        if not self.range_min_m < self.range_max_m:
            raise ValueError(f"range_min_m {self.range_min_m} must be < range_max_m")
        if self.map_size_m / self.cell_m > 4000:
            raise ValueError("map_size_m / cell_m must be at most 4000 cells a side")
        return self

    def head(self) -> HeadModel:
        return HeadModel(
            height=self.height_m,
            mount_x=self.mount_x_m,
            mount_y=self.mount_y_m,
            hfov=math.radians(self.hfov_deg),
            vfov=math.radians(self.vfov_deg),
            range_min=self.range_min_m,
            range_max=self.range_max_m,
        )

    def grid(self) -> GridSpace:
        """The (pan, tilt) candidates, in radians."""

        def axis(kind: str, lo: float, hi: float, step: float) -> CommandSpace:
            n = max(2, round((hi - lo) / step) + 1)
            return CommandSpace(kind=kind, lo=math.radians(lo), hi=math.radians(hi), n=n)

        return GridSpace(
            axis("pan", self.pan_min_deg, self.pan_max_deg, self.pan_step_deg),
            axis("tilt", self.tilt_min_deg, self.tilt_max_deg, self.tilt_step_deg),
        )


# =========================================================================== the vote map


class VoteMap:
    """A world-fixed square window of cells with one raster layer per behavior."""

    def __init__(self, cell_m: float, size_m: float, recentre_m: float) -> None:
        self.cell = float(cell_m)
        self.n = max(1, round(size_m / cell_m))
        self.recentre_m = float(recentre_m)
        self.ix0: int | None = None
        self.iy0 = 0
        self.layers: dict[str, tuple[tuple[str, int, int], NDArray[np.float32]]] = {}
        self.rasterized = 0
        self.recentred = 0

    @property
    def xs(self) -> NDArray[np.float64]:
        """World x of the cell centres (columns)."""
        return (float(self.ix0 or 0) + np.arange(self.n, dtype=np.float64) + 0.5) * self.cell

    @property
    def ys(self) -> NDArray[np.float64]:
        """World y of the cell centres (rows)."""
        return (float(self.iy0) + np.arange(self.n, dtype=np.float64) + 0.5) * self.cell

    def centre(self) -> tuple[float, float]:
        half = self.n / 2
        return ((self.ix0 or 0) + half) * self.cell, (self.iy0 + half) * self.cell

    def follow(self, x: float, y: float) -> bool:
        """Recentre on ``(x, y)`` when it is more than ``recentre_m`` from the centre
        (the layers are rasterized again on their next use)."""
        if self.ix0 is not None:
            cx, cy = self.centre()
            if math.hypot(x - cx, y - cy) <= self.recentre_m:
                return False
        self.ix0 = math.floor(x / self.cell) - self.n // 2
        self.iy0 = math.floor(y / self.cell) - self.n // 2
        self.layers.clear()
        self.recentred += 1
        return True

    def keep_only(self, names: set[str]) -> None:
        for name in set(self.layers) - names:
            del self.layers[name]

    def layer(self, name: str, vote: RegionVotes) -> NDArray[np.float32]:
        """The raster of ``name``'s vote (cached until the vote or the window changes)."""
        h = vote.header
        ident = (h.instance, h.seq, h.stamp_ns)
        got = self.layers.get(name)
        if got is not None and got[0] == ident:
            return got[1]
        grid = self.rasterize(vote)
        self.layers[name] = (ident, grid)
        return grid

    def rasterize(self, vote: RegionVotes) -> NDArray[np.float32]:
        """The vote's regions on the window: a cell whose centre is inside a region gets
        its value; where regions overlap, the larger magnitude (on a tie, the region
        listed first). Regions are painted in increasing magnitude, so each is one
        assignment; an axis-aligned rectangle is its bounding box (no scanline)."""
        grid = np.zeros((self.n, self.n), dtype=np.float32)
        regions = vote.regions
        if not regions:
            self.rasterized += 1
            return grid
        values = np.array([r.value for r in regions], dtype=np.float64)
        sizes = np.array([len(r.points) // 8 for r in regions])
        flat = unpack_f32(b"".join(r.points for r in regions)).reshape(-1, 2)
        starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
        lo = np.stack(
            [np.minimum.reduceat(flat[:, 0], starts), np.minimum.reduceat(flat[:, 1], starts)], 1
        )
        hi = np.stack(
            [np.maximum.reduceat(flat[:, 0], starts), np.maximum.reduceat(flat[:, 1], starts)], 1
        )
        # Axis-aligned rectangles (4 vertices, every edge horizontal or vertical).
        box = sizes == 4
        if box.any():
            quads = np.stack([flat[starts[box] + k] for k in range(4)], axis=1)  # (K, 4, 2)
            d = np.roll(quads, -1, axis=1) - quads
            box[box] = np.all((d[:, :, 0] == 0) ^ (d[:, :, 1] == 0), axis=1)
        x0 = (self.ix0 or 0) + 0.5  # the first centre, in cells
        y0 = self.iy0 + 0.5
        # Cells whose centre is in [lo, hi]: first centre >= lo, last centre <= hi.
        c0 = np.clip(np.ceil(lo[:, 0] / self.cell - x0), 0, self.n).astype(np.intp)
        c1 = np.clip(np.floor(hi[:, 0] / self.cell - x0) + 1, 0, self.n).astype(np.intp)
        r0 = np.clip(np.ceil(lo[:, 1] / self.cell - y0), 0, self.n).astype(np.intp)
        r1 = np.clip(np.floor(hi[:, 1] / self.cell - y0) + 1, 0, self.n).astype(np.intp)
        order = np.lexsort((-np.arange(len(regions)), np.abs(values)))
        keep = order[((c1 > c0) & (r1 > r0))[order]]  # regions that reach the window
        xs, ys = self.xs, self.ys
        # Plain Python numbers in the loop: indexing numpy scalars costs more than painting.
        rows = zip(
            keep.tolist(),
            c0[keep].tolist(),
            c1[keep].tolist(),
            r0[keep].tolist(),
            r1[keep].tolist(),
            values[keep].tolist(),
            box[keep].tolist(),
            strict=True,
        )
        for i, a, b, lo_r, hi_r, value, is_box in rows:
            sub = grid[lo_r:hi_r, a:b]
            if is_box:
                sub[...] = value
            else:
                poly = flat[starts[i] : starts[i] + sizes[i]]
                sub[fill_polygon(xs[a:b], ys[lo_r:hi_r], poly)] = value
        self.rasterized += 1
        return grid


# =========================================================================== pan-tilt space


class RegardScorer:
    """Scores ground cells for every (pan, tilt) candidate: see the module's step 2."""

    def __init__(self, head: HeadModel, grid: GridSpace, az_bin: float, el_bin: float) -> None:
        self.head = head
        self.grid = grid
        self.naz = max(8, round(2 * math.pi / az_bin))
        self.az_bin = 2 * math.pi / self.naz
        self.el_bin = float(el_bin)
        self.tilts = grid.y.values
        # Depressions (below the horizon) the ground can be seen at, within range.
        dep_hi = math.atan2(head.height, max(head.range_min, 1e-3))
        dep_lo = math.atan2(head.height, head.range_max)
        self.d0 = math.floor(dep_lo / el_bin)
        self.nd = max(1, math.ceil(dep_hi / el_bin) - self.d0)
        dep = (self.d0 + np.arange(self.nd) + 0.5) * el_bin
        lower = (self.d0 + np.arange(self.nd + 1)) * el_bin  # each bin's lower depression
        with np.errstate(divide="ignore"):
            edges = head.height / np.tan(lower)  # r where a bin starts (inf for 0)
        self.r_edges = np.ascontiguousarray(edges[::-1], dtype=np.float32)  # ascending
        rel = np.arange(self.naz) * self.az_bin  # relative bearing of bin m: m * az_bin
        r = head.height / np.tan(dep)
        dx = np.cos(rel)[:, None] * r[None, :]
        dy = np.sin(rel)[:, None] * r[None, :]
        kernels = np.empty((len(self.tilts), self.naz, self.nd))
        for i, t in enumerate(self.tilts):
            u, v, front = head.image_coords(dx, dy, 0.0, float(t))
            qu = np.clip(1.0 - (u / (head.hfov / 2)) ** 2, 0.0, None)
            qv = np.clip(1.0 - (v / (head.vfov / 2)) ** 2, 0.0, None)
            kernels[i] = np.where(front, qu * qv, 0.0)
        self.kernels = kernels
        fk = np.conj(np.fft.rfft(kernels, axis=1))  # (tilts, freq, dep)
        self.fk_t = np.ascontiguousarray(fk.transpose(1, 2, 0))  # (freq, dep, tilts)
        # Linear interpolation of the circular pan axis at the candidate pans.
        f = np.mod(grid.x.values / self.az_bin, self.naz)
        self.pan_i0 = np.floor(f).astype(np.intp) % self.naz
        self.pan_i1 = (self.pan_i0 + 1) % self.naz
        self.pan_w = f - np.floor(f)
        # Scale: the score of a footprint full of +1 votes at the best tilt is about 1.
        self.norm = 1.0
        self.norm = float(self.full_score().max()) or 1.0

    def full_score(self) -> NDArray[np.float64]:
        """Scores of a ground covered with +1 everywhere within range (for the scale)."""
        step = 0.25
        c = np.arange(-self.head.range_max, self.head.range_max, step) + step / 2
        gx, gy = np.meshgrid(c, c)
        hist = self.histogram(gx.ravel(), gy.ravel(), [np.full(gx.size, step * step)])
        out: NDArray[np.float64] = self.scores(hist)[0]
        return out

    def bins(
        self, dx: NDArray[np.float64], dy: NDArray[np.float64]
    ) -> tuple[NDArray[np.intp], NDArray[np.bool_]]:
        """Flat (bearing, depression) bin of ground points relative to the mount
        (vehicle frame), and which are within range."""
        # float32 is plenty for 1-degree bins, and several times faster here.
        x = np.asarray(dx, dtype=np.float32)
        y = np.asarray(dy, dtype=np.float32)
        r = np.hypot(x, y)
        ok = (r >= self.head.range_min) & (r <= self.head.range_max) & (r > 1e-6)
        ia = np.rint(np.arctan2(y, x) * np.float32(1 / self.az_bin)).astype(np.intp) % self.naz
        # Depression bin j holds ranges (r_edge[j + 1], r_edge[j]]: a search, no arctan.
        idp = self.nd - np.searchsorted(self.r_edges, r, side="left")
        ok &= (idp >= 0) & (idp < self.nd)
        return ia * self.nd + np.clip(idp, 0, self.nd - 1), ok

    def histogram(
        self,
        dx: NDArray[np.float64],
        dy: NDArray[np.float64],
        weights: list[NDArray[Any]],
    ) -> NDArray[np.float64]:
        """(layers, bearing, depression) sums of ``weights`` (one array per layer)."""
        idx, ok = self.bins(dx, dy)
        idx = idx[ok]
        size = self.naz * self.nd
        out = np.empty((len(weights), self.naz, self.nd))
        for k, w in enumerate(weights):
            out[k] = np.bincount(idx, weights=np.asarray(w)[ok], minlength=size).reshape(
                self.naz, self.nd
            )
        return out

    def scores(self, hist: NDArray[np.float64]) -> NDArray[np.float64]:
        """(layers, pan, tilt) scores of histograms (layers, bearing, depression)."""
        fh = np.fft.rfft(hist, axis=1)  # (layers, freq, dep)
        g = np.matmul(fh.transpose(1, 0, 2), self.fk_t)  # (freq, layers, tilts), batched
        s = np.fft.irfft(g, n=self.naz, axis=0).transpose(1, 2, 0)  # (layers, tilts, bearing)
        at = s[:, :, self.pan_i0] * (1 - self.pan_w) + s[:, :, self.pan_i1] * self.pan_w
        out: NDArray[np.float64] = np.transpose(at, (0, 2, 1)) / self.norm
        return out


# =========================================================================== the core


class RegardCore(ArbiterCore):
    """Fuses RegionVotes into a PanTiltCommand on ``cmd/<name>`` (see the module)."""

    vote_type = RegionVotes
    command_type = PanTiltCommand
    config_type = RegardConfig
    pose_sensitive: ClassVar[bool] = False  # world-frame votes stay true as the vehicle moves
    config: RegardConfig

    def __init__(self, name: str, config: RegardConfig | dict[str, Any] | None = None) -> None:
        super().__init__(name, config)
        c = self.config
        self.head = c.head()
        self.grid = c.grid()
        self.axes = [space_spec(self.grid.x), space_spec(self.grid.y)]
        self.scorer = RegardScorer(
            self.head, self.grid, math.radians(c.az_bin_deg), math.radians(c.el_bin_deg)
        )
        self.map = VoteMap(c.cell_m, c.map_size_m, c.recentre_m)
        self.period_ns = round(1e9 / c.arbitrate_hz)
        self.last_arbitration_ns: int | None = None
        self.target: tuple[float, float] | None = None  # the held world point
        self.target_since_ns = 0
        self.hold_until_ns = 0
        self.valid: list[str] = []
        self.arbitrations = 0
        self.switches = 0
        self.last_scores: NDArray[np.float64] | None = None  # (behaviors, pan, tilt)

    # -- pointing ----------------------------------------------------------------

    def _clip(self, pan: float, tilt: float) -> tuple[float, float]:
        g = self.grid
        pan = min(max(wrap_angle(pan), g.x.lo), g.x.hi)
        return pan, min(max(tilt, g.y.lo), g.y.hi)

    def default(self) -> tuple[float, float]:
        c = self.config
        return self._clip(math.radians(c.default_pan_deg), math.radians(c.default_tilt_deg))

    def to_vehicle(self, pose: Pose2D, x: float, y: float) -> tuple[float, float]:
        dx, dy = x - pose.x, y - pose.y
        c, s = math.cos(pose.theta), math.sin(pose.theta)
        return c * dx + s * dy, -s * dx + c * dy

    def to_world(self, pose: Pose2D, x: float, y: float) -> tuple[float, float]:
        c, s = math.cos(pose.theta), math.sin(pose.theta)
        return pose.x + c * x - s * y, pose.y + s * x + c * y

    def aim(self, pose: Pose2D) -> tuple[float, float]:
        """Pan and tilt toward the held world point from ``pose`` (default: none held)."""
        if self.target is None:
            return self.default()
        return self._clip(*self.head.aim(*self.to_vehicle(pose, *self.target)))

    def _command(self, now_ns: int, pan: float, tilt: float) -> PanTiltCommand:
        return PanTiltCommand(source=self.name, seq=self.seq, stamp_ns=now_ns, pan=pan, tilt=tilt)

    # -- deciding ----------------------------------------------------------------

    def decide(self, now_ns: int, pose: Pose2D | None) -> Decision:
        self.seq += 1
        due = (
            self.last_arbitration_ns is None or now_ns - self.last_arbitration_ns >= self.period_ns
        )
        if not due:
            if pose is None:
                return Decision()
            return Decision({self.name: self._command(now_ns, *self.aim(pose))}, [], self.valid)
        self.last_arbitration_ns = now_ns
        self.arbitrations += 1
        entries, valid = self.entries(now_ns, pose, with_votes=False)
        self.map.keep_only(set(self.store.kept))
        if pose is None:
            rep = self.report(now_ns, "no_pose", behaviors=entries, axes=self.axes)
            return Decision.single(self.name, None, rep, [])
        if not valid:
            self.target = None
            self.valid = []
            pan, tilt = self.default()
            rep = self.report(
                now_ns,
                "no_valid_votes",
                behaviors=entries,
                axes=self.axes,
                decision={"pan": pan, "tilt": tilt, "score": 0.0},
            )
            return Decision.single(self.name, self._command(now_ns, pan, tilt), rep, [])
        return self._arbitrate(now_ns, pose, entries, valid)

    def behavior_scores(
        self, pose: Pose2D, votes: list[RegionVotes], names: list[str]
    ) -> NDArray[np.float64]:
        """(behaviors, pan, tilt) scores of the votes for the vehicle at ``pose``."""
        vm, head = self.map, self.head
        vm.follow(pose.x, pose.y)
        mx, my = self.to_world(pose, head.mount_x, head.mount_y)
        reach = head.range_max + vm.cell
        xs, ys = vm.xs, vm.ys
        c0, c1 = np.searchsorted(xs, [mx - reach, mx + reach])
        r0, r1 = np.searchsorted(ys, [my - reach, my + reach])
        layers = [vm.layer(n, v)[r0:r1, c0:c1] for n, v in zip(names, votes, strict=True)]
        gx, gy = np.meshgrid(xs[c0:c1] - mx, ys[r0:r1] - my)
        c, s = math.cos(pose.theta), math.sin(pose.theta)
        dx = (c * gx + s * gy).ravel()
        dy = (-s * gx + c * gy).ravel()
        area = vm.cell * vm.cell
        hist = self.scorer.histogram(dx, dy, [layer.ravel() * area for layer in layers])
        return self.scorer.scores(hist)

    def _arbitrate(
        self,
        now_ns: int,
        pose: Pose2D,
        entries: list[BehaviorEntry],
        valid: list[tuple[str, Any, float]],
    ) -> Decision:
        c = self.config
        names = [n for n, _, _ in valid]
        weights = np.array([w for _, _, w in valid])
        per = self.behavior_scores(pose, [k.msg for _, k, _ in valid], names)
        self.last_scores = per
        share = weights / weights.sum()
        fused = np.tensordot(share, per, axes=1)
        smoothed = smooth2d(fused, (c.smoothing_sigma_bins, c.tilt_smoothing_sigma_bins))
        peak = interpolate_peak2d(smoothed)
        best = peak.value
        at_pan, at_tilt = peak.position
        self._choose(now_ns, pose, (at_pan, at_tilt), best, smoothed)
        pan, tilt = self.aim(pose)
        fp, ft = self.grid.index_of(pan, tilt)
        chosen = (
            min(max(round(fp), 0), self.grid.x.n - 1),
            min(max(round(ft), 0), self.grid.y.n - 1),
        )
        by_name = dict(zip(names, range(len(names)), strict=True))
        lines = []
        for e in entries:
            k = by_name.get(e.name)
            if k is None:
                lines.append(e)
                continue
            contribution = float(share[k] * _bilinear(per[k], fp, ft))
            lines.append(
                msgspec.structs.replace(
                    e, votes=pack_f32(per[k].ravel()), contribution=contribution
                )
            )
        decision = {"pan": pan, "tilt": tilt, "score": float(_bilinear(smoothed, fp, ft))}
        if self.target is not None:
            decision["target_x"], decision["target_y"] = self.target
        self.valid = names
        rep = self.report(
            now_ns,
            "ok",
            behaviors=lines,
            axes=self.axes,
            weighted=pack_f32(fused.ravel()),
            smoothed=pack_f32(smoothed.ravel()),
            chosen_index=list(chosen),
            decision=decision,
            latency_s=self.latency(now_ns, names),
        )
        return Decision({self.name: self._command(now_ns, pan, tilt)}, [rep], names)

    def _choose(
        self,
        now_ns: int,
        pose: Pose2D,
        position: tuple[float, float],
        best: float,
        smoothed: NDArray[np.float64],
    ) -> None:
        """Keep or replace the held target (the margin and the dwell)."""
        if best <= MIN_SCORE:
            self.target = None  # nothing worth looking at: the default direction
            return
        pan, tilt = self.grid.value_at(*position)
        candidate = self.to_world(pose, *self.head.ground_point(pan, tilt))
        if self.target is not None:
            hp, ht = self.aim(pose)
            held = _bilinear(smoothed, *self.grid.index_of(hp, ht))
            if held > MIN_SCORE and (
                best <= held + self.config.switch_margin * abs(held) or now_ns < self.hold_until_ns
            ):
                return
        old = self.aim(pose)
        self.target = candidate
        self.switches += 1
        new = self.aim(pose)
        c = self.config
        slew = max(
            abs(new[0] - old[0]) / math.radians(c.pan_rate_dps),
            abs(new[1] - old[1]) / math.radians(c.tilt_rate_dps),
        )
        self.target_since_ns = now_ns
        self.hold_until_ns = now_ns + round((slew + c.settle_s) * 1e9)


def _bilinear(a: NDArray[np.float64], fx: float, fy: float) -> float:
    """``a`` at a fractional index, clamped to its edges."""
    nx, ny = a.shape
    fx = min(max(fx, 0.0), nx - 1.0)
    fy = min(max(fy, 0.0), ny - 1.0)
    x0, y0 = min(int(fx), nx - 2) if nx > 1 else 0, min(int(fy), ny - 2) if ny > 1 else 0
    tx, ty = fx - x0, fy - y0
    x1, y1 = min(x0 + 1, nx - 1), min(y0 + 1, ny - 1)
    return float(
        a[x0, y0] * (1 - tx) * (1 - ty)
        + a[x1, y0] * tx * (1 - ty)
        + a[x0, y1] * (1 - tx) * ty
        + a[x1, y1] * tx * ty
    )
