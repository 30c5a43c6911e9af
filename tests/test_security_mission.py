"""[security] with real processes: a small driving deployment under `damn up` with a
shared secret. A Zenoh session without credentials (or with a wrong password) is
refused by the router; a session authenticated as one behavior cannot put on another
behavior's votes, on the arbiter's command or on the actuator's key (a watcher
authenticated as the host's CLI sees nothing of it, while it sees that behavior's own
key); the rover still drives, and `damn ps` and `damn estop` work from the CLI."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from damn.bus import Bus
from damn.deploy.security import password
from damn.messages import DriveCommand, encode
from damn.settings import AuthSettings, ZenohSettings
from damn.transport import open_zenoh

from .harness import DRIVING, Collector, processes_with

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parent.parent
SECRET = b"a shared secret of the deployment, 32+ bytes"


def deployment(tmp: Path, port: int, ns: str = "sec", security: str = "") -> Path:
    """A small driving deployment under ``tmp/deployments`` with the shared secret (and
    ``security``: more lines of its ``[security]`` table)."""
    text = f"""
name = "{ns}"
namespace = "{ns}"
sim_time = true
[security]
secret_file = "secret.key"
{security}
[hub]
host = "localhost"
port = {port}
[hosts.localhost]
address = "127.0.0.1"
[zenoh]
multicast_scouting = false
{DRIVING}"""
    d = tmp / "deployments"
    d.mkdir(parents=True, exist_ok=True)
    (d / "secret.key").write_bytes(SECRET + b"\n")
    path = d / f"{ns}.toml"
    path.write_text(text)
    return path


def session(port: int, user: str | None, pw: str | None = None) -> ZenohSettings:
    auth = None if user is None else AuthSettings(user=user, password=pw or password(SECRET, user))
    return ZenohSettings(
        mode="client", multicast_scouting=False, connect=[f"tcp/127.0.0.1:{port}"], auth=auth
    )


def damn(env: dict[str, str], *args: str) -> subprocess.CompletedProcess[str]:
    """A local CLI command: it finds the router and its credentials in the run file."""
    return subprocess.run(
        [sys.executable, "-m", "damn", "--ns", "sec", *args],
        capture_output=True, text=True, env=env, cwd=ROOT, timeout=60,
    )  # fmt: skip


def rogue_drive(speed: float) -> bytes:
    return encode(
        DriveCommand(source="rogue", seq=1, stamp_ns=time.time_ns(), curvature=0.3, speed=speed)
    )


async def test_only_the_named_processes_may_publish(port: int, tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    env = dict(os.environ, DAMN_RUN_DIR=str(run_dir), PYTHONUNBUFFERED="1")
    env.pop("DAMN_ZENOH", None)
    log = (tmp_path / "up.log").open("wb")
    up = subprocess.Popen(  # noqa: ASYNC220  started once, before the loop runs anything
        [sys.executable, "-m", "damn", "up", str(deployment(tmp_path, port)),
         "--logs", str(tmp_path / "logs"), "--quiet"],
        env=env, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
    )  # fmt: skip
    watcher = ahead = None
    try:
        # The watcher is a permitted user (the host's CLI).
        watcher = None
        for _ in range(100):
            try:
                watcher = open_zenoh(session(port, "cli@localhost"))
                break
            except ConnectionError:
                await asyncio.sleep(0.3)
        assert watcher is not None, (tmp_path / "up.log").read_text()
        bus = Bus(watcher)
        hw = Collector(bus, "damn/sec/hw/vehicle/cmd", DriveCommand)
        raw = {
            k: watcher.subscribe(f"damn/sec/{k}", capacity=100_000)
            for k in ("votes/**", "cmd/**", "hw/**", "estop", "event")
        }
        await hw.wait(lambda m: m.speed > 0.5, timeout=90, what="the rover drives")

        # (a) no credentials, a wrong password, an unknown user: refused by the router.
        for settings in (
            session(port, None),
            session(port, "ahead", "0" * 64),
            session(port, "intruder"),
        ):
            with pytest.raises(ConnectionError):
                open_zenoh(settings).close()

        # (b) authenticated as the behavior `ahead`: only its own vote key goes through.
        ahead = open_zenoh(session(port, "ahead"))
        await asyncio.sleep(0.5)
        for _ in range(20):
            for key in (
                "damn/sec/votes/speed/cruise",
                "damn/sec/votes/turn/cruise",
                "damn/sec/cmd/drive",
                "damn/sec/cmd/*",
                "damn/sec/hw/vehicle/cmd",
                "damn/sec/weights/turn",
                "damn/sec/estop",
            ):
                p = ahead.publisher(key)
                p.put(rogue_drive(1.37))
                p.close()
            mine = ahead.publisher("damn/sec/event")  # unprotected: allowed
            mine.put(b"rogue-event")
            mine.close()
            await asyncio.sleep(0.05)
        await asyncio.sleep(1.0)
        seen = {
            k: [s for s in sub.inbox.drain() if b"rogue" in bytes(s[1])] for k, sub in raw.items()
        }
        assert seen["event"], "the control put on an unprotected key never arrived"
        for k in ("votes/**", "cmd/**", "hw/**", "estop"):
            assert seen[k] == [], (k, seen[k][:3])
        assert not any(m.source == "rogue" for m in hw.messages)

        # (d) ... nor answer queries on keys others answer on (a node's status, the host's
        # control, estop/state, weights) nor declare a liveliness token in another node's
        # name (here: cruise's, as if it were an arbiter).
        answering = [
            ahead.queryable(f"damn/sec/{k}", lambda _k, _p: b"rogue-answer")
            for k in ("node/behavior/cruise", "node/arbiter/cruise", "node/*/*",
                      "agent/localhost/ctl", "estop/state", "weights/turn")
        ]  # fmt: skip
        tokens = [
            ahead.declare_token(f"damn/sec/alive/{k}") for k in ("arbiter/cruise", "*/cruise")
        ]
        mine = ahead.declare_token("damn/sec/alive/behavior/ahead")  # its own name: allowed
        await asyncio.sleep(1.0)
        for k in ("node/behavior/cruise", "node/**", "agent/localhost/ctl", "estop/state",
                  "weights/turn"):  # fmt: skip
            replies = await watcher.query(f"damn/sec/{k}", timeout=2.0)
            assert not [r for r in replies if b"rogue" in bytes(r[1])], (k, replies[:3])
        status = await watcher.query("damn/sec/node/*/cruise", timeout=2.0)
        assert [k for k, _ in status] == ["damn/sec/node/behavior/cruise"]  # cruise's own
        alive = await watcher.alive("damn/sec/alive/**", timeout=2.0)
        assert [k for k in alive if k.endswith("/cruise")] == ["damn/sec/alive/behavior/cruise"]
        assert "damn/sec/alive/behavior/ahead" in alive, alive
        for q in (*answering, *tokens, mine):
            q.close()

        # (c) the rover drives on, and the CLI of this host works (ps, estop, release).
        mark = len(hw.messages)
        await hw.wait(lambda m: m.speed > 0.5 and len(hw.messages) > mark, 30, "still driving")
        r = await asyncio.to_thread(damn, env, "ps", "--json")
        assert r.returncode == 0, r.stderr
        rows = {row["name"]: row for row in json.loads(r.stdout)}
        assert {"sim", "bridge", "arbiter", "ahead", "cruise", "router"} <= set(rows)
        assert all(row["state"] == "running" for row in rows.values()), rows
        r = await asyncio.to_thread(damn, env, "estop")
        assert r.returncode == 0, r.stderr
        assert "1 of 1 bridges confirmed" in r.stdout, r.stderr
        await hw.wait(lambda m: m.speed == 0.0, 10, "stopped by the e-stop")
        r = await asyncio.to_thread(damn, env, "estop", "--release")
        assert r.returncode == 0, r.stderr
        await hw.wait(lambda m: m.speed > 0.5, 30, "driving after the release")
        # Nothing secret is readable by others: the run file and the dictionary are 0600.
        for f in run_dir.iterdir():
            assert f.stat().st_mode & 0o077 == 0, f
        hw.close()
        for sub in raw.values():
            sub.close()
    finally:
        for t in (ahead, watcher):
            if t is not None:
                t.close()
        if up.poll() is None:
            os.killpg(up.pid, signal.SIGTERM)
            try:
                up.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(up.pid, signal.SIGKILL)
                up.wait()
        for pid in processes_with(str(run_dir)):
            os.kill(pid, signal.SIGKILL)
        log.close()
