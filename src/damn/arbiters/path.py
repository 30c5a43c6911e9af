"""The path arbiter (the paper's third scheme): map-based utility fusion, maximum expected utility.

Behaviors do not vote for commands: they vote the utility of world locations,
with the uncertainty of their perception (:class:`~damn.messages.UtilityVotes`:
elements at (x, y) in the world frame, utility in [-1, +1], extent ``radius``,
position uncertainty ``sigma``). The core keeps each behavior's newest vote (its
utility map: world frame, so old votes stay true as the vehicle moves; a vote
counts until its ``ttl_s``), and each cycle evaluates, from the vehicle's
current state, the trajectories it can follow, and picks the one of greatest
expected utility. Behaviors need no knowledge of the vehicle's dynamics.

**Vehicle model** (:class:`PathConfig`): speed ``speed_mps`` (the planning and
commanded speed), command latency ``latency_s`` (the commands this core sent in
the last ``latency_s`` are still in flight: they govern the first ``latency_s``
of every rollout), curvature rate limit ``curvature_rate_max``, and a position
uncertainty that grows along the trajectory, ``sigma_v(s) = sigma0_m +
sigma_per_m * s`` (s: distance travelled).

**Candidates**: constant-curvature arcs over ``curvature_bins`` from
``-max_curvature`` to ``+max_curvature``, and two-segment *swerve and return*
candidates (``swerve_s`` at a curvature, then ``swerve_s`` at its opposite,
then straight), so a road can be regained after a detour. Each is rolled out
for ``horizon_s`` at ``dt_s`` (a unicycle; the curvature follows the command
within the rate limit).

**Expected utility.** Element i's utility field is ``U_i exp(-|p - mu_i|^2 /
2 s_i^2)`` with ``s_i^2 = radius^2 + sigma_i^2``. At rollout sample j the
vehicle's position is Gaussian, mean ``x_j``, standard deviation ``sigma_v,j``;
the expectation of the field over it is exact (a Gaussian convolution)::

    E[u_i(p_j)] = U_i p_ij,  p_ij = s_i^2 / (s_i^2 + sigma_v,j^2)
                                    * exp(-|x_j - mu_i|^2 / 2 (s_i^2 + sigma_v,j^2))

An ``event`` element counts once, at the trajectory's best sample
(``U_i max_j p_ij``: an obstacle hit, the goal reached); a ``path`` element per
metre driven (``U_i sum_j p_ij ds_j / S``: a road). A behavior's expected
utility is the sum over its elements; the candidate's is the weighted mean over
the valid behaviors (weights renormalized, as at every arbiter). Event elements
are evaluated exactly, each sample against the elements hashed near it; a path
vote's sum over its elements is a field (:class:`UtilityField`), pre-blurred
once per vote, looked up per sample.

**Choice**: the candidate of maximum expected utility. When an arc wins, the
curvature between its neighbours is refined (``refine`` more rollouts) and a
parabola through the best three gives the command; ties go to the candidate
nearest the current curvature. A winning swerve commands its first segment's
curvature. The command is a :class:`~damn.messages.DriveCommand` on
``cmd/<name>`` (``speed_mps``); the report carries the arcs' expected utility
(``weighted``), each behavior's own (``votes``) and its weighted
``contribution``, and ``decision`` (``curvature``, ``speed``, ``eu``,
``swerve``).
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any, ClassVar

import msgspec
import numpy as np
from numpy.typing import NDArray
from pydantic import Field

from damn.clock import NS
from damn.fusion import interpolate_peak
from damn.messages import (
    BehaviorEntry,
    DriveCommand,
    Message,
    Pose2D,
    UtilityVotes,
    VehicleState,
    pack_f32,
    space_spec,
    unpack_f32,
)
from damn.spaces import curvature_space

from .core import ArbiterCore, CoreConfig, Decision

_CHUNK = 2_000_000  # samples x elements evaluated at once (bounds memory to ~50 MB)


class PathConfig(CoreConfig):
    """The vehicle model, the candidates and the choice (``config`` of the arbiter process)."""

    curvature_bins: int = Field(51, ge=3, le=1001)
    max_curvature: float = Field(0.125, gt=0, allow_inf_nan=False, description="1/m")
    speed_mps: float = Field(1.0, gt=0, allow_inf_nan=False, description="planned and commanded")
    latency_s: float = Field(0.0, ge=0, le=10, allow_inf_nan=False, description="command latency")
    curvature_rate_max: float | None = Field(
        None, gt=0, allow_inf_nan=False, description="1/m/s; None: no limit"
    )
    sigma0_m: float = Field(0.0, ge=0, allow_inf_nan=False)
    sigma_per_m: float = Field(0.0, ge=0, allow_inf_nan=False)
    horizon_s: float = Field(4.0, gt=0, le=60, allow_inf_nan=False)
    dt_s: float = Field(0.05, gt=0, le=1, allow_inf_nan=False)
    swerve: bool = True
    swerve_s: float = Field(1.0, gt=0, allow_inf_nan=False)
    swerve_every: int = Field(5, ge=1, description="a swerve candidate every k-th arc bin")
    refine: int = Field(
        8, ge=0, le=100, description="extra rollouts between the winner's neighbours"
    )
    reach_sigmas: float = Field(4.0, gt=0, allow_inf_nan=False, description="element culling")
    cull_cell_m: float = Field(
        4.0, gt=0, allow_inf_nan=False, description="hash cell for elements of smaller reach"
    )
    output: str | None = Field(
        None, description="command topic: cmd/<output> (default: the arbiter's name)"
    )


class UtilityField:
    """A ``path`` vote's expected-utility field, pre-blurred for the vehicle's position
    uncertainty: on a world grid of step ``h``, for each level sigma_L of ``levels``,

        F_L(x) = sum_i U_i s_i^2 / (s_i^2 + sigma_L^2) exp(-|x - mu_i|^2 / 2 (s_i^2 + sigma_L^2)),

    so a path candidate's expected utility is ``sum_j w_j F(x_j, sigma_j)``, a lookup
    per sample (bilinear in x, linear in sigma between levels) instead of a sum over the
    elements. Built once per vote (the arbiter caches it); exact at the grid nodes, with
    ``h`` at most a quarter of the narrowest element's spread (bilinear: about 1 %)."""

    def __init__(
        self,
        vote: UtilityVotes,
        levels: NDArray[np.float64],
        reach_sigmas: float,
        max_cells: int = 4_000_000,
    ) -> None:
        u = unpack_f32(vote.utility)
        keep = u != 0
        mx, my, u = unpack_f32(vote.x)[keep], unpack_f32(vote.y)[keep], u[keep]
        s2 = vote.radius**2 + unpack_f32(vote.sigma)[keep] ** 2
        self.levels = np.asarray(levels, dtype=np.float64)
        self.empty = not len(mx)
        if self.empty:
            return
        margin = reach_sigmas * math.sqrt(float(s2.max()) + float(self.levels.max()) ** 2)
        lo = np.array([mx.min(), my.min()]) - margin
        hi = np.array([mx.max(), my.max()]) + margin
        h = min(0.25, math.sqrt(float(s2.min())) / 4)
        while np.prod(np.ceil((hi - lo) / h) + 1) * len(self.levels) > max_cells:
            h *= 1.5  # a coarser grid rather than an unbounded one
        self.h, self.lo = h, lo
        self.nx, self.ny = (int(v) for v in np.ceil((hi - lo) / h) + 1)
        self.grids = np.zeros((len(self.levels), self.ny, self.nx))
        ci = np.rint((mx - lo[0]) / h).astype(np.intp)
        cj = np.rint((my - lo[1]) / h).astype(np.intp)
        for level, sigma in enumerate(self.levels):
            var = s2 + sigma * sigma
            amp = u * s2 / var
            r = math.ceil(reach_sigmas * math.sqrt(float(var.max())) / h)
            k = np.arange(-r, r + 1)
            cols = np.clip(ci[:, None] + k, 0, self.nx - 1)
            rows = np.clip(cj[:, None] + k, 0, self.ny - 1)
            gx = np.exp(-((lo[0] + cols * h - mx[:, None]) ** 2) / (2 * var[:, None]))
            gy = np.exp(-((lo[1] + rows * h - my[:, None]) ** 2) / (2 * var[:, None]))
            per = max(1, 2_000_000 // (len(k) ** 2))
            for i0 in range(0, len(mx), per):
                sl = slice(i0, i0 + per)
                patch = amp[sl, None, None] * gy[sl, :, None] * gx[sl, None, :]
                np.add.at(self.grids[level], (rows[sl, :, None], cols[sl, None, :]), patch)

    def sample(self, pts: NDArray[np.float64], sigma: NDArray[np.float64]) -> NDArray[np.float64]:
        """F at world points ``pts`` (M, 2) for position uncertainties ``sigma`` (M,); 0
        outside the grid."""
        if self.empty:
            return np.zeros(len(pts))
        fx = (pts[:, 0] - self.lo[0]) / self.h
        fy = (pts[:, 1] - self.lo[1]) / self.h
        inside = (fx >= 0) & (fx <= self.nx - 1) & (fy >= 0) & (fy <= self.ny - 1)
        x0 = np.clip(np.floor(fx).astype(np.intp), 0, self.nx - 2)
        y0 = np.clip(np.floor(fy).astype(np.intp), 0, self.ny - 2)
        tx, ty = np.clip(fx - x0, 0, 1), np.clip(fy - y0, 0, 1)

        def at(g: NDArray[np.float64]) -> NDArray[np.float64]:
            v: NDArray[np.float64] = (
                g[y0, x0] * (1 - tx) * (1 - ty)
                + g[y0, x0 + 1] * tx * (1 - ty)
                + g[y0 + 1, x0] * (1 - tx) * ty
                + g[y0 + 1, x0 + 1] * tx * ty
            )
            return v

        if len(self.levels) == 1:
            out = at(self.grids[0])
        else:
            f = np.interp(sigma, self.levels, np.arange(len(self.levels)))
            l0 = np.clip(np.floor(f).astype(np.intp), 0, len(self.levels) - 2)
            t = f - l0
            vals = np.stack([at(g) for g in self.grids])  # (levels, M)
            m = np.arange(len(pts))
            out = vals[l0, m] * (1 - t) + vals[l0 + 1, m] * t
        return np.where(inside, out, 0.0)


class PathCore(ArbiterCore):
    """Fuses UtilityVotes by maximum expected utility into a DriveCommand (see the module)."""

    vote_type = UtilityVotes
    command_type = DriveCommand
    config_type = PathConfig
    pose_sensitive: ClassVar[bool] = False  # world-frame votes stay true as the vehicle moves
    config: PathConfig

    def __init__(self, name: str, config: PathConfig | dict[str, Any] | None = None) -> None:
        super().__init__(name, config)
        c = self.config
        self.space = curvature_space(c.curvature_bins, c.max_curvature)
        self.spec = space_spec(self.space)
        self.arcs = self.space.values
        self.swerves = self.arcs[:: c.swerve_every] if c.swerve else np.zeros(0)
        self.swerves = self.swerves[self.swerves != 0.0]
        self.n_steps = max(1, round(c.horizon_s / c.dt_s))
        self.history: deque[tuple[int, float]] = deque()  # (stamp, curvature) sent
        self.state: VehicleState | None = None
        self.last_eu: NDArray[np.float64] | None = None
        self._fields: dict[str, tuple[tuple[Any, ...], UtilityField]] = {}

    def observe(self, state: VehicleState) -> None:
        self.state = state

    def field(self, vote: UtilityVotes, length: float) -> UtilityField:
        """The pre-blurred field of a ``path`` vote, cached until the vote changes."""
        c = self.config
        if c.sigma_per_m == 0:
            levels = np.array([c.sigma0_m])
        else:
            levels = np.linspace(c.sigma0_m, c.sigma0_m + c.sigma_per_m * length, 4)
        h = vote.header
        key = (h.instance, h.seq, h.stamp_ns, tuple(levels.tolist()))
        got = self._fields.get(h.source)
        if got is None or got[0] != key:
            got = (key, UtilityField(vote, levels, c.reach_sigmas))
            self._fields[h.source] = got
        return got[1]

    def outputs(self) -> dict[str, type[Message]]:
        return {self.config.output or self.name: DriveCommand}

    # -- rollouts ----------------------------------------------------------------

    def _schedule(self, now_ns: int, kappa0: float) -> NDArray[np.float64]:
        """The commanded curvature in flight at each step of the first ``latency_s``."""
        c = self.config
        n_late = min(self.n_steps, round(c.latency_s / c.dt_s))
        out = np.full(n_late, kappa0)
        if not n_late or not self.history:
            return out
        stamps = np.array([t for t, _ in self.history])
        values = np.array([k for _, k in self.history])
        at = now_ns + np.arange(n_late) * c.dt_s * NS - c.latency_s * NS
        idx = np.searchsorted(stamps, at, side="right") - 1
        return np.where(idx >= 0, values[np.clip(idx, 0, None)], kappa0)

    def rollouts(
        self, pose: Pose2D, kappa0: float, inflight: NDArray[np.float64], plans: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Sample positions (candidates, steps, 2) of the commanded curvature ``plans``
        (candidates, steps after the latency), from ``pose`` with curvature ``kappa0``."""
        c = self.config
        n_c = plans.shape[0]
        cmd = np.concatenate([np.broadcast_to(inflight, (n_c, len(inflight))), plans], axis=1)
        cmd = cmd[:, : self.n_steps]
        if c.curvature_rate_max is None:
            kappa = cmd
        else:
            step = c.curvature_rate_max * c.dt_s
            kappa = np.empty_like(cmd)
            k = np.full(n_c, kappa0)
            for j in range(cmd.shape[1]):
                k = k + np.clip(cmd[:, j] - k, -step, step)
                kappa[:, j] = k
        ds = c.speed_mps * c.dt_s
        # Midpoint heading per step (exact for a constant curvature over the step).
        dtheta = kappa * ds
        theta_end = pose.theta + np.cumsum(dtheta, axis=1)
        theta_mid = theta_end - dtheta / 2
        x = pose.x + np.cumsum(ds * np.cos(theta_mid) * _chord(dtheta), axis=1)
        y = pose.y + np.cumsum(ds * np.sin(theta_mid) * _chord(dtheta), axis=1)
        s = ds * np.arange(1, cmd.shape[1] + 1)
        return np.stack([x, y], axis=-1), s

    def plans(
        self, kappas: NDArray[np.float64], swerves: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        """Commanded curvature per step after the latency: arcs, then swerve-and-return."""
        c = self.config
        n = self.n_steps - min(self.n_steps, round(c.latency_s / c.dt_s))
        arcs = np.repeat(kappas[:, None], n, axis=1)
        if not len(swerves):
            return arcs
        k1 = max(1, round(c.swerve_s / c.dt_s))
        sw = np.zeros((len(swerves), n))
        sw[:, :k1] = swerves[:, None]
        sw[:, k1 : 2 * k1] = -swerves[:, None]
        return np.vstack([arcs, sw])

    # -- expected utility ----------------------------------------------------------

    def expected(
        self,
        xy: NDArray[np.float64],
        s: NDArray[np.float64],
        votes: list[UtilityVotes],
    ) -> NDArray[np.float64]:
        """(behaviors, candidates) expected utility of rollouts ``xy`` (candidates, steps, 2)."""
        c = self.config
        sig_v2 = (c.sigma0_m + c.sigma_per_m * s) ** 2  # (steps,)
        ds = np.diff(np.concatenate([[0.0], s]))
        total = float(s[-1]) if len(s) else 1.0
        lo, hi = xy.reshape(-1, 2).min(axis=0), xy.reshape(-1, 2).max(axis=0)
        out = np.zeros((len(votes), xy.shape[0]))
        # Path votes: a lookup per sample in their pre-blurred field.
        sig_v = np.sqrt(sig_v2)
        pts = xy.reshape(-1, 2)
        for b, v in enumerate(votes):
            if v.kind == "path":
                f = self.field(v, float(s[-1]))
                vals = f.sample(pts, np.tile(sig_v, xy.shape[0])).reshape(xy.shape[:2])
                out[b] = vals @ (ds / total)
        # Event votes: every behavior's elements near the rollouts, pooled, exactly.
        pools: dict[str, list[tuple[Any, ...]]] = {"event": []}
        for b, v in enumerate(votes):
            if v.kind != "event":
                continue
            mx, my = unpack_f32(v.x), unpack_f32(v.y)
            if not mx.size:
                continue
            u = unpack_f32(v.utility)
            s2 = v.radius**2 + unpack_f32(v.sigma) ** 2
            reach = c.reach_sigmas * np.sqrt(s2 + float(sig_v2.max()))
            near = (
                (mx >= lo[0] - reach)
                & (mx <= hi[0] + reach)
                & (my >= lo[1] - reach)
                & (my <= hi[1] + reach)
                & (u != 0)
            )
            if near.any():
                pools[v.kind].append((b, mx[near], my[near], u[near], s2[near], reach[near]))
        for kind, rows in pools.items():
            if not rows:
                continue
            who = np.concatenate([np.full(len(r[1]), r[0]) for r in rows])
            mx, my, u, s2, reach = (np.concatenate([r[k] for r in rows]) for k in range(1, 6))
            agg = np.zeros((xy.shape[0], mx.size))
            small = reach <= c.cull_cell_m
            if small.any():  # most elements: only the samples near each one
                agg[:, small] = self._near(
                    xy,
                    sig_v2,
                    ds / total,
                    kind,
                    mx[small],
                    my[small],
                    s2[small],
                    float(reach[small].max()),
                )
            big = ~small
            if big.any():  # wide elements (a far goal): against every sample
                agg[:, big] = self._all(xy, sig_v2, ds / total, kind, mx[big], my[big], s2[big])
            for b in np.unique(who):
                mine = who == b
                out[b] += agg[:, mine] @ u[mine]
        return out

    def _all(
        self,
        xy: NDArray[np.float64],
        sig_v2: NDArray[np.float64],
        w: NDArray[np.float64],
        kind: str,
        mx: NDArray[np.float64],
        my: NDArray[np.float64],
        s2: NDArray[np.float64],
    ) -> NDArray[np.float64]:
        """(candidates, elements) aggregated p_ij, every sample against every element."""
        out = np.empty((xy.shape[0], mx.size))
        per = max(1, _CHUNK // max(1, xy.shape[0] * xy.shape[1]))
        for i0 in range(0, mx.size, per):
            sl = slice(i0, i0 + per)
            dx = xy[:, :, 0, None] - mx[None, None, sl]
            dy = xy[:, :, 1, None] - my[None, None, sl]
            var = s2[None, None, sl] + sig_v2[None, :, None]
            p = s2[None, None, sl] / var * np.exp(-(dx * dx + dy * dy) / (2 * var))
            if kind == "event":
                out[:, sl] = p.max(axis=1)
            else:
                out[:, sl] = np.einsum("j,cji->ci", w, p)  # per metre along the path
        return out

    def _near(
        self,
        xy: NDArray[np.float64],
        sig_v2: NDArray[np.float64],
        w: NDArray[np.float64],
        kind: str,
        mx: NDArray[np.float64],
        my: NDArray[np.float64],
        s2: NDArray[np.float64],
        reach: float,
    ) -> NDArray[np.float64]:
        """The same as :meth:`_all` for elements whose reach is at most ``reach`` (at
        most ``cull_cell_m``): the elements are hashed into cells of that size, and each sample is compared
        with the elements of its own and the eight neighbouring cells only (the rest
        are beyond ``reach_sigmas`` standard deviations: their p_ij is negligible)."""
        n_c, n_j = xy.shape[0], xy.shape[1]
        cell = reach
        ex = np.floor(mx / cell).astype(np.int64)
        ey = np.floor(my / cell).astype(np.int64)
        x0, y0 = ex.min() - 1, ey.min() - 1
        height = int(ey.max() - y0) + 2
        keys = (ex - x0) * height + (ey - y0)
        order = np.argsort(keys, kind="stable")
        cells, starts, counts = np.unique(keys[order], return_index=True, return_counts=True)
        table = np.full((len(cells) + 1, int(counts.max())), -1, dtype=np.int64)  # last: empty
        slot = np.arange(len(order)) - np.repeat(starts, counts)
        table[np.repeat(np.arange(len(cells)), counts), slot] = order
        pts = xy.reshape(-1, 2)
        sx = np.floor(pts[:, 0] / cell).astype(np.int64) - x0
        sy = np.floor(pts[:, 1] / cell).astype(np.int64) - y0
        width = int(ex.max() - x0) + 2
        # A dense map from grid cell to its row of the table (the last row: no element),
        # so the nine neighbours of every sample are one gather.
        rows = np.full(width * height, len(cells), dtype=np.int64)
        rows[cells] = np.arange(len(cells))
        ox, oy = np.meshgrid([-1, 0, 1], [-1, 0, 1])
        cx = sx[:, None] + ox.ravel()[None, :]
        cy = sy[:, None] + oy.ravel()[None, :]
        inside = (cx >= 0) & (cx < width) & (cy >= 0) & (cy < height)
        row = np.where(inside, rows[np.where(inside, cx * height + cy, 0)], len(cells))
        cand = table[row].reshape(len(pts), -1)  # (samples, 9 * per cell) element indices
        sample, col = np.nonzero(cand >= 0)
        elem = cand[sample, col]
        j = sample % n_j
        var = s2[elem] + sig_v2[j]
        dx = pts[sample, 0] - mx[elem]
        dy = pts[sample, 1] - my[elem]
        p = s2[elem] / var * np.exp(-(dx * dx + dy * dy) / (2 * var))
        out = np.zeros(n_c * mx.size)  # (candidates, elements), flat: 1-D ufunc.at is fast
        flat = (sample // n_j) * mx.size + elem
        if kind == "event":
            np.maximum.at(out, flat, p)
        else:
            np.add.at(out, flat, p * w[j])
        return out.reshape(n_c, mx.size)

    # -- deciding ----------------------------------------------------------------

    def decide(self, now_ns: int, pose: Pose2D | None) -> Decision:
        self.seq += 1
        entries, valid = self.entries(now_ns, pose, with_votes=False)
        if pose is None or not valid:
            status = "no_pose" if pose is None and valid else "no_valid_votes"
            rep = self.report(now_ns, status, behaviors=entries, space=self.spec)
            return Decision.single(self.name, None, rep, [])
        c = self.config
        names = [n for n, _, _ in valid]
        share = np.array([w for _, _, w in valid])
        share = share / share.sum()
        votes = [k.msg for _, k, _ in valid]
        kappa0 = self._current_curvature()
        inflight = self._schedule(now_ns, kappa0)
        plans = self.plans(self.arcs, self.swerves)
        xy, s = self.rollouts(pose, kappa0, inflight, plans)
        per = self.expected(xy, s, votes)  # (behaviors, candidates)
        eu = share @ per
        n_arcs = len(self.arcs)
        best = float(eu.max())
        ties = np.nonzero(eu >= best - 1e-12 * max(1.0, abs(best)))[0]
        kappas_all = np.concatenate([self.arcs, self.swerves])
        win = int(ties[np.argmin(np.abs(kappas_all[ties] - kappa0))])
        swerve = win >= n_arcs
        kappa = float(kappas_all[win])
        if not swerve and c.refine and 0 < win < n_arcs - 1 and best > eu[:n_arcs].min():
            kappa = self._refine(pose, kappa0, inflight, votes, share, win)
        kappa = min(max(kappa, -c.max_curvature), c.max_curvature)
        self.last_eu = eu
        cmd = DriveCommand(
            source=self.name, seq=self.seq, stamp_ns=now_ns, curvature=kappa, speed=c.speed_mps
        )
        self._remember(now_ns, kappa)
        lines = self._lines(entries, names, per, share, win)
        chosen = self.space.nearest_index(kappa)
        rep = self.report(
            now_ns,
            "ok",
            behaviors=lines,
            space=self.spec,
            weighted=pack_f32(eu[:n_arcs]),
            smoothed=pack_f32(eu[:n_arcs]),
            chosen_bin=chosen,
            command=kappa,
            chosen_index=[chosen],
            decision={
                "curvature": kappa,
                "speed": c.speed_mps,
                "eu": best,
                "swerve": 1.0 if swerve else 0.0,
            },
            latency_s=self.latency(now_ns, names),
        )
        return Decision({self.config.output or self.name: cmd}, [rep], names)

    def _current_curvature(self) -> float:
        if self.state is not None:
            return float(self.state.curvature)
        return self.history[-1][1] if self.history else 0.0

    def _remember(self, now_ns: int, kappa: float) -> None:
        self.history.append((now_ns, kappa))
        keep = now_ns - round((self.config.latency_s + 1.0) * NS)
        while self.history and self.history[0][0] < keep:
            self.history.popleft()

    def _refine(
        self,
        pose: Pose2D,
        kappa0: float,
        inflight: NDArray[np.float64],
        votes: list[UtilityVotes],
        share: NDArray[np.float64],
        win: int,
    ) -> float:
        """The best curvature between the winner's neighbours: ``refine`` more rollouts,
        then a parabola through the best three."""
        a, b = self.arcs[win - 1], self.arcs[win + 1]
        ks = np.linspace(a, b, 2 * (self.config.refine // 2) + 3)
        xy, s = self.rollouts(pose, kappa0, inflight, self.plans(ks, np.zeros(0)))
        eu = share @ self.expected(xy, s, votes)
        peak = interpolate_peak(eu)  # the parabola through the best three, as every arbiter
        return float(ks[0] + peak.position * (ks[1] - ks[0]))

    def _lines(
        self,
        entries: list[BehaviorEntry],
        names: list[str],
        per: NDArray[np.float64],
        share: NDArray[np.float64],
        win: int,
    ) -> list[BehaviorEntry]:
        at = {n: k for k, n in enumerate(names)}
        out = []
        for e in entries:
            k = at.get(e.name)
            if k is None:
                out.append(e)
                continue
            out.append(
                msgspec.structs.replace(
                    e,
                    votes=pack_f32(per[k, : len(self.arcs)]),
                    contribution=float(share[k] * per[k, win]),
                )
            )
        return out


def _chord(dtheta: NDArray[np.float64]) -> NDArray[np.float64]:
    """Chord length over arc length for a turn of ``dtheta`` (sinc; 1 when straight)."""
    half = dtheta / 2
    safe = np.where(np.abs(half) < 1e-9, 1.0, half)
    return np.where(np.abs(half) < 1e-9, 1.0, np.sin(safe) / safe)
