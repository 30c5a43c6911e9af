"""Behavior vote cost, in-process (no transport).

One ``vote()`` of :class:`behaviors.avoid.AvoidObstacles`, the demo's obstacle
behavior (51 curvature bins over +-0.5 1/m, vehicle radius 0.65 m), on a 180°
scan with every beam returning at a random range in 0.3..7.9 m (8 m max range),
from a vehicle at rest at the origin: the demo's 61-beam scan, and 181 and 721
beams to show how the cost grows. Timed as the other in-process sections are
(:func:`benchmarks.fusion_cost.time_jobs`: best and median over interleaved repeats).

Target: the 61-beam vote within 1 ms (median): at the demo's 10 Hz, 1 % of a core.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks import Scale
from benchmarks.fusion_cost import time_jobs

BEAMS = (61, 181, 721)
TARGET_BEAMS = 61
TARGET_MS = 1.0
MAX_RANGE = 8.0


def avoid_job(beams: int, seed: int = 0) -> Any:
    """A call of the demo's avoid behavior's ``vote()`` on a random scan of ``beams``."""
    from behaviors.avoid import AvoidObstacles

    from damn import Inputs
    from damn.messages import Pose2D, RangeScan, VehicleState, pack_f32

    b = AvoidObstacles("avoid", bins=51, max_curvature=0.5, vehicle_radius=0.65)
    rng = np.random.default_rng(seed)
    pose = Pose2D(x=0.0, y=0.0, theta=0.0)
    scan = RangeScan(
        stamp_ns=0,
        pose=pose,
        angle_min=-math.pi / 2,
        angle_increment=math.pi / (beams - 1),
        max_range=MAX_RANGE,
        ranges=pack_f32(rng.uniform(0.3, 7.9, beams)),
    )
    state = VehicleState(stamp_ns=0, pose=pose, speed=0.0, curvature=0.0)
    inputs = Inputs(state=state, scan=scan)
    if b.vote(inputs) is None:
        raise RuntimeError("the avoid behavior did not vote on a full scan")
    return lambda: b.vote(inputs)


def run(scale: Scale, out: Path) -> dict[str, Any]:
    timed = time_jobs(
        {beams: avoid_job(beams) for beams in BEAMS}, scale.fusion_target_s, scale.fusion_repeats
    )
    rows = [
        {
            "beams": beams,
            "median_ms": timed[beams]["median_us"] / 1e3,
            "best_ms": timed[beams]["best_us"] / 1e3,
        }
        for beams in BEAMS
    ]
    hit = next(r for r in rows if r["beams"] == TARGET_BEAMS)
    return {
        "avoid": rows,
        "target": {
            "what": f"avoid vote, {TARGET_BEAMS} beams x 51 arcs < {TARGET_MS:.0f} ms",
            "limit_ms": TARGET_MS,
            "measured_ms": hit["median_ms"],
            "best_ms": hit["best_ms"],
            "met": hit["median_ms"] < TARGET_MS,
        },
    }


def markdown(result: dict[str, Any]) -> list[str]:
    lines = [
        "## Behavior vote cost (in-process, ms per vote, median of repeats)",
        "",
        "| behavior | beams | median | best |",
        "|---|---:|---:|---:|",
    ]
    for r in result["avoid"]:
        lines.append(f"| avoid | {r['beams']} | {r['median_ms']:.3f} | {r['best_ms']:.3f} |")
    t = result["target"]
    lines += [
        "",
        f"Target: {t['what']}: measured {t['measured_ms']:.3f} ms median "
        f"(best {t['best_ms']:.3f} ms) -> **{'met' if t['met'] else 'missed'}**.",
        "",
    ]
    return lines
