"""The docs are executable: `tools/doccheck.py` runs every shell command of README.md and
docs/*.md in a scratch copy of the project and checks what its annotation says.

One test per Markdown file (integration: real processes, Zenoh on loopback), and one per
CI stage for the commands that need root network namespaces or the peer venvs. Each
prints the runner's summary (counts, skip reasons, wall time) even when it passes.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from tools.doccheck import default_files

ROOT = Path(__file__).resolve().parent.parent
FILES = [str(f) for f in default_files(ROOT)]
BUDGET_S = 900  # a hang protection, not an assertion on speed


def doccheck(capsys: pytest.CaptureFixture[str], *args: str) -> subprocess.CompletedProcess[str]:
    r = subprocess.run(
        [sys.executable, "tools/doccheck.py", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=BUDGET_S,
    )
    summary = r.stdout[r.stdout.rfind("\ndoccheck:") :].strip()
    with capsys.disabled():
        print(f"\n[{' '.join(args)}] {summary}")
    return r


@pytest.mark.integration
@pytest.mark.timeout(BUDGET_S + 60)
@pytest.mark.parametrize("path", FILES)
def test_every_command_of(path: str, capsys: pytest.CaptureFixture[str]) -> None:
    r = doccheck(capsys, path)
    assert r.returncode == 0, r.stdout[-8000:] + r.stderr[-2000:]


@pytest.mark.parametrize(
    "stage",
    [
        pytest.param("netns", marks=pytest.mark.netns),
        pytest.param("peers", marks=pytest.mark.peers),
    ],
)
@pytest.mark.timeout(BUDGET_S + 60)
def test_stage_commands(stage: str, capsys: pytest.CaptureFixture[str]) -> None:
    r = doccheck(capsys, "--stage", stage)
    assert r.returncode == 0, r.stdout[-8000:] + r.stderr[-2000:]
    if "\ndoccheck: 0 run," in r.stdout:
        pytest.skip(f"no stage={stage} command in the docs")
