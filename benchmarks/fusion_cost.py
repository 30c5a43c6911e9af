"""Fusion and arbiter-cycle cost, in-process (no transport).

- ``fuse``: :func:`damn.fusion.fuse` (weighted sum -> smoothing -> sub-bin peak) and
  ``weighted_sum``: :func:`damn.fusion.weighted_sum` alone, for N behaviors x K bins;
- ``fuse_valid``: :meth:`damn.fusion.Fuser.fuse_valid`, what the turn arbiter calls every
  cycle (the same computation without the input checks, done on receipt);
- ``matmul``: the baseline, a single ``w @ v`` of the same size (an (N,) float64 weight
  vector times the (N, K) float64 votes, NumPy's BLAS), timed the same way in the same
  run; ``ratio`` is ``fuse`` / ``matmul`` per size.
- ``arbiter_cycle``: what the turn arbiter does per cycle with N behaviors: decode N
  encoded TurnVotes (msgspec + value checks), offer them to a
  :class:`~damn.arbiter.TurnCore`, ``cycle()`` (validity -> fusion -> report), and
  encode the ArbiterReport. Each stage is timed alone and the whole as one call.

Timing: a calibration call picks a loop count so one repeat lasts about
``scale.fusion_target_s``; the repeats of all cases are *interleaved* (round r times
every case once), so a burst of noise on this VM spoils one repeat of several cases
rather than every repeat of one case. Per call, best and median over the repeats, in
microseconds. Target: 32 behaviors x 201 bins fused in at most 10x a single ``w @ v``
of the same size (medians of the same run).
"""

from __future__ import annotations

import functools
import operator
import statistics
import time
import timeit
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from benchmarks import Scale

NS_BEHAVIORS = (2, 8, 32, 128)
KS_BINS = (51, 201, 1001)
TARGET_RATIO = 10.0  # fuse / a single w @ v of the same size, same run (issue #16)
TARGET_N, TARGET_K = 32, 201
TABLES = ("fuse", "fuse_valid", "weighted_sum", "matmul")

Job = Callable[[], object]


def time_jobs(jobs: dict[Any, Job], target_s: float, repeats: int) -> dict[Any, dict[str, float]]:
    """Best and median µs per call of every job, repeats interleaved across jobs."""
    loops: dict[Any, int] = {}
    for key, fn in jobs.items():
        fn()  # warm caches
        t0 = time.perf_counter()
        fn()
        loops[key] = max(1, int(target_s / max(time.perf_counter() - t0, 1e-7)))
    per: dict[Any, list[float]] = {key: [] for key in jobs}
    for _ in range(repeats):
        for key, fn in jobs.items():
            per[key].append(timeit.timeit(fn, number=loops[key]) / loops[key] * 1e6)
    return {
        key: {"best_us": min(v), "median_us": statistics.median(v), "loops": loops[key]}
        for key, v in per.items()
    }


def vote_curves(rng: np.random.Generator, n: int, k: int) -> NDArray[np.float64]:
    """N smooth vote curves over K bins (a few Gaussian bumps each, inside [-1, +1])."""
    x = np.linspace(-1.0, 1.0, k)
    out = np.zeros((n, k))
    for i in range(n):
        for _ in range(3):
            c, w, a = rng.uniform(-1, 1), rng.uniform(0.05, 0.5), rng.uniform(-1, 1)
            out[i] += a * np.exp(-(((x - c) / w) ** 2))
    return np.clip(out, -1.0, 1.0)


# --------------------------------------------------------------------------- tables


def fusion_table(scale: Scale) -> dict[str, Any]:
    from damn.fusion import Fuser, fuse, weighted_sum
    from damn.spaces import curvature_space

    rng = np.random.default_rng(1)
    jobs: dict[tuple[str, int, int], Job] = {}
    for k in KS_BINS:
        space = curvature_space(k)
        fuser = Fuser(space)
        for n in NS_BEHAVIORS:
            v = vote_curves(rng, n, k)
            w = rng.uniform(0.5, 2.0, size=n)
            jobs[("fuse", n, k)] = functools.partial(fuse, space, v, w)
            jobs[("fuse_valid", n, k)] = functools.partial(fuser.fuse_valid, v, w)
            jobs[("weighted_sum", n, k)] = functools.partial(weighted_sum, v, w)
            jobs[("matmul", n, k)] = functools.partial(operator.matmul, w, v)
    timed = time_jobs(jobs, scale.fusion_target_s, scale.fusion_repeats)
    out: dict[str, Any] = {fn: [] for fn in TABLES}
    for (fn, n, k), t in timed.items():
        out[fn].append({"n": n, "k": k, **t})
    out["ratio"] = [
        {
            "n": n,
            "k": k,
            "fuse_over_matmul": timed[("fuse", n, k)]["median_us"]
            / timed[("matmul", n, k)]["median_us"],
            "fuse_valid_over_matmul": timed[("fuse_valid", n, k)]["median_us"]
            / timed[("matmul", n, k)]["median_us"],
        }
        for k in KS_BINS
        for n in NS_BEHAVIORS
    ]
    return out


def arbiter_cycle_table(scale: Scale) -> list[dict[str, Any]]:
    from damn.arbiter import ArbiterConfig, TurnCore
    from damn.messages import (
        ArbiterReport,
        Codec,
        Pose2D,
        SpaceSpec,
        TurnVotes,
        VoteHeader,
        pack_f32,
    )

    rng = np.random.default_rng(2)
    votes_codec: Codec[TurnVotes] = Codec(TurnVotes)
    report_codec: Codec[ArbiterReport] = Codec(ArbiterReport)
    pose = Pose2D(x=0.0, y=0.0, theta=0.0)
    jobs: dict[tuple[str, int, int], Job] = {}
    sizes: dict[tuple[int, int], int] = {}
    stages = ("decode", "offer", "cycle", "encode", "total")
    for k in KS_BINS:
        for n in NS_BEHAVIORS:
            core = TurnCore("turn", ArbiterConfig(bins=k))
            now = time.time_ns()
            curves = vote_curves(rng, n, k)
            payloads = [
                votes_codec.encode(
                    TurnVotes(
                        header=VoteHeader(
                            source=f"behavior_{i:03d}", seq=1, stamp_ns=now - 1_000_000, pose=pose
                        ),
                        space=SpaceSpec(kind="curvature", lo=-0.125, hi=0.125, n=k),
                        votes=pack_f32(curves[i]),
                    )
                )
                for i in range(n)
            ]
            msgs = [votes_codec.decode(p) for p in payloads]
            for m in msgs:
                core.offer(m, now)
            report = core.cycle(now, pose).report
            assert report.status == "ok"
            assert len(report.behaviors) == n
            sizes[(n, k)] = len(report_codec.encode(report))

            def decode(p: list[bytes] = payloads) -> None:
                dec = votes_codec.decode
                for data in p:
                    dec(data)

            def offer(c: TurnCore = core, ms: list[TurnVotes] = msgs, now: int = now) -> None:
                for m in ms:
                    c.offer(m, now)

            def cycle(c: TurnCore = core, now: int = now) -> None:
                c.cycle(now, pose)

            def encode(r: ArbiterReport = report) -> None:
                report_codec.encode(r)

            def total(c: TurnCore = core, p: list[bytes] = payloads, now: int = now) -> None:
                dec = votes_codec.decode
                for data in p:
                    c.offer(dec(data), now)
                report_codec.encode(c.cycle(now, pose).report)

            fns: tuple[Job, ...] = (decode, offer, cycle, encode, total)
            for stage, fn in zip(stages, fns, strict=True):
                jobs[(stage, n, k)] = fn
    timed = time_jobs(jobs, scale.fusion_target_s, scale.fusion_repeats)
    rows: list[dict[str, Any]] = []
    for k in KS_BINS:
        for n in NS_BEHAVIORS:
            row: dict[str, Any] = {"n": n, "k": k, "report_bytes": sizes[(n, k)]}
            for stage in stages:
                row[f"{stage}_us"] = timed[(stage, n, k)]["median_us"]
            row["decode_per_vote_us"] = row["decode_us"] / n
            rows.append(row)
    return rows


def run(scale: Scale, out: Path) -> dict[str, Any]:
    fusion = fusion_table(scale)
    cycle = arbiter_cycle_table(scale)

    def at(table: str) -> dict[str, Any]:
        return next(r for r in fusion[table] if r["n"] == TARGET_N and r["k"] == TARGET_K)

    hit, base = at("fuse"), at("matmul")
    ratio = hit["median_us"] / base["median_us"]
    result: dict[str, Any] = {
        **fusion,
        "arbiter_cycle": cycle,
        "target": {
            "what": (
                f"fuse {TARGET_N} behaviors x {TARGET_K} bins <= {TARGET_RATIO:.0f}x "
                "a single w @ v of the same size"
            ),
            "limit_ratio": TARGET_RATIO,
            "ratio": ratio,
            "measured_us": hit["median_us"],
            "best_us": hit["best_us"],
            "matmul_us": base["median_us"],
            "fuse_valid_us": at("fuse_valid")["median_us"],
            "met": ratio <= TARGET_RATIO,
        },
    }
    result["plots"] = plot(result, out)
    return result


def plot(result: dict[str, Any], out: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    ax = axes[0]
    for ci, k in enumerate(KS_BINS):
        for fn, style in (("fuse", "-o"), ("weighted_sum", "--x"), ("matmul", ":^")):
            pts = [r for r in result[fn] if r["k"] == k]
            ax.plot(
                [r["n"] for r in pts],
                [r["median_us"] for r in pts],
                style,
                color=f"C{ci}",
                label=f"{fn} K={k}",
            )
    ax.set_xscale("log", base=2)
    ax.set_yscale("log")
    ax.set_xlabel("behaviors N")
    ax.set_ylabel("µs per call (median)")
    ax.set_title(f"fusion cost (matmul: a single w @ v; target fuse <= {TARGET_RATIO:.0f}x it)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    ax = axes[1]
    rows = [r for r in result["arbiter_cycle"] if r["k"] == 201]
    bottom = np.zeros(len(rows))
    labels = [str(r["n"]) for r in rows]
    for stage in ("decode", "offer", "cycle", "encode"):
        vals = np.array([r[f"{stage}_us"] for r in rows])
        ax.bar(labels, vals, bottom=bottom, label=stage)
        bottom += vals
    ax.set_xlabel("behaviors N (K=201)")
    ax.set_ylabel("µs per arbiter cycle")
    ax.set_title("arbiter cycle in-process, by stage")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "fusion_cost.png", dpi=100)
    plt.close(fig)
    return ["fusion_cost.png"]


def markdown(result: dict[str, Any]) -> list[str]:
    lines = ["## Fusion cost (in-process, µs per call, median of repeats)", ""]
    head = "| N \\ K | " + " | ".join(str(k) for k in KS_BINS) + " |"
    sep = "|---|" + "---:|" * len(KS_BINS)
    titles = {
        "fuse": "`fuse`",
        "fuse_valid": "`Fuser.fuse_valid` (the arbiter's call: no input checks)",
        "weighted_sum": "`weighted_sum`",
        "matmul": "baseline, a single `w @ v` of the same size",
    }
    for fn in TABLES:
        lines += [f"{titles[fn]}:", "", head, sep]
        for n in NS_BEHAVIORS:
            cells = [
                f"{next(r for r in result[fn] if r['n'] == n and r['k'] == k)['median_us']:.1f}"
                for k in KS_BINS
            ]
            lines.append(f"| {n} | " + " | ".join(cells) + " |")
        lines.append("")
    lines += ["`fuse` / `w @ v` (same run):", "", head, sep]
    for n in NS_BEHAVIORS:
        cells = [
            f"{next(r for r in result['ratio'] if r['n'] == n and r['k'] == k)['fuse_over_matmul']:.1f}x"
            for k in KS_BINS
        ]
        lines.append(f"| {n} | " + " | ".join(cells) + " |")
    t = result["target"]
    lines += [
        "",
        f"Target: {t['what']}: `fuse` {t['measured_us']:.1f} µs median (best "
        f"{t['best_us']:.1f} µs), `w @ v` {t['matmul_us']:.1f} µs -> {t['ratio']:.1f}x -> "
        f"**{'met' if t['met'] else 'missed'}** (`fuse_valid` {t['fuse_valid_us']:.1f} µs).",
        "",
        "Arbiter cycle (decode N votes -> offer -> cycle -> encode report), µs:",
        "",
        "| N | K | decode | per vote | offer | cycle | encode | total | report B |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in result["arbiter_cycle"]:
        lines.append(
            f"| {r['n']} | {r['k']} | {r['decode_us']:.1f} | {r['decode_per_vote_us']:.2f} | "
            f"{r['offer_us']:.1f} | {r['cycle_us']:.1f} | {r['encode_us']:.1f} | "
            f"{r['total_us']:.1f} | {r['report_bytes']} |"
        )
    lines.append("")
    return lines
