"""Pictures of a recorded run: what they are drawn from, checked against the recording."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from damn.cli import app
from damn.messages import unpack_f32
from damn.operator.plot import Run, load_run
from damn.operator.recording import decoded
from damn.operator.scene import contributions
from damn.record import summarize

from .harness import ROOT
from .operator_demo import MIN_CYCLES, NS, recorded_demo

pytestmark = [pytest.mark.integration, pytest.mark.timeout(300)]  # the first test records


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return recorded_demo(tmp_path_factory)


@pytest.fixture(scope="module")
def run(demo: Path) -> Run:
    return load_run(demo)


def test_the_run_is_what_the_recording_holds(demo: Path, run: Run) -> None:
    keys = summarize(demo)["keys"]
    assert run.ns == NS
    assert run.turn == "turn"
    assert run.speed == "speed"
    assert len(run.reports) == keys[f"damn/{NS}/report/turn"]["messages"] >= MIN_CYCLES
    assert len(run.poses) == keys[f"damn/{NS}/state/vehicle"]["messages"]
    assert len(run.speeds) == keys[f"damn/{NS}/cmd/speed"]["messages"]
    assert run.scenario == "default"
    times = [t for t, _ in run.reports]
    stamps = [m.stamp_ns for _, m in decoded(demo, lambda k: k.startswith(f"damn/{NS}/report/"))]
    assert run.t0_ns == min(stamps)  # time 0: the first arbiter report
    assert times == sorted(times)
    assert times[0] >= 0.0
    # The scans' returns are where the obstacles are: near the trajectory, not at its origin.
    pts = np.vstack(run.scan_points)
    assert len(pts) > 100
    assert np.all(np.isfinite(pts))
    # report_at: the last cycle at or before the instant.
    mid = times[len(times) // 2]
    t, rep = run.report_at(mid + 1e-6)
    assert t == mid
    assert rep is run.reports[len(times) // 2][1]


def test_contributions_add_up_to_the_fused_vote_at_the_chosen_option(run: Run) -> None:
    """Each behavior's share (weight / sum of valid weights x its vote at the chosen bin)
    adds up to the arbiter's own normalized weighted sum there."""
    checked = 0
    for _, rep in run.reports:
        if rep.command is None or rep.chosen_bin < 0:
            assert contributions(rep) == {}
            continue
        shares = contributions(rep)
        assert set(shares) == {b.name for b in rep.behaviors if b.status == "valid"}
        fused = unpack_f32(rep.weighted)[rep.chosen_bin]
        assert sum(shares.values()) == pytest.approx(fused, abs=1e-5)
        checked += 1
    assert checked >= 0.9 * len(run.reports)


def test_damn_plot_draws_a_png(demo: Path, run: Run, tmp_path: Path) -> None:
    import matplotlib.image

    lo, hi = run.span
    out = tmp_path / "run.png"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "damn",
            "plot",
            str(demo),
            "-o",
            str(out),
            "--at",
            f"{lo + 0.3 * (hi - lo):.2f}",
            "--at",
            f"{lo + 0.8 * (hi - lo):.2f}",
        ],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    assert f"{len(run.reports)} cycles of 'turn'" in r.stdout
    img = matplotlib.image.imread(str(out))
    assert img.ndim == 3
    assert img.shape[0] > 1000
    assert img.shape[1] > 1000
    ink = np.mean(img[..., :3], axis=2) < 0.5  # dark pixels: lines, text, returns
    assert 0.005 < ink.mean() < 0.5


@pytest.mark.parametrize(
    ("args", "named"),
    [(["--at", "99999"], "--at 99999"), (["--at", "-50"], "--at -50"), (["--arbiter", "x"], "x")],
)
def test_bad_arguments_are_one_line_naming_them(
    demo: Path, tmp_path: Path, args: list[str], named: str
) -> None:
    r = CliRunner().invoke(app, ["plot", str(demo), "-o", str(tmp_path / "x.png"), *args])
    assert r.exit_code == 2, (r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert named in lines[0], r.stderr
    assert not (tmp_path / "x.png").exists()


def test_a_missing_file_is_named(tmp_path: Path) -> None:
    r = CliRunner().invoke(app, ["plot", str(tmp_path / "none.mcap")])
    assert r.exit_code == 2
    assert "none.mcap" in r.stderr
