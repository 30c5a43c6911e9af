"""The test categories of tests/conftest.py, checked on a small suite run by pytest itself:
no marker means unit, two are refused, and a unit test that starts a process, opens a Zenoh
session or sends on an IP socket fails, saying so."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

pytestmark = pytest.mark.integration  # runs pytest as a child process

SUITE = """
import socket
import subprocess
import sys

import pytest


def test_pure():
    assert sum([1, 2]) == 3


def test_spawns():
    subprocess.run([sys.executable, "-c", "pass"], check=True)


def test_sends():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.sendto(b"x", ("127.0.0.1", 9))


def test_opens_zenoh():
    from damn.settings import ZenohSettings
    from damn.transport.zenoh_session import make_config, zenoh

    settings = ZenohSettings(mode="router", multicast_scouting=False, listen=["tcp/127.0.0.1:0"])
    zenoh.open(make_config(settings)).close()


def test_unix_socket_is_fine():
    a, b = socket.socketpair()
    a.sendall(b"x")
    assert b.recv(1) == b"x"
    a.close()
    b.close()


@pytest.mark.integration
def test_marked_spawns():
    subprocess.run([sys.executable, "-c", "pass"], check=True)
"""

INI = """[pytest]
asyncio_default_fixture_loop_scope = function
markers =
    unit: u
    integration: i
    netns: n
    peers: p
"""


def run(tmp_path: Path, *args: str) -> subprocess.CompletedProcess[str]:
    (tmp_path / "pytest.ini").write_text(INI)
    plugins = ["-p", "tests.conftest", "-p", "no:cacheprovider"]
    ini = ["-c", str(tmp_path / "pytest.ini"), "--rootdir", str(tmp_path)]
    return subprocess.run(
        [sys.executable, "-m", "pytest", *plugins, *ini, "-q", *args],
        cwd=tmp_path,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_unmarked_is_unit_and_the_guard_names_what_it_did(tmp_path: Path) -> None:
    (tmp_path / "test_suite.py").write_text(SUITE)
    r = run(tmp_path, "-rf", "test_suite.py")
    assert r.returncode == 1, r.stdout + r.stderr
    assert "3 failed, 3 passed" in r.stdout, r.stdout
    failed = {
        line.split("::")[1].split(" ")[0] for line in r.stdout.splitlines() if "FAILED" in line
    }
    assert failed == {"test_spawns", "test_sends", "test_opens_zenoh"}, r.stdout
    lines = SUITE.splitlines()
    spawn = lines.index('    subprocess.run([sys.executable, "-c", "pass"], check=True)') + 1
    send = lines.index('        s.sendto(b"x", ("127.0.0.1", 9))') + 1
    assert f"is a unit test, but it started a process (test_suite.py:{spawn})" in r.stdout
    assert f"is a unit test, but it sent on an IP socket (test_suite.py:{send})" in r.stdout
    opened = lines.index("    zenoh.open(make_config(settings)).close()") + 1
    assert f"is a unit test, but it opened a Zenoh session (test_suite.py:{opened})" in r.stdout
    r = run(tmp_path, "-m", "unit", "--co", "test_suite.py")
    assert "5/6 tests collected (1 deselected)" in r.stdout, r.stdout
    r = run(tmp_path, "-m", "integration", "--co", "test_suite.py")
    assert "test_suite.py::test_marked_spawns" in r.stdout, r.stdout
    assert "1/6 tests" in r.stdout, r.stdout


def test_two_categories_are_refused(tmp_path: Path) -> None:
    (tmp_path / "test_two.py").write_text(
        "import pytest\n\npytestmark = pytest.mark.integration\n\n\n"
        "@pytest.mark.netns\ndef test_both():\n    pass\n"
    )
    r = run(tmp_path, "test_two.py")
    assert r.returncode == 4, r.stdout + r.stderr  # a usage error: nothing runs
    assert "a test takes exactly one of the markers unit, integration, netns, peers" in r.stderr
    assert "test_two.py::test_both: integration, netns" in r.stderr
