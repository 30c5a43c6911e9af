"""[security] across network namespaces this test creates: a secured deployment runs in
one ("base", the hub on its own address); a process in another namespace, not in the
deployment, reaches the hub's address and tries to join (without credentials, and as the
bridge with a password from a wrong secret) to publish a moving ``hw/vehicle/cmd`` and an
e-stop release. The router refuses it, and the actuator never sees its command."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from .test_multimachine import ROOT, Net, net  # noqa: F401  (the namespace fixture)
from .test_security_mission import SECRET, deployment

pytestmark = pytest.mark.netns

ROGUE = r"""
import asyncio, sys, time
from damn.deploy.security import password
from damn.messages import DriveCommand, EStop, encode
from damn.settings import AuthSettings, ZenohSettings
from damn.transport import open_zenoh

async def main() -> None:
    hub = sys.argv[1]
    for auth in (None, AuthSettings(user="bridge", password=password(b"not the secret" * 3, "bridge"))):
        st = ZenohSettings(mode="client", multicast_scouting=False, connect=[hub], auth=auth)
        try:
            t = open_zenoh(st)
        except ConnectionError:
            print("refused", flush=True)
            continue
        print("joined", flush=True)
        cmd = t.publisher("damn/sec/hw/vehicle/cmd")
        est = t.publisher("damn/sec/estop")
        for i in range(100):
            cmd.put(encode(DriveCommand(source="rogue", seq=i, stamp_ns=time.time_ns(),
                                        curvature=0.5, speed=1.49)))
            est.put(encode(EStop(engaged=False, source="rogue", stamp_ns=time.time_ns())))
            await asyncio.sleep(0.05)
        t.close()

asyncio.run(main())
"""


def test_a_process_outside_the_deployment_is_refused(
    net: Net,  # noqa: F811
    tmp_path: Path,
) -> None:
    file = deployment(tmp_path, 7447)
    text = file.read_text().replace('address = "127.0.0.1"', f'address = "{net.base_ip}"')
    file.write_text(text)
    env = dict(os.environ, PYTHONUNBUFFERED="1", DAMN_RUN_DIR=str(tmp_path / "run"))
    env.pop("DAMN_ZENOH", None)
    env["PYTHONPATH"] = str(ROOT)
    log = (tmp_path / "up.log").open("wb")
    up = subprocess.Popen(
        ["ip", "netns", "exec", net.base, sys.executable, "-m", "damn", "up", str(file),
         "--logs", str(tmp_path / "logs"), "--quiet"],
        env=env, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
    )  # fmt: skip
    log.close()
    watch = None
    try:
        # Inside base, as its CLI (the run file's credentials): the actuator's commands.
        end = time.monotonic() + 90
        while not (tmp_path / "run" / "sec.json").exists() and time.monotonic() < end:
            time.sleep(0.5)  # written once every process started: then echo finds the router
        while time.monotonic() < end:
            r = subprocess.run(
                ["ip", "netns", "exec", net.base, sys.executable, "-m", "damn", "--ns", "sec",
                 "echo", "damn/sec/hw/vehicle/cmd", "--count", "1"],
                capture_output=True, text=True, env=env, cwd=ROOT, timeout=60,
            )  # fmt: skip
            if r.returncode == 0 and '"speed": 1.0' in r.stdout:
                break
            time.sleep(1)
        else:
            raise AssertionError((tmp_path / "up.log").read_text()[-3000:])
        watch = subprocess.Popen(
            ["ip", "netns", "exec", net.base, sys.executable, "-m", "damn", "--ns", "sec",
             "echo", "damn/sec/hw/vehicle/cmd", "--count", "150"],
            env=env, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
            start_new_session=True,
        )  # fmt: skip
        time.sleep(1.0)
        rogue = subprocess.run(
            ["ip", "netns", "exec", net.rover, sys.executable, "-c", ROGUE,
             f"tcp/{net.base_ip}:7447"],
            capture_output=True, text=True, env={**env, "DAMN_RUN_DIR": str(tmp_path / "x")},
            cwd=ROOT, timeout=120,
        )  # fmt: skip
        assert rogue.stdout.split() == ["refused", "refused"], (rogue.stdout, rogue.stderr)
        out, err = watch.communicate(timeout=60)
        lines = out.splitlines()
        assert len(lines) == 150, err
        assert "rogue" not in out
        assert all('"source": "rogue"' not in ln for ln in lines)
        assert any('"speed": 1.0' in ln for ln in lines[-20:]), lines[-3:]  # still driving
        assert SECRET not in (tmp_path / "up.log").read_bytes()
    finally:
        for p in (watch, up):
            if p is not None and p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
                try:
                    p.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    os.killpg(p.pid, signal.SIGKILL)
                    p.wait()
