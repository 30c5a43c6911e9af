"""Integration-test harness: a Zenoh hub in the test process, damn children on loopback.

The hub is a router session listening on a free ``127.0.0.1`` port with
multicast scouting off; every child connects to it. Children are spawned
(fork+exec by subprocess, no Python runs in between), started in their own
session, and killed by pid and reaped at the end.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from damn.bus import Bus
from damn.messages import ArbiterReport, Message
from damn.settings import ZenohSettings
from damn.topics import Topics
from damn.transport import Transport, open_zenoh

ROOT = Path(__file__).resolve().parent.parent


DRIVING = """\
[[process]]
name = "sim"
entry = "damn.sim.node:SimNode"
params = { scenario = "default", speedup = 1.0 }
[[process]]
name = "bridge"
entry = "bridges.vehicle:VehicleBridge"
params = { driver = "sim", max_curvature = 0.5, max_speed = 1.5, deadline_s = 0.5 }
[[process]]
name = "arbiter"
entry = "damn.arbiters:ArbiterNode"
params = { kind = "drive", rate_hz = 10, turn = { max_curvature = 0.5 }, speed = { max_speed = 1.5 } }
[[process]]
name = "ahead"
entry = "behaviors.scripted:Bump"
params = { desired = 0.0, max_curvature = 0.5, rate_hz = 10 }
[[process]]
name = "cruise"
entry = "behaviors.speed:Cruise"
params = { speed = 1.0, max_speed = 1.5 }
"""
"""A small driving deployment's processes (simulator, vehicle bridge, drive arbiter, a
turn and a speed behavior), for a test's deployment file."""


@dataclass
class Child:
    name: str
    proc: subprocess.Popen[bytes]
    log: Path

    def output(self) -> str:
        return self.log.read_text(errors="replace")


@dataclass
class Cluster:
    """A hub session plus the child processes of one test."""

    port: int
    tmp: Path
    ns: str = "test"
    transport: Transport | None = None
    bus: Bus | None = None
    children: list[Child] = field(default_factory=list)

    @property
    def topics(self) -> Topics:
        return Topics(self.ns)

    def child_settings(self) -> ZenohSettings:
        return ZenohSettings.loopback(self.port)

    def env(self, **extra: str) -> dict[str, str]:
        env = dict(os.environ)
        env.update(
            DAMN_ZENOH=self.child_settings().to_env(),
            DAMN_NS=self.ns,
            PYTHONUNBUFFERED="1",
            DAMN_LOG="INFO",
        )
        env.update(extra)
        return env

    def spawn(self, name: str, args: list[str], **env: str) -> Child:
        log = self.tmp / f"{name}.log"
        fh = log.open("wb")
        proc = subprocess.Popen(
            [sys.executable, *args],
            env=self.env(**env),
            cwd=ROOT,
            stdin=subprocess.DEVNULL,
            stdout=fh,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        fh.close()
        child = Child(name, proc, log)
        self.children.append(child)
        return child

    def node(self, entry: str, name: str, **params: Any) -> Child:
        """Start ``damn run ENTRY --name NAME --params JSON`` as a child."""
        return self.spawn(
            name, ["-m", "damn", "run", entry, "--name", name, "--params", json.dumps(params)]
        )

    def kill(self, child: Child, sig: int = signal.SIGKILL) -> None:
        if child.proc.poll() is None:
            os.kill(child.proc.pid, sig)

    def reap(self, child: Child, timeout: float = 15.0) -> int:
        return child.proc.wait(timeout=timeout)

    def close(self) -> None:
        for c in self.children:
            if c.proc.poll() is None:
                os.kill(c.proc.pid, signal.SIGKILL)
        for c in self.children:
            with contextlib.suppress(subprocess.TimeoutExpired):
                c.proc.wait(timeout=10)
        if self.transport is not None:
            self.transport.close()


@contextlib.asynccontextmanager
async def open_cluster(port: int, tmp: Path, ns: str = "test") -> AsyncIterator[Cluster]:
    cluster = Cluster(port=port, tmp=tmp, ns=ns)
    cluster.transport = open_zenoh(ZenohSettings.loopback(port, hub=True))
    cluster.bus = Bus(cluster.transport)
    try:
        yield cluster
    finally:
        cluster.close()


class Collector:
    """Collects decoded messages from one subscription in a background task."""

    def __init__(self, bus: Bus, keyexpr: str, type_: Any) -> None:
        self.sub = bus.subscribe(keyexpr, type_, capacity=100_000)
        self.items: list[tuple[str, Any]] = []
        self._task = asyncio.get_running_loop().create_task(self._run())

    async def _run(self) -> None:
        while True:
            self.items.append(await self.sub.recv())

    @property
    def messages(self) -> list[Any]:
        return [m for _, m in self.items]

    def last(self) -> Any:
        return self.items[-1][1] if self.items else None

    async def wait(self, cond: Callable[[Any], bool], timeout: float = 20.0, what: str = "") -> Any:
        """Wait for a message (arriving from now on, or already the last one) satisfying ``cond``."""
        loop = asyncio.get_running_loop()
        end = loop.time() + timeout
        start = max(0, len(self.items) - 1)
        while True:
            for _, m in self.items[start:]:
                if cond(m):
                    return m
            start = max(start, len(self.items) - 1)
            if loop.time() > end:
                last = self.last()
                raise AssertionError(f"timed out waiting for {what or cond}; last: {last!r}")
            await asyncio.sleep(0.01)

    def close(self) -> None:
        self._task.cancel()
        self.sub.close()


def statuses(report: ArbiterReport) -> dict[str, str]:
    """Behavior name -> validity status, from one report."""
    return {b.name: b.status for b in report.behaviors}


async def publish_every(bus: Bus, key: str, make: Callable[[], Message], hz: float) -> None:
    """Publish ``make()`` on ``key`` at ``hz`` until cancelled."""
    pub = bus.publisher(key, type(make()))
    while True:
        pub.publish(make())
        await asyncio.sleep(1.0 / hz)


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that nothing is bound to right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def rover_log(path: Path) -> list[dict[str, Any]]:
    """The MAVLink rover emulator's JSON-lines log (a torn last line is skipped)."""
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        with contextlib.suppress(json.JSONDecodeError):
            out.append(json.loads(line))
    return out


def processes_with(marker: str) -> list[int]:
    """Pids of live processes whose environment carries ``marker`` (e.g. a test's own
    ``DAMN_RUN_DIR``): what a test started, directly or through a supervisor."""
    pids = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            env = Path(f"/proc/{entry}/environ").read_bytes()
            state = Path(f"/proc/{entry}/stat").read_text().split(")")[-1].split()[0]
        except OSError:
            continue
        if marker.encode() in env and state != "Z":
            pids.append(int(entry))
    return pids


@dataclass
class Up:
    """A `damn up` of one deployment, and a bus on its hub."""

    proc: subprocess.Popen[bytes]
    env: dict[str, str]
    log_path: Path
    transport: Transport
    bus: Bus
    ns: str

    def damn(self, *args: str, timeout: float = 90) -> subprocess.CompletedProcess[str]:
        """Run the `damn` command against this deployment (its namespace, run dir)."""
        return subprocess.run(
            [sys.executable, "-m", "damn", "--ns", self.ns, *args],
            capture_output=True,
            text=True,
            env=self.env,
            cwd=ROOT,
            timeout=timeout,
        )

    def ps(self) -> dict[str, dict[str, Any]]:
        r = self.damn("ps", "--json")
        assert r.returncode == 0, r.stderr
        return {row["name"]: row for row in json.loads(r.stdout)}


@contextlib.asynccontextmanager
async def damn_up(path: Path, tmp: Path, ns: str, *args: str) -> AsyncIterator[Up]:
    """`damn up PATH` in its own session (run dir and logs in ``tmp``), until it wrote its
    run file; a bus on its hub. Ended (its process group) on exit if still running."""
    env = dict(os.environ, DAMN_RUN_DIR=str(tmp / "run"), PYTHONUNBUFFERED="1")
    env.pop("DAMN_ZENOH", None)
    log_path = tmp / "up.log"
    log = log_path.open("wb")
    proc = subprocess.Popen(  # noqa: ASYNC220  Popen returns once the child is started; the test drives its sync handle (poll, wait, kill)
        [sys.executable, "-m", "damn", "up", str(path), "--logs", str(tmp / "logs"), *args],
        env=env,
        cwd=ROOT,
        stdout=log,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    run_file = tmp / "run" / f"{ns}.json"
    for _ in range(400):
        if run_file.exists():
            break
        await asyncio.sleep(0.05)
    assert run_file.exists(), log_path.read_text()
    run = json.loads(run_file.read_text())
    saved = run.get("settings") or {}
    if saved.get("auth") or saved.get("tls"):  # [security]: as the host's CLI (cli@<host>)
        transport = open_zenoh(ZenohSettings.model_validate(saved))
    else:
        transport = open_zenoh(ZenohSettings(multicast_scouting=False, connect=[run["hub"]]))
    try:
        yield Up(proc, env, log_path, transport, Bus(transport), ns)
    finally:
        transport.close()
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGTERM)
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
        log.close()
