"""Profile the vote-to-actuator chain's processes with py-spy while the chain runs.

``python -m benchmarks.profile_chain [--n N] [--mode MODE] [--seconds S] [--out DIR]``

Starts damn's chain as :mod:`benchmarks.chain` does (N turn behaviors, one drive
arbiter in MODE, the bridge), measures one window, and meanwhile samples the arbiter,
the bridge and the probe behavior with ``py-spy record --gil --nonblocking`` (only
the thread that holds the GIL is sampled, so the figures are Python CPU work, not
threads waiting in Zenoh's native code; the processes are not paused). Writes py-spy's collapsed stacks (``<process>.txt``, which
speedscope and flamegraph tools open) and prints, per process, the cores of Python
work, the functions with the largest inclusive and own shares, and the window's
latency figures. py-spy comes with the dev extras (``make setup``); it needs ptrace
(root, or ``kernel.yama.ptrace_scope`` 0).
"""

from __future__ import annotations

import argparse
import collections
import json
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

from benchmarks import children, free_port
from benchmarks.chain import MODES, PROBE, Chain

RATE_HZ = 500


def _frame_name(frame: str) -> str:
    """``func (path/file.py:line)`` -> ``func file.py``."""
    func, _, where = frame.partition(" (")
    return f"{func} {where.split(':')[0].rsplit('/', 1)[-1]}".strip()


def summarize(path: Path, seconds: float, top: int = 12) -> dict[str, Any]:
    """Cores of GIL-holding work, and the top inclusive / own functions (shares)."""
    total = 0
    inclusive: collections.Counter[str] = collections.Counter()
    own: collections.Counter[str] = collections.Counter()
    for line in path.read_text().splitlines():
        stack, _, count = line.rpartition(" ")
        if not count.isdigit():
            continue
        n = int(count)
        total += n
        frames = [_frame_name(f) for f in stack.split(";")[1:]]  # [0] is the thread
        for name in set(frames):
            inclusive[name] += n
        if frames:
            own[frames[-1]] += n
    if not total:
        return {"cores": 0.0, "inclusive": [], "own": []}

    def shares(c: collections.Counter[str]) -> list[tuple[str, float]]:
        return [(k, v / total) for k, v in c.most_common(top)]

    # Frames every sample shares (the interpreter's entry, the event loop) say nothing.
    common = {k for k, v in inclusive.items() if v >= 0.98 * total}
    for k in common:
        del inclusive[k]
    return {
        "cores": total / (RATE_HZ * seconds),
        "inclusive": shares(inclusive),
        "own": shares(own),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.profile_chain", description=__doc__)
    ap.add_argument("--n", type=int, default=10, help="turn behaviors (10)")
    ap.add_argument("--mode", choices=MODES, default="forward")
    ap.add_argument("--seconds", type=float, default=8.0, help="profile length (8)")
    ap.add_argument("--out", type=Path, default=Path("out/profile-chain"))
    a = ap.parse_args(argv)
    spy = shutil.which("py-spy") or str(Path(sys.executable).with_name("py-spy"))
    if not Path(spy).exists():
        print("py-spy is not installed (it comes with `make setup`)", file=sys.stderr)
        return 2
    a.out.mkdir(parents=True, exist_ok=True)
    result: list[dict[str, Any]] = []
    with children(a.out / "logs") as kids:
        chain = Chain(kids, free_port())
        try:
            chain.start_fixed()
            chain.grow(a.n)
            chain.use_bridge(a.mode)
            before = len(kids.procs)
            window = a.seconds + 6.0
            worker = threading.Thread(
                target=lambda: result.append(chain.measure(a.n, a.mode, window)), daemon=True
            )
            worker.start()
            end = time.monotonic() + 60
            while len(kids.procs) == before:  # the arbiter of this measurement
                if time.monotonic() > end or not worker.is_alive():
                    raise RuntimeError("the arbiter did not start")
                time.sleep(0.05)
            time.sleep(3.0)  # settled: fused commands flow
            targets = {
                "arbiter": kids.procs[before].pid,
                "bridge": chain.fixed[0].pid,
                "probe": chain.behaviors[PROBE].pid,
            }
            record = [spy, "record", "-d", str(int(a.seconds)), "-r", str(RATE_HZ), "-f", "raw"]
            spies = [
                subprocess.Popen(
                    [
                        *record,
                        "--gil",
                        "--threads",
                        "-p",
                        str(pid),
                        "-o",
                        str(a.out / f"{name}.txt"),
                    ],
                    stdout=subprocess.DEVNULL,
                    stderr=subprocess.DEVNULL,
                )
                for name, pid in targets.items()
            ]
            for s in spies:
                s.wait(timeout=a.seconds + 60)
            worker.join(timeout=window + 60)
        finally:
            chain.close()
    report: dict[str, Any] = {"n": a.n, "mode": a.mode, "seconds": a.seconds, "processes": {}}
    for name in ("arbiter", "bridge", "probe"):
        report["processes"][name] = summarize(a.out / f"{name}.txt", a.seconds)
    if result:
        r = result[0]
        report["latency_ms"] = {
            k: r[k].get("p50_ms") for k in ("arbiter", "bridge_stage", "actuator", "received")
        }
        report["arbiter_cycles_per_s"] = r["arbiter_cycles_per_s"]
    (a.out / "profile.json").write_text(json.dumps(report, indent=1))
    for name, p in report["processes"].items():
        print(f"{name}: {p['cores']:.3f} cores of Python work (GIL held)")
        for label in ("inclusive", "own"):
            print(f"  {label}: " + ", ".join(f"{k} {v:.0%}" for k, v in p[label][:8]))
    print("p50 ms:", report.get("latency_ms"), "cycles/s:", report.get("arbiter_cycles_per_s"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
