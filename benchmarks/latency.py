"""Road following under command latency: the turn arbiter against the path arbiter.

The paper says map-based utility fusion gives greater accuracy and stability of
control. This measures it, in one process with the arbiters' own cores and the
behaviors' own ``vote`` and ``build`` (no bus: the point is the control, not
the transport):

- a straight road along +x (4 m wide), the vehicle 2 m to its left, heading
  along it, at a constant 5 m/s, for ``duration_s``;
- the vehicle follows its curvature command ``latency_s`` late, at most
  ``curvature_rate`` 1/m/s fast (the same plant for both arbiters);
- **turn**: :class:`behaviors.follow_road.FollowRoad` (pure pursuit, votes
  over 51 curvatures) into a :class:`~damn.arbiters.steer.TurnCore`, both at
  10 Hz: the votes are for the pose they were computed at;
- **path**: :class:`behaviors.utility.RoadUtility` (centerline elements, world
  frame) into a :class:`~damn.arbiters.path.PathCore` at 10 Hz that models the
  same plant: the latency (its own commands in flight), the rate limit, the
  speed.

Scored on the lateral offset y(t): the RMS error over the run, the overshoot
(the largest excursion past the centerline after the first crossing), the RMS
over the last 10 s (settled or not), and whether it ever left the road (|y| >
4 m). ``python -m benchmarks.latency --out DIR`` writes ``results.json``,
``latency.md`` and ``latency.png``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np

LATENCIES = (0.0, 0.5, 1.0, 1.5)
SPEED = 5.0
OFFSET = 2.0
ROAD_WIDTH = 4.0
MAX_CURVATURE = 0.2
CURVATURE_RATE = 0.4  # 1/m/s: the plant's limit, known to the path arbiter
DT = 0.02
ARBITER_HZ = 10.0


def _header(name: str, seq: int, now_ns: int, pose: Any, ttl_s: float = 1.0) -> Any:
    from damn.messages import VoteHeader

    return VoteHeader(source=name, seq=seq, stamp_ns=now_ns, pose=pose, ttl_s=ttl_s)


def run_one(arbiter: str, latency_s: float, duration_s: float = 40.0) -> dict[str, Any]:
    """One run; the trajectory (t, x, y) and the scores."""
    from behaviors.follow_road import FollowRoad
    from behaviors.utility import RoadUtility

    from damn import Inputs
    from damn.arbiters.path import PathCore
    from damn.arbiters.steer import TurnCore
    from damn.messages import Pose2D, VehicleState

    road = [[-10.0, 0.0], [400.0, 0.0]]
    if arbiter == "turn":
        behavior: Any = FollowRoad(
            "road",
            road=road,
            width=ROAD_WIDTH,
            bins=51,
            max_curvature=MAX_CURVATURE,
            lookahead=10.0,
        )
        core: Any = TurnCore("turn", {"bins": 51, "max_curvature": MAX_CURVATURE})
    else:
        behavior = RoadUtility("road", road=road, width=ROAD_WIDTH, reach_m=30.0)
        core = PathCore(
            "path",
            {
                "curvature_bins": 51,
                "max_curvature": MAX_CURVATURE,
                "speed_mps": SPEED,
                "latency_s": latency_s,
                "curvature_rate_max": CURVATURE_RATE,
                "horizon_s": 4.0,
                "dt_s": 0.1,
            },
        )
    key = f"damn/bench/votes/{core.name}/road"
    x, y, th, k = 0.0, OFFSET, 0.0, 0.0
    delay = max(0, round(latency_s / DT))
    pipe: deque[float] = deque([0.0] * delay)
    every = round(1.0 / (ARBITER_HZ * DT))
    cmd = 0.0
    rows = []
    seq = 0
    for step in range(round(duration_s / DT)):
        t = step * DT
        now_ns = round(t * 1e9)
        pose = Pose2D(x=x, y=y, theta=th)
        if step % every == 0:
            state = VehicleState(stamp_ns=now_ns, pose=pose, speed=SPEED, curvature=k)
            result = behavior.vote(Inputs(state=state))
            if result is not None:
                seq += 1
                msg = behavior.build(_header("road", seq, now_ns, pose), result)
                core.store.offer(key, msg, now_ns)
            if hasattr(core, "observe"):
                core.observe(state)
            d = core.decide(now_ns, pose)
            out = next(iter(d.commands.values()), None)
            if out is not None:
                cmd = float(out.curvature)
        pipe.append(cmd)
        target = pipe.popleft()
        k += min(max(target - k, -CURVATURE_RATE * DT), CURVATURE_RATE * DT)
        th += SPEED * k * DT
        x += SPEED * math.cos(th) * DT
        y += SPEED * math.sin(th) * DT
        rows.append((t, x, y))
    traj = np.array(rows)
    return {"arbiter": arbiter, "latency_s": latency_s, **score(traj), "trajectory": traj}


def score(traj: np.ndarray) -> dict[str, float | bool]:
    t, y = traj[:, 0], traj[:, 2]
    crossed = np.nonzero(np.sign(y) != np.sign(y[0]))[0]
    overshoot = float(np.max(np.abs(y[crossed[0] :]))) if len(crossed) else 0.0
    last = t >= t[-1] - 10.0
    return {
        "rms_m": float(np.sqrt(np.mean(y**2))),
        "overshoot_m": overshoot,
        "rms_last10_m": float(np.sqrt(np.mean(y[last] ** 2))),
        "max_abs_m": float(np.max(np.abs(y))),
        "left_road": bool(np.max(np.abs(y)) > ROAD_WIDTH),
    }


def run(out: Path, duration_s: float = 40.0) -> dict[str, Any]:
    out.mkdir(parents=True, exist_ok=True)
    runs = [run_one(a, lat, duration_s) for lat in LATENCIES for a in ("turn", "path")]
    table = [{k: v for k, v in r.items() if k != "trajectory"} for r in runs]
    (out / "results.json").write_text(json.dumps(table, indent=1) + "\n")
    (out / "latency.md").write_text("\n".join(markdown(table)) + "\n")
    plot(runs, out / "latency.png")
    return {"runs": table, "png": str(out / "latency.png")}


def markdown(table: list[dict[str, Any]]) -> list[str]:
    lines = [
        "| latency | arbiter | RMS lateral error | overshoot | RMS, last 10 s | left the road |",
        "|---:|---|---:|---:|---:|---|",
    ]
    for r in table:
        lines.append(
            f"| {r['latency_s']:.1f} s | {r['arbiter']} | {r['rms_m']:.2f} m | "
            f"{r['overshoot_m']:.2f} m | {r['rms_last10_m']:.2f} m | "
            f"{'yes' if r['left_road'] else 'no'} |"
        )
    return lines


def plot(runs: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(9.0, 7.5), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(len(LATENCIES), 1, sharex=True)
    for ax, lat in zip(axes, LATENCIES, strict=True):
        for r in runs:
            if r["latency_s"] != lat:
                continue
            tr = r["trajectory"]
            ax.plot(tr[:, 0], tr[:, 2], label=f"{r['arbiter']} arbiter", lw=1.4)
        ax.axhline(0.0, color="0.5", lw=0.8)
        ax.axhspan(-ROAD_WIDTH / 2, ROAD_WIDTH / 2, color="0.9", zorder=0)
        ax.set_ylim(-6, 6)
        ax.set_ylabel("lateral (m)")
        ax.set_title(f"command latency {lat:.1f} s", fontsize=9, loc="left")
        ax.legend(fontsize=7, loc="upper right")
    axes[-1].set_xlabel("time (s), 5 m/s, starting 2 m off the centerline")
    fig.savefig(path)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.latency", description=__doc__)
    ap.add_argument("--out", type=Path, default=Path("out/latency"))
    ap.add_argument("--duration", type=float, default=40.0)
    a = ap.parse_args(argv)
    res = run(a.out, a.duration)
    print("\n".join(markdown(res["runs"])))
    print(f"wrote {a.out / 'latency.png'}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
