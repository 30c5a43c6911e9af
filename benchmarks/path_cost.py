"""Path arbiter cost, in-process (no transport).

The issue's size: 51 arcs x 80 samples each (4 s at 0.05 s, 5 m/s) against
10,000 utility elements (5 behaviors of 2,000, spread over 100 m x 100 m, half
of them ``event`` and half ``path`` elements, extent 0.5 m, uncertainty 0.2 m).
Cases, per call of :meth:`PathCore.decide`:

- ``decide``: a full cycle (rollouts, expected utility of every candidate with
  the spatial hash, the refinement between the winner's neighbours, report);
- ``decide_no_refine``: the same without the refinement;
- ``direct``: the baseline, every sample against every element in numpy
  (the same closed form, no culling).

Target: ``decide`` within 10 ms (median).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from benchmarks import Scale
from benchmarks.fusion_cost import time_jobs

TARGET_MS = 10.0
ELEMENTS = 10_000
BEHAVIORS = 5


def _core(refine: int) -> Any:
    from damn.arbiters.path import PathCore
    from damn.messages import Pose2D, UtilityVotes, VoteHeader, pack_f32

    rng = np.random.default_rng(3)
    core = PathCore(
        "path",
        {"speed_mps": 5.0, "horizon_s": 4.0, "dt_s": 0.05, "swerve": False, "refine": refine},
    )
    per = ELEMENTS // BEHAVIORS
    for b in range(BEHAVIORS):
        v = UtilityVotes(
            header=VoteHeader(
                source=f"b{b}", seq=1, stamp_ns=0, pose=Pose2D(x=0, y=0, theta=0), ttl_s=1e6
            ),
            x=pack_f32(rng.uniform(-50, 50, per)),
            y=pack_f32(rng.uniform(-50, 50, per)),
            utility=pack_f32(rng.uniform(-1, 1, per)),
            sigma=pack_f32(np.full(per, 0.2)),
            radius=0.5,
            kind="event" if b % 2 else "path",
        )
        core.store.offer(f"damn/b/votes/path/b{b}", v, 0)
    return core


def run(scale: Scale, out: Path) -> dict[str, Any]:
    from damn.messages import Pose2D

    pose = Pose2D(x=0.0, y=0.0, theta=0.2)
    full, plain = _core(8), _core(0)
    full.decide(0, pose)
    votes = [k.msg for k in plain.store.kept.values()]
    kappa0 = 0.0
    inflight = plain._schedule(0, kappa0)
    xy, s = plain.rollouts(pose, kappa0, inflight, plain.plans(plain.arcs, plain.swerves))

    def direct() -> None:
        from damn.messages import unpack_f32

        sig_v2 = np.zeros(xy.shape[1])
        ds = np.diff(np.concatenate([[0.0], s])) / s[-1]
        for v in votes:
            mx, my = unpack_f32(v.x), unpack_f32(v.y)
            s2 = v.radius**2 + unpack_f32(v.sigma) ** 2
            agg = plain._all(xy, sig_v2, ds, v.kind, mx, my, s2)
            _ = agg @ unpack_f32(v.utility)

    timed = time_jobs(
        {"decide": lambda: full.decide(0, pose), "decide_no_refine": lambda: plain.decide(0, pose)},
        scale.fusion_target_s * 10,
        scale.fusion_repeats,
    )
    base = time_jobs({"direct": direct}, scale.fusion_target_s, 1 if scale.name != "full" else 2)
    ms = {k: v["median_us"] / 1e3 for k, v in {**timed, **base}.items()}
    return {
        "candidates": len(plain.arcs),
        "samples": int(xy.shape[1]),
        "elements": ELEMENTS,
        "median_ms": ms,
        "speedup_over_direct": ms["direct"] / ms["decide"],
        "target": {
            "what": f"path arbiter cycle, {len(plain.arcs)} arcs x {xy.shape[1]} samples, "
            f"{ELEMENTS} elements",
            "measured_ms": ms["decide"],
            "target_ms": TARGET_MS,
            "met": ms["decide"] <= TARGET_MS,
        },
    }


def markdown(result: dict[str, Any]) -> list[str]:
    m, t = result["median_ms"], result["target"]
    return [
        "## Path arbiter cost (in-process, ms per call, median of repeats)",
        "",
        f"{result['candidates']} arcs x {result['samples']} samples, "
        f"{result['elements']} elements.",
        "",
        "| case | ms |",
        "|---|---:|",
        f"| a cycle (hash culling, refinement, report) | {m['decide']:.1f} |",
        f"| a cycle without the refinement | {m['decide_no_refine']:.1f} |",
        f"| baseline: every sample against every element | {m['direct']:.0f} |",
        "",
        f"Target: {t['what']} within {t['target_ms']:g} ms: measured {t['measured_ms']:.1f} ms "
        f"-> **{'met' if t['met'] else 'missed'}**; "
        f"{result['speedup_over_direct']:.0f}x faster than the direct product.",
        "",
    ]
