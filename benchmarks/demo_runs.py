"""How often does `make demo` reach the goal? Consecutive runs of the process demo.

Runs ``damn demo --headless --json`` (every piece its own process over Zenoh on
loopback, as a user runs it) ``--runs`` times in each of three conditions:

- ``default``: the default speed-up (4x);
- ``busy``: the same with one core kept busy by another process (a spin loop);
- ``speedup10``: ``--speedup 10``.

and prints, per condition, how many reached the goal, collisions, recoveries and
the real-time factor achieved. Not part of ``make test`` (60 runs take about 20
minutes on 2 cores): ``make demo-runs`` or ``python -m benchmarks.demo_runs``.
Exits 1 unless every run reached the goal without a collision.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

CONDITIONS: dict[str, list[str]] = {
    "default": [],
    "busy": [],
    "speedup10": ["--speedup", "10"],
}


def one_run(out: Path, extra: list[str]) -> dict[str, Any]:
    cmd = [sys.executable, "-m", "damn", "demo", "--headless", "--json", "--out", str(out)]
    r = subprocess.run([*cmd, *extra], capture_output=True, text=True, timeout=600)
    if r.returncode != 0:
        return {"reached_goal": False, "reason": f"exit {r.returncode}: {r.stderr[-300:]}"}
    summary: dict[str, Any] = json.loads(r.stdout.strip().splitlines()[-1])
    return summary


def spin() -> subprocess.Popen[bytes]:
    """A process that keeps one core busy until it is killed."""
    return subprocess.Popen([sys.executable, "-c", "while True: pass"])


def run_condition(name: str, runs: int, out: Path, extra: list[str]) -> list[dict[str, Any]]:
    busy = spin() if name == "busy" else None
    results = []
    try:
        for i in range(runs):
            t0 = time.monotonic()
            s = one_run(out / name / str(i), [*CONDITIONS[name], *extra])
            s["wall_s"] = round(time.monotonic() - t0, 1)
            results.append(s)
            print(
                f"{name:>10} {i + 1:2d}/{runs}: {'goal' if s.get('reached_goal') else 'FAIL'}"
                f"  {s.get('reason', '')}  collisions {s.get('collisions')}"
                f"  recoveries {s.get('recoveries')}  rtf {s.get('real_time_factor')}"
                f"  wall {s['wall_s']} s",
                flush=True,
            )
    finally:
        if busy is not None:
            busy.kill()
            busy.wait()
    return results


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=20, help="runs per condition (20)")
    ap.add_argument("--only", choices=sorted(CONDITIONS), action="append", help="a condition")
    ap.add_argument("--out", type=Path, default=Path("out/demo-runs"))
    ap.add_argument("--scenario", default="default")
    args = ap.parse_args(argv)
    if args.runs < 1:
        ap.error("--runs must be >= 1")
    extra = ["--scenario", args.scenario]
    table: dict[str, list[dict[str, Any]]] = {}
    for name in args.only or list(CONDITIONS):
        table[name] = run_condition(name, args.runs, args.out, extra)
    print(f"\n{'condition':>10}  goal  collisions  runs with recovery  mean rtf")
    ok = True
    for name, rs in table.items():
        goals = sum(bool(r.get("reached_goal")) for r in rs)
        hits = sum(int(r.get("collisions") or 0) for r in rs)
        rec = sum(bool(r.get("recoveries")) for r in rs)
        rtf = [float(r["real_time_factor"]) for r in rs if r.get("real_time_factor")]
        mean = sum(rtf) / len(rtf) if rtf else float("nan")
        print(f"{name:>10}  {goals:2d}/{len(rs)}  {hits:10d}  {rec:18d}  {mean:8.2f}")
        ok &= goals == len(rs) and hits == 0
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "demo-runs.json").write_text(json.dumps(table, indent=1, default=str))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
