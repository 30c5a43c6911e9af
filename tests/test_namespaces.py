"""The global --ns (and DAMN_NS) replaces a deployment file's namespace: two copies of
one mission run side by side on one machine, each with its own outputs and logs."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parent.parent
DEMO = str(ROOT / "deployments" / "demo.toml")


def damn(*args: str) -> list[str]:
    """The argument list of ``damn ARGS`` run by this interpreter."""
    return [sys.executable, "-m", "damn", *args]


def test_check_takes_the_namespace_from_ns_and_damn_ns() -> None:
    r = subprocess.run(damn("--ns", "foo", "check", DEMO), capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "namespace 'foo' (from --ns/DAMN_NS" in r.stdout, r.stdout
    env = {**os.environ, "DAMN_NS": "bar"}
    r = subprocess.run(damn("check", DEMO), capture_output=True, text=True, env=env)
    assert "namespace 'bar'" in r.stdout, r.stdout
    r = subprocess.run(damn("check", DEMO), capture_output=True, text=True)
    assert "namespace 'demo'" in r.stdout, r.stdout  # the file's, when none is given
    r = subprocess.run(damn("--ns", "a/b", "check", DEMO), capture_output=True, text=True)
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr, r.stderr


@pytest.mark.timeout(400)
def test_two_demos_with_different_namespaces_run_side_by_side(tmp_path: Path) -> None:
    """Both reach the goal at once, each writing to out/NS (summary, pictures, logs)."""
    env = {**os.environ, "DAMN_RUN_DIR": str(tmp_path / "run")}
    runs = {
        ns: subprocess.Popen(
            damn(
                "--ns",
                ns,
                "demo",
                "--deployment",
                DEMO,
                "--scenario",
                "average_trap",
                "--speedup",
                "6",
                "--group",
                "all",
                "--json",
            ),
            cwd=tmp_path,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for ns in ("alice", "bob")
    }
    for ns, p in runs.items():
        out, err = p.communicate(timeout=360)
        assert p.returncode == 0, f"{ns}: {err[-3000:]}"
        s = json.loads(out)
        assert s["reached_goal"] is True, (ns, s)
        assert s["turn_cycles"] > 0, (ns, s)  # its own arbiter's reports, on damn/NS/...
        assert s["summary_json"] == f"out/{ns}/summary.json", s  # relative to its cwd
        assert json.loads((tmp_path / s["summary_json"]).read_text())["scenario"] == "average_trap"
        logs = sorted((tmp_path / "out" / ns / "logs").glob("*"))
        assert logs, f"{ns}: no logs in out/{ns}/logs"
    assert not (tmp_path / "out" / "demo").exists()  # neither wrote to the file's default
