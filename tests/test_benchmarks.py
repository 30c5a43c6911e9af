"""The benchmark suite runs end to end (tiny size): results, tables and plots appear.

No timing is asserted: the figures only have to exist and be positive.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parent.parent

pytestmark = pytest.mark.integration


def _positive(value: Any, what: str) -> None:
    assert isinstance(value, int | float) and value > 0, f"{what} = {value!r}"


@pytest.mark.timeout(150)
def test_suite_runs_tiny(tmp_path: Path) -> None:
    out = tmp_path / "bench"
    proc = subprocess.run(
        [sys.executable, "-m", "benchmarks", "--tiny", "--out", str(out)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=140,
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    results = json.loads((out / "results.json").read_text())
    sections = ("meta", "fusion_cost", "regard_cost", "path_cost", "bus_hop", "arbiter_capacity")
    sections = (*sections, "chain")
    for section in (*sections, "startup"):
        assert section in results, section
        assert "error" not in results[section], results[section]

    fc = results["fusion_cost"]
    for table in ("fuse", "weighted_sum"):
        assert {(r["n"], r["k"]) for r in fc[table]} == {
            (n, k) for n in (2, 8, 32, 128) for k in (51, 201, 1001)
        }
        for r in fc[table]:
            _positive(r["median_us"], f"{table} {r['n']}x{r['k']}")
            _positive(r["best_us"], f"{table} {r['n']}x{r['k']}")
    assert len(fc["arbiter_cycle"]) == 12
    for r in fc["arbiter_cycle"]:
        for stage in ("decode", "offer", "cycle", "encode", "total"):
            _positive(r[f"{stage}_us"], f"arbiter cycle {stage} {r['n']}x{r['k']}")
    _positive(fc["target"]["measured_us"], "fusion target")
    assert isinstance(fc["target"]["met"], bool)

    rc = results["regard_cost"]
    assert rc["candidates"] == 71 * 14 and rc["map_cells"] == 200 * 200
    for case in ("arbitrate", "arbitrate_cached", "hold", "direct_sum"):
        _positive(rc["median_ms"][case], f"regard {case}")
    assert isinstance(rc["target"]["met"], bool)
    pc = results["path_cost"]
    assert (pc["candidates"], pc["samples"], pc["elements"]) == (51, 80, 10_000)
    for case in ("decide", "decide_no_refine", "direct"):
        _positive(pc["median_ms"][case], f"path {case}")

    bh = results["bus_hop"]
    for pinning in ("unpinned", "pinned"):
        for mode in ("raw", "typed"):
            for kind in ("small", "votes"):
                s = bh["round_trip"][pinning][mode][kind]
                for stat in ("p50_us", "p99_us", "max_us"):
                    _positive(s[stat], f"{pinning} {mode} {kind} {stat}")
                assert s["n"] == 30
        for kind in ("small", "votes"):
            _positive(bh["round_trip"][pinning]["ratio_typed_raw_p50"][kind], "rtt ratio")
    for mode in ("raw", "typed"):
        for kind in ("small", "votes"):
            _positive(bh["throughput"][mode][kind]["msg_per_s"], f"throughput {mode} {kind}")
            _positive(bh["throughput"][mode][kind]["received"], f"received {mode} {kind}")
    for kind in ("small", "votes"):
        _positive(bh["throughput"]["ratio_typed_raw"][kind], "throughput ratio")

    ac = results["arbiter_capacity"]
    assert ac["runs"]
    for r in ac["runs"]:
        for key in ("votes_per_s", "cycles_per_s", "cpu_us_per_vote", "offered_votes_per_s"):
            _positive(r[key], f"arbiter capacity {key}")
        assert r["valid_behaviors_last_report"] == 32
    assert isinstance(ac["target"]["met"], bool)

    ch = results["chain"]
    assert {(r["n_behaviors"], r["mode"]) for r in ch["runs"]} == {
        (n, mode) for n in (1, 2) for mode in ("rate", "arrival", "forward")
    }
    for r in ch["runs"]:
        what = f"chain N={r['n_behaviors']} {r['mode']}"
        assert r["changes"] > 0 and r["actuator"]["n"] > 0, what
        for stage in ("arbiter", "actuator", "received"):
            for stat in ("p50_ms", "p99_ms", "max_ms"):
                _positive(r[stage][stat], f"{what} {stage} {stat}")
        # Every command decodes to a probe level: the marker method holds.
        assert r["unknown_actuator"] == 0 and r["unknown_drive"] == 0, what
        _positive(r["arbiter_cycles_per_s"], f"{what} cycles/s")

    su = results["startup"]
    assert su["repeats"] == 1 and len(su["runs"]) == 1
    for r in su["runs"]:
        for ev in ("run_file_s", "first_actuator_s", "first_moving_s", "down_s"):
            _positive(r[ev], f"startup {ev}")
        assert r["up_exit_code"] == 0 and r["left_running"] == 0, r
    _positive(su["median_s"]["first_moving"], "startup median")
    assert "skipped" in results["peers"]  # opt-in: recorded with the reason

    md = (out / "results.md").read_text()
    assert "| figure | measured | target |" in md and "## Arbiter capacity" in md
    assert "## Vote-to-actuator chain" in md and "## Start-up" in md
    pngs = sorted(p.name for p in out.glob("*.png"))
    assert pngs, "no plot written"
    assert all((out / p).stat().st_size > 1000 for p in pngs)
