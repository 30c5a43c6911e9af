"""Field-of-regard arbiter cost, in-process (no transport).

The issue's size: 5 behaviors voting over a 100 m x 100 m map at 0.5 m (every
behavior's layer covers the whole map: a broad low-valued region under 60
small squares), about 1,000 (pan, tilt) candidates (pan every 5° over ±175°,
tilt every 5° over 0..65°: 71 x 14 = 994). Cases, per call of
:meth:`RegardCore.decide`:

- ``arbitrate``: an arbitration cycle with new votes from every behavior (each
  layer rasterized again, then scored): what the arbiter does at
  ``arbitrate_hz`` while behaviors vote at about the same rate;
- ``arbitrate_cached``: an arbitration cycle where the votes did not change
  (the vehicle moved: the map is re-expressed and scored, no rasterizing);
- ``hold``: a hold-loop cycle (re-aim at the held world point);
- ``direct_sum``: the baseline, the same scores computed directly, each
  candidate's centre-weighted image over every map cell within range, in numpy.

Target: ``arbitrate`` within 5 ms (median).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks import Scale
from benchmarks.fusion_cost import time_jobs

TARGET_MS = 5.0
BEHAVIORS = 5
CONFIG = {
    "map_size_m": 100.0,
    "cell_m": 0.5,
    "range_max_m": 25.0,
    "pan_min_deg": -175.0,
    "pan_max_deg": 175.0,
    "tilt_min_deg": 0.0,
    "tilt_max_deg": 65.0,
}


def _votes(rng: np.random.Generator, seq: int) -> list[Any]:
    from damn.messages import Pose2D, Region, RegionVotes, VoteHeader, pack_f32

    out = []
    for b in range(BEHAVIORS):
        regions = [Region(points=pack_f32([-50, -50, 50, -50, 50, 50, -50, 50]), value=0.05)]
        for _ in range(60):
            x, y = rng.uniform(-45, 45, 2)
            h = rng.uniform(0.5, 2.0)
            pts = [x - h, y - h, x + h, y - h, x + h, y + h, x - h, y + h]
            regions.append(Region(points=pack_f32(pts), value=float(rng.uniform(-1, 1))))
        header = VoteHeader(
            source=f"b{b}", seq=seq, stamp_ns=seq, pose=Pose2D(x=0, y=0, theta=0), ttl_s=1e6
        )
        out.append(RegionVotes(header=header, regions=regions))
    return out


def run(scale: Scale, out: Path) -> dict[str, Any]:
    from damn.arbiters.regard import RegardCore
    from damn.messages import Pose2D

    rng = np.random.default_rng(7)
    core = RegardCore("regard", CONFIG)
    pose = Pose2D(x=0.0, y=0.0, theta=0.3)
    seq = [0]

    def offer_new() -> None:
        seq[0] += 1
        for v in _votes(rng, seq[0]):
            core.store.offer(f"damn/b/votes/regard/{v.header.source}", v, 0)

    offer_new()
    core.decide(0, pose)
    fresh = [_votes(rng, 10_000 + i) for i in range(8)]
    k = [0]

    def arbitrate() -> None:
        k[0] += 1
        for v in fresh[k[0] % len(fresh)]:  # new votes: every layer rasterized again
            core.store.kept[v.header.source].msg = v
        core.last_arbitration_ns = None
        core.decide(0, pose)

    def arbitrate_cached() -> None:
        core.last_arbitration_ns = None
        core.decide(0, pose)

    def hold() -> None:
        core.last_arbitration_ns = 0
        core.decide(1, pose)

    head, grid = core.head, core.grid
    vm = core.map
    xs, ys = vm.xs, vm.ys
    gx, gy = np.meshgrid(xs, ys)
    near = np.hypot(gx, gy) <= head.range_max
    cx, cy = gx[near], gy[near]
    layers = [vm.layer(f"b{b}", core.store.kept[f"b{b}"].msg)[near] for b in range(BEHAVIORS)]
    values = np.sum(layers, axis=0) / BEHAVIORS
    c, s = math.cos(pose.theta), math.sin(pose.theta)
    dx, dy = c * cx + s * cy, -s * cx + c * cy

    def direct_sum() -> None:
        scores = np.empty(grid.shape)
        for ip, pan in enumerate(grid.x.values):
            for it, tilt in enumerate(grid.y.values):
                u, v, front = head.image_coords(dx, dy, float(pan), float(tilt))
                q = np.clip(1 - (u / (head.hfov / 2)) ** 2, 0, None) * np.clip(
                    1 - (v / (head.vfov / 2)) ** 2, 0, None
                )
                scores[ip, it] = float(np.sum(q * front * values))

    timed = time_jobs(
        {"arbitrate": arbitrate, "arbitrate_cached": arbitrate_cached, "hold": hold},
        scale.fusion_target_s * 10,
        scale.fusion_repeats,
    )
    base = time_jobs(
        {"direct_sum": direct_sum}, scale.fusion_target_s, 1 if scale.name != "full" else 2
    )
    ms = {k: v["median_us"] / 1e3 for k, v in {**timed, **base}.items()}
    return {
        "candidates": grid.n,
        "map_cells": vm.n * vm.n,
        "cells_in_range": int(near.sum()),
        "behaviors": BEHAVIORS,
        "median_ms": ms,
        "best_ms": {k: v["best_us"] / 1e3 for k, v in {**timed, **base}.items()},
        "speedup_over_direct": ms["direct_sum"] / ms["arbitrate"],
        "target": {
            "what": f"field-of-regard cycle, {BEHAVIORS} behaviors, 100 m map at 0.5 m, "
            f"{grid.n} candidates",
            "measured_ms": ms["arbitrate"],
            "target_ms": TARGET_MS,
            "met": ms["arbitrate"] <= TARGET_MS,
        },
    }


def markdown(result: dict[str, Any]) -> list[str]:
    m = result["median_ms"]
    t = result["target"]
    return [
        "## Field-of-regard arbiter cost (in-process, ms per call, median of repeats)",
        "",
        f"{result['behaviors']} behaviors, {result['map_cells']} map cells "
        f"({result['cells_in_range']} within range), {result['candidates']} candidates.",
        "",
        "| case | ms |",
        "|---|---:|",
        f"| arbitration, new votes (rasterize + score) | {m['arbitrate']:.2f} |",
        f"| arbitration, same votes (score only) | {m['arbitrate_cached']:.2f} |",
        f"| hold loop (re-aim) | {m['hold']:.3f} |",
        f"| baseline: direct sum over cells per candidate | {m['direct_sum']:.1f} |",
        "",
        f"Target: {t['what']} within {t['target_ms']:g} ms: measured {t['measured_ms']:.2f} ms "
        f"-> **{'met' if t['met'] else 'missed'}**; "
        f"{result['speedup_over_direct']:.0f}x faster than the direct sum.",
        "",
    ]
