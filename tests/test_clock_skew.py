"""A host whose clock is 0.5 s ahead: `damn doctor` says so, and its votes are refused.

The field network of ``tests/test_field.py`` (namespaces this test creates), with a small
deployment on the wall clock (no simulated time): the turn arbiter on ``vehicle`` (the
hub), one behavior on ``perception`` and one on ``vehicle``. The perception host's
``damn up`` runs under libfaketime (``FAKETIME=+0.5``, the Debian package ``faketime``)
so every process there, its router included, reads a realtime clock 0.5 s ahead: a host
whose NTP is off. ``damn doctor FILE`` typed on the vehicle host must fail naming the
perception host, its offset and the consequence; the arbiter must count the vehicle
host's behavior and refuse the perception host's votes as ``future``.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from . import test_field
from .harness import processes_with
from .test_field import Net

net = test_field.net  # the field network's fixture, in this module too

pytestmark = pytest.mark.netns

ROOT = Path(__file__).resolve().parent.parent
NS = "skew"
SKEW_S = 0.5
FAKETIME_LIBS = (
    "/usr/lib/x86_64-linux-gnu/faketime/libfaketimeMT.so.1",
    "/usr/lib/aarch64-linux-gnu/faketime/libfaketimeMT.so.1",
)

DEPLOYMENT = """
name = "skew"
namespace = "{ns}"

[hosts.vehicle]
address = "{vehicle}"
[hosts.perception]
address = "{perception}"
router_port = 7452
[hosts.operator]
address = "{operator}"

[hub]
host = "vehicle"
port = 7451

[zenoh]
multicast_scouting = false

[[process]]
name = "turn"
host = "vehicle"
entry = "damn.arbiters:ArbiterNode"
params = {{ kind = "turn", rate_hz = 10 }}

[[process]]
name = "near"
host = "vehicle"
entry = "behaviors.scripted:Bump"
params = {{ desired = 0.0, rate_hz = 10 }}

[[process]]
name = "far"
host = "perception"
entry = "behaviors.scripted:Bump"
params = {{ desired = 0.05, rate_hz = 10 }}
"""


def faketime_lib() -> str:
    for lib in FAKETIME_LIBS:
        if Path(lib).exists():
            return lib
    pytest.fail("libfaketime is not installed (Debian: apt-get install faketime)")


@pytest.fixture
def skewed(net: Net, tmp_path: Path) -> Iterator[tuple[Net, Path, dict[str, str]]]:
    (tmp_path / "deployments").mkdir()
    file = tmp_path / "deployments" / "skew.toml"
    file.write_text(DEPLOYMENT.format(ns=NS, **net.ip))
    marker = f"damn-skew-{net.tag}"
    base = dict(os.environ, PYTHONUNBUFFERED="1", PYTHONPATH=str(ROOT), DAMN_SKEW_TEST=marker)
    base.pop("DAMN_ZENOH", None)
    base.pop("DAMN_NS", None)
    envs = {
        h: dict(base, DAMN_RUN_DIR=str(tmp_path / f"run-{h}")) for h in ("vehicle", "perception")
    }
    envs["perception"].update(
        LD_PRELOAD=faketime_lib(), FAKETIME=f"+{SKEW_S}", FAKETIME_DONT_FAKE_MONOTONIC="1"
    )
    ups: list[subprocess.Popen[bytes]] = []
    try:
        for host in ("vehicle", "perception"):
            with (tmp_path / f"up-{host}.log").open("wb") as log:
                cmd = [sys.executable, "-m", "damn", "up", str(file), "--host", host]
                cmd += ["--logs", str(tmp_path / f"logs-{host}"), "--status-every", "0"]
                ups.append(
                    subprocess.Popen(
                        ["ip", "netns", "exec", net.ns[host], *cmd],
                        env=envs[host],
                        cwd=ROOT,
                        stdin=subprocess.DEVNULL,
                        stdout=log,
                        stderr=subprocess.STDOUT,
                        start_new_session=True,
                    )
                )
        yield net, file, envs["vehicle"]
    finally:
        for p in ups:
            if p.poll() is None:
                os.kill(p.pid, signal.SIGTERM)
        for p in ups:
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(timeout=10)
        for pid in processes_with(f"DAMN_SKEW_TEST={marker}\0"):
            os.kill(pid, signal.SIGKILL)
        for host in ("vehicle", "perception"):
            log = tmp_path / f"up-{host}.log"
            if log.exists():
                print(f"--- up-{host}.log\n{log.read_text(errors='replace')[-3000:]}")


def on_vehicle(
    nw: Net, env: dict[str, str], *args: str, timeout: float = 120
) -> subprocess.CompletedProcess[str]:
    """A damn command typed on the vehicle host (it finds the local deployment)."""
    return subprocess.run(
        ["ip", "netns", "exec", nw.ns["vehicle"], sys.executable, "-m", "damn", *args],
        capture_output=True, text=True, env=env, cwd=ROOT, timeout=timeout,
    )  # fmt: skip


@pytest.mark.timeout(240)
def test_a_host_half_a_second_ahead_is_found_by_doctor_and_its_votes_refused(
    skewed: tuple[Net, Path, dict[str, str]],
) -> None:
    nw, file, env = skewed
    # The arbiter hears both behaviors: the near one counts, the far one is in the future.
    statuses: dict[str, str] = {}
    end = time.monotonic() + 90
    while time.monotonic() < end:
        try:  # one report, or try again: the deployment may still be coming up
            r = on_vehicle(nw, env, "echo", f"damn/{NS}/report/turn", "--count", "1", timeout=20)
        except subprocess.TimeoutExpired:
            continue
        if r.returncode == 0:
            rep = json.loads(r.stdout.strip().splitlines()[-1])
            statuses = {b["name"]: b["status"] for b in rep["behaviors"]}
            if statuses.get("near") == "valid" and "far" in statuses:
                break
        time.sleep(0.5)
    assert statuses.get("near") == "valid", statuses
    assert statuses.get("far") == "future", statuses
    assert rep["status"] == "ok", rep
    # `damn doctor` on the vehicle host measures the perception host's clock.
    r = on_vehicle(nw, env, "doctor", str(file))
    print(r.stdout)  # the doctor's findings, for the record
    assert r.returncode == 1, (r.stdout, r.stderr)
    lines = {
        ln.split("host ", 1)[1].split(":", 1)[0]: ln
        for ln in r.stdout.splitlines()
        if " host " in ln
    }
    assert lines["vehicle"].lstrip().startswith("ok"), r.stdout
    far = lines["perception"]
    assert far.lstrip().startswith("fail"), r.stdout
    m = re.search(r"clock offset ([+-][0-9.]+) s", far)
    assert m is not None, far
    assert abs(float(m.group(1)) - SKEW_S) < 0.1, far
    assert "refused as future" in far, far
