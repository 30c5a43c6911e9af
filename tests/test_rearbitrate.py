"""Re-deciding a recorded demo: the recorded commands come out again bit for bit; what-ifs
decide what the changed arbiter would have (checked against fusion by hand)."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

import damn.fusion as fusion
from damn.cli import app
from damn.messages import ArbiterReport, TurnCommand, unpack_f32
from damn.operator.rearbitrate import GroupResult, Rearbitration, parse_sets, rearbitrate
from damn.operator.recording import decoded
from damn.spaces import curvature_space

from .harness import ROOT
from .operator_demo import MIN_CYCLES, NS, recorded_demo

pytestmark = [pytest.mark.integration, pytest.mark.timeout(300)]  # the first test records


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return recorded_demo(tmp_path_factory)


@pytest.fixture(scope="module")
def exact(demo: Path) -> Rearbitration:
    return rearbitrate(demo)


@pytest.fixture(scope="module")
def reports(demo: Path) -> dict[tuple[int, int], ArbiterReport]:
    """The recorded turn reports by cycle (stamp, seq: on simulated time two cycles may
    share a stamp), read independently of the module under test's bookkeeping."""
    return {
        (m.stamp_ns, m.seq): m
        for s, m in decoded(demo, lambda k: k == f"damn/{NS}/report/turn")
        if isinstance(m, ArbiterReport)
    }


def _drive(r: Rearbitration) -> GroupResult:
    (g,) = [g for g in r.groups if g.core == "DriveCore"]
    return g


def damn(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "damn", *args],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
    )


def test_every_complete_cycle_is_re_decided_bit_for_bit(
    exact: Rearbitration, demo: Path, reports: dict[tuple[int, int], ArbiterReport]
) -> None:
    g = _drive(exact)
    summary = "\n".join(exact.lines())
    print(summary)  # the numbers, for the record
    assert g.arbiters == ["turn", "speed"], summary
    assert g.name == "arbiter", summary
    assert g.cycles == len(reports) >= MIN_CYCLES, summary
    # The recorder joined before the arbiter cycled: (almost) every cycle has its inputs.
    assert g.complete >= 0.9 * g.cycles, summary
    assert g.pose_source == "report", summary
    recorded_turns = [
        m
        for _, m in decoded(demo, lambda k: k == f"damn/{NS}/cmd/turn")
        if isinstance(m, TurnCommand)
    ]
    for key in ("cmd/turn", "cmd/speed", "cmd/drive"):
        o = g.outputs[key]
        assert o.compared >= 0.8 * g.complete, (key, summary)
        assert o.identical == o.compared, (key, o.first_difference)
        assert o.changed == 0, (key, o.first_difference)
    # Each compared turn command is a recorded one, and the re-decided values are its own.
    by_cycle = {(c.stamp_ns, c.seq): c.curvature for c in recorded_turns}
    o = g.outputs["cmd/turn"]
    cycles = list(zip(o.stamp_ns, o.seq, strict=True))
    with_cmd = [(c, v) for c, v in zip(cycles, o.redecided, strict=True) if v is not None]
    assert with_cmd
    assert all(by_cycle[c] == v for c, v in with_cmd)
    # The reports are re-made byte for byte too (statuses, curves, latencies, candidates).
    assert g.reports_compared == 2 * g.complete
    assert g.reports_identical == g.reports_compared, summary
    assert exact.exact
    assert "regard" in exact.skipped  # the field-of-regard core is not re-decided


def test_a_wrong_configuration_is_caught(demo: Path) -> None:
    """The comparison can fail: smoothing the fused curve more changes the decisions."""
    r = rearbitrate(demo, overrides=parse_sets(["turn.smoothing_sigma_bins=3.0"]))
    o = _drive(r).outputs["cmd/turn"]
    assert o.changed > 0
    assert o.identical < o.compared
    assert not r.exact
    speed = _drive(r).outputs["cmd/speed"]
    assert speed.identical == speed.compared  # the speed arbiter did not change


def _valid(rep: ArbiterReport) -> list[tuple[str, float, np.ndarray]]:
    return [(b.name, b.weight, unpack_f32(b.votes)) for b in rep.behaviors if b.status == "valid"]


def test_other_weights_decide_what_fusion_gives_by_hand(
    demo: Path, reports: dict[tuple[int, int], ArbiterReport]
) -> None:
    r = rearbitrate(demo, overrides=parse_sets(["turn.weights.avoid=0.2"]))
    g = _drive(r)
    o = g.outputs["cmd/turn"]
    assert o.changed > 0, "\n".join(r.lines())
    assert g.outputs["cmd/speed"].changed == 0
    space = curvature_space(51, 0.5)  # deployments/demo.toml's turn arbiter
    checked = 0
    for cycle, new in zip(zip(o.stamp_ns, o.seq, strict=True), o.redecided, strict=True):
        rows = _valid(reports[cycle])
        if new is None or not any(n == "avoid" for n, _, _ in rows):
            continue  # avoid not counted (no weight in this mode): other statuses would change
        w = np.array([0.2 if n == "avoid" else wt for n, wt, _ in rows])
        by_hand = fusion.fuse(space, np.vstack([v for _, _, v in rows]), w, sigma_bins=1.0)
        assert new == by_hand.command, cycle
        checked += 1
    assert checked >= 0.5 * o.compared


def test_averaging_decides_the_weighted_mean_of_preferences(
    demo: Path, reports: dict[tuple[int, int], ArbiterReport]
) -> None:
    r = rearbitrate(demo, strategy="average")
    g = _drive(r)
    assert g.strategy == "average"
    assert g.recorded_strategy == "fusion"
    o = g.outputs["cmd/turn"]
    assert o.changed > 0
    space = curvature_space(51, 0.5)
    checked = 0
    for cycle, new in zip(zip(o.stamp_ns, o.seq, strict=True), o.redecided, strict=True):
        rows = _valid(reports[cycle])
        if new is None:
            assert not rows
            continue
        preferred = fusion.preferred_commands(space, np.vstack([v for _, _, v in rows]))
        assert new == fusion.weighted_average_command(preferred, [wt for _, wt, _ in rows])
        checked += 1
    assert checked == sum(v is not None for v in o.redecided) > 0


def test_the_command_line(demo: Path, tmp_path: Path) -> None:
    png = tmp_path / "re.png"
    r = damn("replay", str(demo), "--rearbitrate", "--json")  # the console script
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["exact"] is True
    assert out["ns"] == NS
    c = CliRunner().invoke(
        app,
        [
            "replay",
            str(demo),
            "--rearbitrate",
            "--set",
            "turn.weights.avoid=0.5",
            "--plot",
            str(png),
        ],
    )
    assert c.exit_code == 0, c.stderr
    assert "cmd/turn" in c.stdout
    assert "bit-identical" in c.stdout
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize(
    ("args", "named"),
    [
        (["--rearbitrate", "--set", "turn.weights"], "turn.weights"),
        (["--rearbitrate", "--set", "nosuch.weights.avoid=1"], "nosuch"),
        (["--rearbitrate", "--set", "turn.bins=two"], "bins"),
        (["--rearbitrate", "--strategy", "sideways"], "sideways"),
        (["--set", "turn.weights.avoid=1"], "--set"),
    ],
)
def test_bad_arguments_are_one_line_naming_them(demo: Path, args: list[str], named: str) -> None:
    r = CliRunner().invoke(app, ["replay", str(demo), *args])  # in-process: quicker
    assert r.exit_code == 2, (r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert named in lines[0], r.stderr


def test_parse_sets() -> None:
    assert parse_sets(["turn.weights.avoid=0.5", "turn.weights.seek_goal=1", "speed.x=true"]) == {
        "turn": {"weights": {"avoid": 0.5, "seek_goal": 1}},
        "speed": {"x": True},
    }
    assert parse_sets(["turn.strategy=average"]) == {"turn": {"strategy": "average"}}
    for bad in ("turn=1", "turn.=1", ".weights=1", "turn.weights"):
        with pytest.raises(ValueError, match=re.escape("ARBITER.KEY=VALUE")):
            parse_sets([bad])
