"""The lockstep navigation benchmark: the demo mission's components in one process."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from benchmarks.navbench import default_scenarios, run_lockstep, run_suite

ROOT = Path(__file__).resolve().parent.parent
DEMO = ROOT / "deployments" / "demo.toml"
DILEMMA = ROOT / "deployments" / "dilemma.toml"


def test_default_scenario_fusion_reaches_goal() -> None:
    r = run_lockstep(DEMO, scenario="default", seed=0, strategy="fusion", interpolate=True)
    assert r["reached_goal"], r["reason"]
    assert r["collisions"] == 0
    assert r["min_clearance_m"] > 0
    assert r["cycles_without_command"] <= 2  # only before the first votes
    assert r["watchdog_stops"] == 0
    assert r["bad_messages"] == 0
    assert r["strategy"] == "fusion"
    assert r["interpolate"] is True
    assert r["seed"] == 0
    traj = r["trajectory"]
    assert len(traj) > 10
    assert all(len(p) == 2 for p in traj)
    assert abs(traj[-1][0] - 40.0) < 1.0  # the default scenario's goal is (40, 0)
    for key in ("path_length_m", "path_ratio", "sign_flips", "mean_abs_dk", "duration_s"):
        assert key in r


def test_dilemma_fusion_passes_average_collides() -> None:
    fusion = run_lockstep(
        DILEMMA, scenario="average_trap", seed=0, strategy="fusion", interpolate=True
    )
    assert fusion["reached_goal"], fusion["reason"]
    assert fusion["collisions"] == 0
    average = run_lockstep(
        DILEMMA, scenario="average_trap", seed=0, strategy="average", interpolate=True
    )
    assert not average["reached_goal"]
    assert average["collisions"] >= 1


def test_lockstep_is_deterministic_and_interpolate_is_applied() -> None:
    def run(interpolate: bool) -> dict[str, Any]:
        return run_lockstep(
            DILEMMA, scenario="average_trap", seed=0, strategy="fusion", interpolate=interpolate
        )

    a, b, c = run(True), run(True), run(False)
    assert a["trajectory"] == b["trajectory"]
    assert a["mean_abs_dk"] == b["mean_abs_dk"]
    assert c["interpolate"] is False
    assert c["trajectory"] != a["trajectory"]  # nearest-bin commands drive differently


def test_ablation_overrides_and_disable() -> None:
    r = run_lockstep(
        DILEMMA,
        scenario="average_trap",
        seed=0,
        strategy="fusion",
        interpolate=True,
        disable=("right",),
        params={"goal": {"rate_hz": 5.0}},
    )
    assert r["disabled"] == ["right"]
    assert r["overrides"] == {"goal": {"rate_hz": 5.0}}
    assert r["reached_goal"]
    with pytest.raises(ValueError, match="no process named"):
        run_lockstep(
            DILEMMA,
            scenario="average_trap",
            seed=0,
            strategy="fusion",
            interpolate=True,
            disable=("nonexistent",),
        )


def test_run_suite_writes_results_table_and_plots(tmp_path: Path) -> None:
    results = run_suite(
        DEMO,
        ["average_trap", "gen:narrow_gap:0"],
        strategies=("fusion",),
        interpolate=(True,),
        out_dir=tmp_path,
        time_limit_s=40.0,
        progress=False,
    )
    assert [r["scenario"] for r in results] == ["average_trap", "gen:narrow_gap:0"]
    for name in ("results.json", "results.md", "success.png", "trajectories.png"):
        assert (tmp_path / name).is_file(), name
        assert (tmp_path / name).stat().st_size > 0
    assert len(json.loads((tmp_path / "results.json").read_text())) == 2
    md = (tmp_path / "results.md").read_text()
    assert "| fusion |" in md
    assert "goal reached" in md


def test_default_scenarios() -> None:
    specs = default_scenarios()
    assert len(specs) >= 20
    assert "default" in specs
    assert "average_trap" in specs
    kinds = {s.split(":")[1] for s in specs if s.startswith("gen:")}
    assert kinds == {"clutter", "corridor", "u_trap", "road", "narrow_gap"}


def test_the_path_arbiter_runs_in_lockstep_on_the_default_scenario() -> None:
    """The benchmark's ``path`` column: deployments/path.toml, the same scenario."""
    kw: dict[str, Any] = {"scenario": "default", "seed": 0, "strategy": "path", "interpolate": True}
    r = run_lockstep(ROOT / "deployments" / "path.toml", **kw)
    assert r["reached_goal"] is True, {k: r[k] for k in ("reason",)}
    assert r["collisions"] == 0, {k: r[k] for k in ("reason",)}
    with pytest.raises(ValueError, match="does not match"):
        run_lockstep(DEMO, **kw)
