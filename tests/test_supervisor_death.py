"""The rover stays safe when its supervisor dies, and e-stops say who confirmed them.

A small driving deployment (simulator, vehicle bridge, drive arbiter, a turn and a
speed behavior) runs under `damn up`, every process connected to a Zenoh router in
the test process (so the bus outlives the supervisor and the test sees what the
actuator gets). The supervisor is SIGKILLed while the vehicle drives: the bridge must
command a stop at once and nothing may move the vehicle afterwards; every child must
exit (no orphans); `damn estop` must then report that no bridge confirmed it.
"""

from __future__ import annotations

import asyncio
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from damn.messages import DriveCommand

from .harness import Collector, open_cluster, processes_with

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
[[process]]
name = "sim"
entry = "damn.sim.node:SimNode"
params = {{ scenario = "default", speedup = 1.0 }}
[[process]]
name = "bridge"
entry = "bridges.vehicle:VehicleBridge"
params = {{ driver = "sim", max_curvature = 0.5, max_speed = 1.5, deadline_s = 0.5 }}
[[process]]
name = "arbiter"
entry = "damn.arbiters:ArbiterNode"
params = {{ kind = "drive", rate_hz = 10, turn = {{ max_curvature = 0.5 }}, speed = {{ max_speed = 1.5 }} }}
[[process]]
name = "ahead"
entry = "behaviors.scripted:Bump"
params = {{ desired = 0.0, max_curvature = 0.5, rate_hz = 10 }}
[[process]]
name = "cruise"
entry = "behaviors.speed:Cruise"
params = {{ speed = 1.0, max_speed = 1.5 }}
"""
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


async def test_a_killed_supervisor_stops_the_vehicle_and_leaves_no_process(
    port: int, tmp_path: Path
) -> None:
    run_dir = str(tmp_path / "run")
    env = dict(os.environ, DAMN_RUN_DIR=run_dir, PYTHONUNBUFFERED="1")
    env.pop("DAMN_ZENOH", None)
    async with open_cluster(port, tmp_path, ns="dead") as c:
        assert c.bus is not None
        hw = Collector(c.bus, "damn/dead/hw/vehicle/cmd", DriveCommand)
        log = (tmp_path / "up.log").open("wb")
        up = subprocess.Popen(
            [
                *(sys.executable, "-m", "damn", "up", str(deployment(tmp_path, port))),
                *("--logs", str(tmp_path / "logs"), "--quiet"),
            ],
            env=env,
            cwd=ROOT,
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        try:
            await hw.wait(lambda m: m.speed > 0.5, timeout=60, what="the rover drives")
            # While it runs: the e-stop is confirmed by the bridge, and so is its release.
            r = await asyncio.to_thread(damn, env, port, "estop")
            assert r.returncode == 0 and "1 of 1 bridges confirmed" in r.stdout, r.stderr
            r = await asyncio.to_thread(damn, env, port, "estop", "--release")
            assert r.returncode == 0 and "1 of 1" in r.stdout, r.stderr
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
            assert r.returncode == 2 and "already running" in r.stderr, r.stderr
            assert f"supervisor pid {up.pid}" in r.stderr

            children = [p for p in processes_with(run_dir) if p != up.pid]
            assert len(children) >= 5, children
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
                Path(f"/proc/{p}/cmdline").read_bytes() for p in processes_with(run_dir)
            ]
            after = hw.messages[first_stop:]
            assert all(m.speed == 0.0 for m in after), after  # nothing moved it afterwards
            # With no bridge left, an e-stop cannot be confirmed, and `damn estop` says so.
            r = await asyncio.to_thread(damn, env, port, "estop")
            assert r.returncode == 1 and "no bridge confirmed" in r.stderr, (r.stdout, r.stderr)
        finally:
            hw.close()
            if up.poll() is None:
                os.killpg(up.pid, signal.SIGKILL)
                up.wait()
            for pid in processes_with(run_dir):  # only if the test failed: never leave them
                os.kill(pid, signal.SIGKILL)
            log.close()
