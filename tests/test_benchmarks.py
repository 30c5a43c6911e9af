"""The benchmark suite runs end to end (tiny size): results, tables and plots appear.

No timing is asserted: the figures only have to exist and be positive.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parent.parent

pytestmark = pytest.mark.integration


def _positive(value: Any, what: str) -> None:
    assert isinstance(value, int | float), f"{what} = {value!r}"
    assert value > 0, f"{what} = {value!r}"


def run_tiny(out: Path, timeout: float) -> tuple[int, str]:
    """``python -m benchmarks --tiny`` in a session of its own: on a timeout the whole
    group (the chain's processes too) is killed, never left running."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "benchmarks", "--tiny", "--out", str(out)],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        _, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        _, err = proc.communicate()
        raise AssertionError(
            f"benchmarks --tiny still running after {timeout:g} s:\n{err[-3000:]}"
        ) from None
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)  # anything of its group left behind
    return proc.returncode, err


@pytest.mark.timeout(330)
def test_suite_runs_tiny(tmp_path: Path) -> None:
    out = tmp_path / "bench"
    code, err = run_tiny(out, timeout=300)  # 113 s on 2 busy cores: a hang guard only
    assert code == 0, err[-4000:]
    results = json.loads((out / "results.json").read_text())
    sections = ("meta", "fusion_cost", "regard_cost", "path_cost", "behavior_cost", "bus_hop")
    sections = (*sections, "arbiter_capacity")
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
    assert rc["candidates"] == 71 * 14
    assert rc["map_cells"] == 200 * 200
    for case in ("arbitrate", "arbitrate_cached", "hold", "direct_sum"):
        _positive(rc["median_ms"][case], f"regard {case}")
    assert isinstance(rc["target"]["met"], bool)
    pc = results["path_cost"]
    assert (pc["candidates"], pc["samples"], pc["elements"]) == (51, 80, 10_000)
    for case in ("decide", "decide_no_refine", "direct"):
        _positive(pc["median_ms"][case], f"path {case}")
    bc = results["behavior_cost"]
    assert [r["beams"] for r in bc["avoid"]] == [61, 181, 721]
    for r in bc["avoid"]:
        _positive(r["median_ms"], f"avoid vote {r['beams']} beams")
        _positive(r["best_ms"], f"avoid vote {r['beams']} beams")
    assert isinstance(bc["target"]["met"], bool)  # a figure, not a test: met or missed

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
        assert r["changes"] > 0, what
        assert r["actuator"]["n"] > 0, what
        for stage in ("arbiter", "actuator", "received"):
            for stat in ("p50_ms", "p99_ms", "max_ms"):
                _positive(r[stage][stat], f"{what} {stage} {stat}")
        # Every command decodes to a probe level: the marker method holds.
        assert r["unknown_actuator"] == 0, what
        assert r["unknown_drive"] == 0, what
        _positive(r["arbiter_cycles_per_s"], f"{what} cycles/s")
        if r["n_behaviors"] == 1:  # measured against the floor of the same run
            _positive(r["floor_ratio"]["p50_ms"], f"{what} damn/floor")
    assert [f["n_behaviors"] for f in ch["floor"]] == [1]
    for stat in ("p50_ms", "p99_ms"):
        _positive(ch["floor"][0]["actuator"][stat], f"floor {stat}")

    su = results["startup"]
    assert su["repeats"] == 1
    assert len(su["runs"]) == 1
    for r in su["runs"]:
        for ev in ("run_file_s", "first_actuator_s", "first_moving_s", "down_s"):
            _positive(r[ev], f"startup {ev}")
        assert r["up_exit_code"] == 0, r
        assert r["left_running"] == 0, r
    _positive(su["median_s"]["first_moving"], "startup median")
    assert set(su["variants"]) == {"processes", "one group"}
    for variant, res in su["variants"].items():
        for r in res["runs"]:
            _positive(r["first_moving_s"], f"startup {variant}")
            assert r["left_running"] == 0, r
            _positive(r["memory"]["rss_mb"], f"{variant} memory")
    # one group is fewer processes: the supervisor, the router, the group
    procs = {v: res["runs"][0]["memory"]["processes"] for v, res in su["variants"].items()}
    assert procs["one group"] < procs["processes"], procs
    assert isinstance(su["target"]["met"], bool)
    assert "skipped" in results["peers"]  # opt-in: recorded with the reason

    md = (out / "results.md").read_text()
    assert "| figure | measured | target |" in md
    assert "## Arbiter capacity" in md
    assert "## Vote-to-actuator chain" in md
    assert "vote -> actuator p50 damn/floor" in md
    assert "## Start-up" in md
    assert "## Behavior vote cost" in md
    pngs = sorted(p.name for p in out.glob("*.png"))
    assert pngs, "no plot written"
    assert all((out / p).stat().st_size > 1000 for p in pngs)
