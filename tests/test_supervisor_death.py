"""The rover stays safe when its supervisor dies, and e-stops say who confirmed them.

A small driving deployment (simulator, vehicle bridge, drive arbiter, a turn and a
speed behavior) runs under `damn up`, every process connected to a Zenoh router in
the test process (so the bus outlives the supervisor and the test sees what the
actuator gets). The supervisor is SIGKILLed while the vehicle drives: the bridge must
command a stop at once and nothing may move the vehicle afterwards; every child must
exit (no orphans); `damn estop` must then report that no bridge confirmed it; the
same with every node in one group process (`damn up --group`). The
host's router (a process of its own) is SIGKILLed too: the supervisor restarts it and
every other process reconnects without exiting.
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys
from pathlib import Path
from typing import IO

import pytest

from damn.messages import ArbiterReport, DriveCommand

from .conftest import wait_for
from .harness import DRIVING, Collector, open_cluster, processes_with, statuses

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parent.parent


def deployment(tmp: Path, port: int) -> Path:
    text = f"""
name = "dead"
namespace = "dead"
sim_time = true
[hosts.localhost]
address = "127.0.0.1"
[zenoh]
multicast_scouting = false
connect = ["tcp/127.0.0.1:{port}"]
{DRIVING}"""
    d = tmp / "deployments"
    d.mkdir(exist_ok=True)
    path = d / "dead.toml"
    path.write_text(text)
    return path


def damn(env: dict[str, str], port: int, *args: str) -> subprocess.CompletedProcess[str]:
    conn = ["--connect", f"tcp/127.0.0.1:{port}", "--no-multicast", "--ns", "dead"]
    return subprocess.run(
        [sys.executable, "-m", "damn", *conn, *args],
        capture_output=True,
        text=True,
        env=env,
        cwd=ROOT,
        timeout=60,
    )


def env_for(tmp: Path) -> dict[str, str]:
    env = dict(os.environ, DAMN_RUN_DIR=str(tmp / "run"), PYTHONUNBUFFERED="1")
    env.pop("DAMN_ZENOH", None)
    return env


def damn_up(
    env: dict[str, str], tmp: Path, port: int, log: IO[bytes], *args: str
) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [
            *(sys.executable, "-m", "damn", "up", str(deployment(tmp, port))),
            *("--logs", str(tmp / "logs"), "--quiet", *args),
        ],
        env=env,
        cwd=ROOT,
        stdout=log,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )


def end(up: subprocess.Popen[bytes], run_dir: str) -> None:
    """End what the test started: the supervisor's group, then any of its processes."""
    if up.poll() is None:
        os.killpg(up.pid, signal.SIGKILL)
        up.wait()
    for pid in processes_with(run_dir):  # only if the test failed: never leave them
        os.kill(pid, signal.SIGKILL)


def routers(run_dir: str) -> list[int]:
    """Pids of the deployment's router processes (the host's Zenoh router)."""
    return [
        p
        for p in processes_with(run_dir)
        if b"damn.deploy.router:Router" in Path(f"/proc/{p}/cmdline").read_bytes()
    ]


@pytest.mark.parametrize("grouped", [False, True], ids=["processes", "one-group"])
async def test_a_killed_supervisor_stops_the_vehicle_and_leaves_no_process(
    port: int, tmp_path: Path, grouped: bool
) -> None:
    run_dir = str(tmp_path / "run")
    env = env_for(tmp_path)
    async with open_cluster(port, tmp_path, ns="dead") as c:
        assert c.bus is not None
        hw = Collector(c.bus, "damn/dead/hw/vehicle/cmd", DriveCommand)
        log = (tmp_path / "up.log").open("wb")
        up = damn_up(env, tmp_path, port, log, *(["--group", "all"] if grouped else []))
        try:
            await hw.wait(lambda m: m.speed > 0.5, timeout=60, what="the rover drives")
            # While it runs: the e-stop is confirmed by the bridge, and so is its release.
            r = await asyncio.to_thread(damn, env, port, "estop")
            assert r.returncode == 0, r.stderr
            assert "1 of 1 bridges confirmed" in r.stdout, r.stderr
            r = await asyncio.to_thread(damn, env, port, "estop", "--release")
            assert r.returncode == 0, r.stderr
            assert "1 of 1" in r.stdout, r.stderr
            await hw.wait(lambda m: m.speed > 0.5, timeout=30, what="driving again")
            # A second `damn up` of the same namespace is refused, naming who runs it.
            r = await asyncio.to_thread(
                subprocess.run,
                [sys.executable, "-m", "damn", "up", str(tmp_path / "deployments" / "dead.toml")],
                capture_output=True,
                text=True,
                env=env,
                cwd=ROOT,
                timeout=60,
            )
            assert r.returncode == 2, r.stderr
            assert "already running" in r.stderr, r.stderr
            assert f"supervisor pid {up.pid}" in r.stderr

            children = [p for p in processes_with(run_dir) if p != up.pid]
            assert len(children) >= (1 if grouped else 5), children
            mark = len(hw.messages)
            os.kill(up.pid, signal.SIGKILL)  # the supervisor only, not its children
            up.wait(timeout=10)
            await hw.wait(lambda m: m.speed == 0.0, timeout=10, what="a stop")
            first_stop = next(i for i, m in enumerate(hw.messages) if i >= mark and m.speed == 0.0)
            for _ in range(100):  # every child ends by itself
                if not processes_with(run_dir):
                    break
                await asyncio.sleep(0.1)
            assert processes_with(run_dir) == [], [
                Path(f"/proc/{p}/cmdline").read_bytes()  # noqa: ASYNC240  /proc is in memory: a read of a few bytes
                for p in processes_with(run_dir)
            ]
            after = hw.messages[first_stop:]
            assert all(m.speed == 0.0 for m in after), after  # nothing moved it afterwards
            # With no bridge left, an e-stop cannot be confirmed, and `damn estop` says so.
            r = await asyncio.to_thread(damn, env, port, "estop")
            assert r.returncode == 1, (r.stdout, r.stderr)
            assert "no bridge confirmed" in r.stderr, (r.stdout, r.stderr)
        finally:
            hw.close()
            end(up, run_dir)
            log.close()


async def test_a_killed_router_is_restarted_and_every_process_comes_back(
    port: int, tmp_path: Path
) -> None:
    """SIGKILL of the host's router (the bus of every process on the host) while the
    rover drives: the supervisor starts it again, every process reconnects by itself
    (none of them exits), the arbiter counts both behaviors again and the rover drives
    on; no process reports a wrong sample."""
    run_dir = str(tmp_path / "run")
    env = env_for(tmp_path)
    async with open_cluster(port, tmp_path, ns="dead") as c:
        assert c.bus is not None
        hw = Collector(c.bus, "damn/dead/hw/vehicle/cmd", DriveCommand)
        reports = Collector(c.bus, "damn/dead/report/turn", ArbiterReport)
        log = (tmp_path / "up.log").open("wb")
        up = damn_up(env, tmp_path, port, log)
        try:
            await hw.wait(lambda m: m.speed > 0.5, timeout=60, what="the rover drives")
            (router,) = routers(run_dir)
            others = set(processes_with(run_dir)) - {router, up.pid}
            assert len(others) >= 5, others
            os.kill(router, signal.SIGKILL)
            await wait_for(lambda: routers(run_dir) not in ([], [router]), 30, "a new router")
            assert len(routers(run_dir)) == 1  # one router: the new one
            mark = len(hw.messages)
            await wait_for(
                lambda: any(m.speed > 0.5 for m in hw.messages[mark:]),
                60,
                "driving again after the router's restart",
            )
            assert others <= set(processes_with(run_dir))  # nobody else exited or restarted
            after = len(reports.messages)
            rep = await reports.wait(
                lambda r: len(reports.messages) > after and statuses(r) == {"ahead": "valid"},
                30,
                "the turn behavior counted again",
            )
            assert rep.status == "ok"
            r = await asyncio.to_thread(damn, env, port, "ps", "--json")
            assert r.returncode == 0, r.stderr
            rows = {row["name"]: row for row in json.loads(r.stdout)}
            assert rows["router"]["restarts"] == 1
            assert rows["router"]["state"] == "running"
            assert all(row["restarts"] == 0 for n, row in rows.items() if n != "router"), rows
            assert all(row["health"] in ("ok", "-") for row in rows.values()), rows
        finally:
            hw.close()
            reports.close()
            end(up, run_dir)
            log.close()
