"""``python -m benchmarks [--quick | --tiny] [--out DIR] [--only SECTION ...]``.

Writes ``results.json``, ``results.md`` (Markdown tables) and PNG plots into DIR
(default ``out/bench``); child-process logs go to ``DIR/logs``. The exit code is 1
if a section failed (its error is recorded in results.json), else 0.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

from benchmarks import SCALES, Scale, machine
from benchmarks.chain import MODE_TITLES, target_rows

SECTIONS = (
    "fusion_cost",
    "regard_cost",
    "path_cost",
    "behavior_cost",
    "bus_hop",
    "arbiter_capacity",
    "chain",
    "startup",
    "peers",
)
OPT_IN = ("peers",)  # run only when named with --only (``make bench-peers``)
HOP_TARGET = 1.3  # typed round trip p50 / raw zenoh-python's (issue #16)
CHAIN_TARGET = 0.5  # chain p50 / each peer's


def _met(ok: bool) -> str:
    return "met" if ok else "missed"


def _section(name: str) -> tuple[Callable[[Scale, Path], dict[str, Any]], Callable[..., list[str]]]:
    if name == "fusion_cost":
        from benchmarks import fusion_cost as mod
    elif name == "regard_cost":
        from benchmarks import regard_cost as mod  # type: ignore[no-redef]
    elif name == "path_cost":
        from benchmarks import path_cost as mod  # type: ignore[no-redef]
    elif name == "behavior_cost":
        from benchmarks import behavior_cost as mod  # type: ignore[no-redef]
    elif name == "bus_hop":
        from benchmarks import bus_hop as mod  # type: ignore[no-redef]
    elif name == "chain":
        from benchmarks import chain as mod  # type: ignore[no-redef]
    elif name == "startup":
        from benchmarks import startup as mod  # type: ignore[no-redef]
    elif name == "peers":
        from benchmarks import peers as mod  # type: ignore[no-redef]
    else:
        from benchmarks import arbiter_capacity as mod  # type: ignore[no-redef]
    return mod.run, mod.markdown


def summary(results: dict[str, Any]) -> list[str]:
    """The headline figures and targets, as a Markdown table."""
    rows: list[tuple[str, str, str]] = []
    fc = results.get("fusion_cost", {})
    if "target" in fc:
        t = fc["target"]
        got = f"{t['measured_us']:.1f} µs"
        if "ratio" in t:  # fuse over a single w @ v of the same size, in the same run
            got = f"{t['ratio']:.1f}x ({got} / {t['matmul_us']:.1f} µs)"
        rows.append((t["what"], got, "met" if t["met"] else "missed"))
    rc = results.get("regard_cost", {})
    if "target" in rc:
        t = rc["target"]
        rows.append((t["what"], f"{t['measured_ms']:.2f} ms", _met(t["met"])))
    pc = results.get("path_cost", {})
    if "target" in pc:
        t = pc["target"]
        rows.append((t["what"], f"{t['measured_ms']:.1f} ms", _met(t["met"])))
    bc = results.get("behavior_cost", {})
    if "target" in bc:
        t = bc["target"]
        rows.append((t["what"], f"{t['measured_ms']:.3f} ms", _met(t["met"])))
    ac = results.get("arbiter_capacity", {})
    if "target" in ac:
        t = ac["target"]
        rows.append(
            (
                t["what"] + " (stock arbiter)",
                f"{t['measured_votes_per_s']:.0f} votes/s at {t['measured_cycles_per_s']:.1f} Hz",
                "met" if t["met"] else "missed",
            )
        )
    bh = results.get("bus_hop", {})
    if "round_trip" in bh:
        for pinning in ("unpinned", "pinned"):
            r = bh["round_trip"][pinning]["ratio_typed_raw_p50"]
            rows.append(
                (
                    f"round trip p50 typed/raw, {pinning}",
                    f"small {r['small']:.2f}x, votes {r['votes']:.2f}x",
                    f"<= {HOP_TARGET}x: " + _met(max(r["small"], r["votes"]) <= HOP_TARGET),
                )
            )
        r = bh["throughput"]["ratio_typed_raw"]
        rows.append(
            (
                "one-way throughput typed/raw",
                f"small {r['small']:.2f}x, votes {r['votes']:.2f}x",
                "(no target)",
            )
        )
    ch = results.get("chain", {})
    for r in ch.get("runs", []):
        if r["n_behaviors"] == max(x["n_behaviors"] for x in ch["runs"]) and r["actuator"]["n"]:
            mode = MODE_TITLES[r["mode"]]
            rows.append(
                (
                    f"vote -> actuator write, {r['n_behaviors']} behaviors, arbiter {mode}",
                    f"p50 {r['actuator']['p50_ms']:.1f} ms, p99 {r['actuator']['p99_ms']:.1f} ms",
                    "(no target)",
                )
            )
    rows += target_rows(ch)
    su = results.get("startup", {}).get("median_s", {})
    if "first_moving" in su:
        rows.append(
            (
                "`damn up` demo -> first moving actuator command (median)",
                f"{su['first_moving']:.2f} s",
                "(no target)",
            )
        )
    for variant, res in results.get("startup", {}).get("variants", {}).items():
        m, mem = res["median_s"].get("first_moving"), res["memory_mb"].get("rss_mb")
        if m is None or mem is None:
            continue
        t = results["startup"]["target"]
        rows.append(
            (
                f"the demo, {variant}: first moving command (median), resident memory",
                f"{m:.2f} s, {mem:.0f} MB",
                ("met" if t["met"] else "missed") if variant == "one group" else "(beside it)",
            )
        )
    if "ratios_best" in (pe := results.get("peers", {})):
        from benchmarks import peers

        rows += peers.summary_rows(pe, CHAIN_TARGET)
    lines = ["| figure | measured | target |", "|---|---|---|"]
    lines += [f"| {a} | {b} | {c} |" for a, b, c in rows]
    return [*lines, ""]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__)
    size = ap.add_mutually_exclusive_group()
    size.add_argument("--quick", action="store_true", help="smaller runs (about a minute)")
    size.add_argument("--tiny", action="store_true", help="smoke-test size (tests use it)")
    ap.add_argument("--out", type=Path, default=Path("out/bench"), help="output directory")
    ap.add_argument("--only", nargs="+", choices=SECTIONS, help="run only these sections")
    a = ap.parse_args(argv)
    scale = SCALES["tiny" if a.tiny else "quick" if a.quick else "full"]
    out: Path = a.out
    out.mkdir(parents=True, exist_ok=True)
    started = time.time()
    results: dict[str, Any] = {
        "meta": {
            "scale": scale.name,
            "started_unix": started,
            "machine": machine(),
            "sections": {},
        }
    }
    failed = False
    md: list[str] = []
    for name in a.only or [s for s in SECTIONS if s not in OPT_IN]:
        run, markdown = _section(name)
        print(f"[benchmarks] {name} ({scale.name}) ...", file=sys.stderr, flush=True)
        t0 = time.perf_counter()
        try:
            results[name] = run(scale, out)
            md += markdown(results[name])
        except Exception as e:  # record and go on with the other sections
            failed = True
            results[name] = {"error": f"{type(e).__name__}: {e}"}
            traceback.print_exc()
            md += [f"## {name}", "", f"FAILED: {results[name]['error']}", ""]
        dt = time.perf_counter() - t0
        results["meta"]["sections"][name] = {"seconds": round(dt, 2)}
        print(f"[benchmarks] {name} done in {dt:.1f} s", file=sys.stderr, flush=True)
    if not a.only:  # opt-in sections are recorded as skipped, with the reason
        from benchmarks import peers

        why = peers.skip_reason() or "opt-in section: run `make bench-peers` (`--only peers`)"
        results["peers"] = {"skipped": why}
        md += peers.markdown(results["peers"])
    results["meta"]["duration_s"] = round(time.time() - started, 2)
    (out / "results.json").write_text(json.dumps(results, indent=1) + "\n")
    m = results["meta"]["machine"]
    head = [
        "# damn benchmark results",
        "",
        f"Scale `{scale.name}`, {m['cpus']} CPUs ({m['cpu_model']}), Python {m['python']}, "
        + ", ".join(f"{k} {v}" for k, v in m["versions"].items())
        + f"; total {results['meta']['duration_s']:.0f} s. "
        "Absolute times are noisy on this VM: compare ratios within one run.",
        "",
        *summary(results),
    ]
    plots = [p for name in SECTIONS for p in results.get(name, {}).get("plots", [])]
    tail = ["## Plots", "", *[f"![{p}]({p})" for p in plots], ""]
    (out / "results.md").write_text("\n".join(head + md + tail))
    print(f"[benchmarks] wrote {out / 'results.json'} and {out / 'results.md'}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
