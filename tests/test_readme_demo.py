"""The README's "More to try" demo lines, run as typed (real processes over Zenoh on
loopback), each checked against what its comment says; and `damn demo`'s scenario names.

Each line gets ``--speedup``, ``--headless`` and ``--out`` appended (faster, quiet, in a
temporary folder); the scenario's own time limit ends a run that goes nowhere.
"""

from __future__ import annotations

import json
import shlex
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parent.parent
ENDINGS = ("goal reached", "collision (stuck in contact)", "time limit")


def readme_line(args: str) -> list[str]:
    """The README's ``.venv/bin/damn demo ARGS`` line, as the argument list after ``damn``
    (a line the README no longer has fails the test: keep the two in step)."""
    for line in (ROOT / "README.md").read_text().splitlines():
        command = line.split("#", 1)[0].strip()
        if command == f".venv/bin/damn demo {args}":
            return shlex.split(command)[1:]
    raise AssertionError(f"README.md has no line `.venv/bin/damn demo {args}`")


def run_line(args: str, tmp: Path) -> tuple[subprocess.CompletedProcess[str], dict[str, Any]]:
    argv = [*readme_line(args), "--speedup", "8", "--headless", "--out", str(tmp)]
    r = subprocess.run(
        [sys.executable, "-m", "damn", *argv],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=400,
    )
    assert r.returncode == 0, f"damn {' '.join(argv)}: exit {r.returncode}\n{r.stderr[-3000:]}"
    summary: dict[str, Any] = json.loads((tmp / "summary.json").read_text())
    assert summary["reason"].startswith(ENDINGS), summary  # not "process failed"
    assert summary["turn_cycles"] > 0, summary
    return r, summary


@pytest.mark.timeout(450)
def test_dead_end_gets_out_in_reverse(tmp_path: Path) -> None:
    """`--scenario gen:dead_end:0`: a blind pocket, out only in reverse (no road here)."""
    _, s = run_line("--scenario gen:dead_end:0", tmp_path)
    assert s["reached_goal"] is True, s
    assert s["recoveries"] >= 1, s
    assert "recovery" in s["modes"], s


@pytest.mark.timeout(450)
def test_average_trap_runs_on_averaging(tmp_path: Path) -> None:
    """`--scenario average_trap --strategy average`: the baseline, run to its end."""
    r, s = run_line("--scenario average_trap --strategy average", tmp_path)
    assert s["scenario"] == "average_trap", s
    assert "MISSION" in r.stdout, r.stdout  # the summary a user reads
    assert (tmp_path / "trajectory.png").read_bytes()[:4] == b"\x89PNG"


@pytest.mark.timeout(450)
def test_generated_clutter_prints_a_json_summary(tmp_path: Path) -> None:
    """`--scenario gen:clutter:3 --json`: a generated scenario, the summary as JSON."""
    r, s = run_line("--scenario gen:clutter:3 --json", tmp_path)
    printed = json.loads(r.stdout)
    assert printed["scenario"] == "gen:clutter:3", printed
    assert printed["reason"] == s["reason"], (printed, s)
