"""`damn view` with the viewers' own client library, and what a viewer must be able to count
on: every channel it subscribes to delivers, whichever subprotocol name it offers, and the
view ends quietly.

The client is the official TypeScript `@foxglove/ws-protocol` (`FoxgloveClient` over the
`ws` package) run with node: `tests/foxglove_client/client.js`, its packages locked by
`package-lock.json` and installed here with `npm ci` when missing.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import shutil
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
import websockets

from damn.deploy import validate
from damn.messages import MESSAGE_TYPES
from damn.node import make_node
from damn.operator.view_gate import Gate
from damn.settings import ZenohSettings

from .conftest import child_env, free_port
from .harness import ROOT, Up, damn_up
from .test_view import NS, SMALL, damn_view

pytestmark = [pytest.mark.integration, pytest.mark.timeout(300)]

CLIENT = Path(__file__).parent / "foxglove_client"
CYCLES = 20  # connections in a row, from the view's start on
HOLD_S = 3.0  # each connection's length (the client's --hold)
# A sample this far inside a connection must reach the client: from its advertisement
# (the subscription's way to the server), and before its end (the view's own delay on a
# loaded machine: it takes in every sample of the namespace).
LEAD_S, TAIL_S = 0.5, 1.0


@pytest.fixture(scope="module")
def client_js() -> Path:
    """The node client, its locked packages installed (`npm ci`) when they are missing."""
    npm = shutil.which("npm")
    assert shutil.which("node"), "node is needed (Debian: nodejs)"
    assert npm, "npm is needed (Debian: npm)"
    if not (CLIENT / "node_modules" / "@foxglove" / "ws-protocol" / "package.json").exists():
        subprocess.run([npm, "ci", "--no-audit", "--no-fund"], cwd=CLIENT, check=True, timeout=600)
    return CLIENT / "client.js"


async def run_client(
    js: Path, port: int, protocols: str, *, cycles: int = 1, hold: float = HOLD_S
) -> list[dict[str, Any]]:
    """The client's events (one JSON object a line), once it has done its cycles."""
    proc = await asyncio.create_subprocess_exec(
        "node",
        str(js),
        "--url",
        f"ws://127.0.0.1:{port}",
        "--protocols",
        protocols,
        "--cycles",
        str(cycles),
        "--hold",
        str(hold),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    out, err = await asyncio.wait_for(proc.communicate(), 60 + cycles * (hold + 5))
    assert proc.returncode == 0, err.decode()
    return [json.loads(line) for line in out.decode().splitlines()]


async def sample_times(up: Up, times: dict[str, list[float]]) -> None:
    """The wall-clock time (ms, as the client's) of every sample of the namespace, by key."""
    sub = up.transport.subscribe(f"damn/{NS}/**", capacity=1 << 18)
    try:
        while True:
            key, _ = await sub.inbox.recv()
            times.setdefault(key, []).append(time.time() * 1000.0)
    finally:
        sub.close()


def declared_keys(path: Path) -> set[str]:
    """The keys the deployment's processes declare they publish (their wiring)."""
    dep = validate(path)
    keys = set()
    for spec in dep.process:
        if spec.enabled:
            node = make_node(spec.entry, spec.name, {"ns": dep.namespace, **spec.params}, ROOT)
            keys |= {p.key for p in node.wiring().publishes if p.type in MESSAGE_TYPES.values()}
    return keys


def silent_channels(events: list[dict[str, Any]], times: dict[str, list[float]]) -> list[str]:
    """Per cycle, each damn channel the client subscribed to (on its advertisement) whose key
    carried two samples or more well inside the connection, of which the client got none."""
    silent = []
    for n in {e["cycle"] for e in events}:
        cyc = [e for e in events if e["cycle"] == n]
        (end,) = [e for e in cyc if e["ev"] in ("close", "failed")]
        for adv in (e for e in cyc if e["ev"] == "advertise" and e["topic"] in times):
            lo, hi = adv["t"] + LEAD_S * 1000, end["t"] - TAIL_S * 1000
            carried = sum(1 for t in times[adv["topic"]] if lo <= t <= hi)
            if carried >= 2 and not end["counts"].get(adv["topic"]):
                silent.append(f"cycle {n}: {adv['topic']} ({carried} samples on the bus)")
    return silent


async def test_every_channel_delivers_to_foxglove_clients_from_the_start(
    tmp_path: Path, client_js: Path
) -> None:
    times: dict[str, list[float]] = {}
    declared = declared_keys(SMALL)
    assert len(declared) >= 10, declared
    async with damn_up(SMALL, tmp_path, NS, "--quiet") as up:
        watcher = asyncio.create_task(sample_times(up, times))
        port = free_port()
        try:
            # `damn view` comes up while the deployment does; the client connects at once
            async with damn_view(up, tmp_path, port):
                events = await run_client(
                    client_js, port, "foxglove.websocket.v1", cycles=CYCLES, hold=HOLD_S
                )
                (tmp_path / "client.jsonl").write_text(
                    "".join(f"{json.dumps(e)}\n" for e in events)
                )
                names = {}
                for offer, chosen in [
                    ("foxglove.sdk.v1", "foxglove.sdk.v1"),
                    ("foxglove.websocket.v1,foxglove.sdk.v1", "foxglove.sdk.v1"),
                ]:
                    names[offer] = await run_client(client_js, port, offer, hold=1.5)
                    opened = [e for e in names[offer] if e["ev"] == "open"]
                    assert [e["protocol"] for e in opened] == [chosen], names[offer]
                bogus = await run_client(client_js, port, "foxglove.other.v9", hold=0.5)
        finally:
            watcher.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await watcher
    opened = [e for e in events if e["ev"] == "open"]
    assert [e["protocol"] for e in opened] == ["foxglove.websocket.v1"] * CYCLES
    # the declared wiring is advertised in the first batch, before any sample is needed
    for n in range(CYCLES):
        first = {e["topic"] for e in events if e["cycle"] == n and e["ev"] == "advertise"}
        first_batch = {
            e["topic"]
            for e in events
            if e["cycle"] == n and e["ev"] == "advertise" and e["batch"] == 0
        }
        assert declared <= first_batch, (n, declared - first_batch)
        assert first_batch <= first
    assert not silent_channels(events, times)
    errors = [e for e in events if e["ev"] == "status" and e["level"] >= 2]
    assert not errors, errors  # no "Unknown channel ID" ever reaches the client
    # keys no process declares are advertised at their first sample and deliver too (a
    # refusal that follows such a late advertisement: the gate test below)
    delivered = {t for e in events if e["ev"] == "close" for t, c in e["counts"].items() if c}
    undeclared = {f"damn/{NS}/sim/status", f"damn/{NS}/sensor/scan", f"view/{NS}/votes/turn"}
    assert undeclared <= delivered - declared, delivered
    view_own = {t for t in delivered if t.startswith(f"view/{NS}/")}
    assert {f"view/{NS}/scene", f"view/{NS}/tf", f"view/{NS}/votes/turn"} <= view_own
    for offer, evs in names.items():
        (close,) = [e for e in evs if e["ev"] == "close"]
        assert close["counts"].get(f"damn/{NS}/state/vehicle"), (offer, close)
        assert not silent_channels(evs, times), offer
    assert [e["ev"] for e in bogus] == ["refused", "failed"], bogus
    assert "400" in bogus[0]["message"]


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_damn_view_ends_quietly_on_a_signal(tmp_path: Path, sig: signal.Signals) -> None:
    env = child_env(ZenohSettings.loopback(free_port()), NS)  # loopback only, no hub needed
    log = tmp_path / "view.log"
    with log.open("wb") as fh:
        proc = subprocess.Popen(
            [sys.executable, "-m", "damn", "--ns", NS, "view", "--port", "0"],
            env=env,
            cwd=ROOT,
            stdout=fh,
            stderr=subprocess.STDOUT,
        )
    try:
        end = time.monotonic() + 60
        while "ws://127.0.0.1:" not in log.read_text():
            assert proc.poll() is None, log.read_text()
            assert time.monotonic() < end, log.read_text()
            time.sleep(0.05)
        os.kill(proc.pid, sig)
        assert proc.wait(timeout=20) == 0, log.read_text()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    lines = log.read_text().splitlines()
    assert len(lines) == 1, lines
    assert lines[0].startswith("damn view: ws://"), lines


class FakeSdk:
    """A stand-in for foxglove-sdk's server that refuses the first subscription to its one
    channel as the SDK does when it comes right after the advertisement."""

    def __init__(self) -> None:
        self.offered: list[str] = []
        self.subscribes: list[dict[str, Any]] = []

    async def serve(self, ws: Any) -> None:
        self.offered.append(ws.request.headers.get("Sec-WebSocket-Protocol", ""))
        await ws.send(json.dumps({"op": "serverInfo", "name": "fake", "capabilities": []}))
        channel = {"id": 7, "topic": "t", "encoding": "json", "schemaName": "s", "schema": "{}"}
        await ws.send(json.dumps({"op": "advertise", "channels": [channel]}))
        async for frame in ws:
            msg = json.loads(frame)
            for s in msg.get("subscriptions", []):
                self.subscribes.append(s)
                refused = s["channelId"] != 7 or len(self.subscribes) == 1
                if refused:
                    text = f"Unknown channel ID: {s['channelId']}"
                    await ws.send(json.dumps({"op": "status", "level": 2, "message": text}))
                else:
                    await ws.send(struct.pack("<BIQ", 1, s["id"], 42) + b"{}")


async def test_the_gate_subscribes_again_when_the_sdk_refused_an_advertised_channel() -> None:
    fake = FakeSdk()
    async with websockets.serve(fake.serve, "127.0.0.1", 0, subprotocols=["foxglove.sdk.v1"]) as up:
        gate = Gate(up.sockets[0].getsockname()[1], port=0)
        await gate.start()
        try:
            async with websockets.connect(
                f"ws://127.0.0.1:{gate.port}", subprotocols=["foxglove.websocket.v1"]
            ) as ws:
                assert ws.subprotocol == "foxglove.websocket.v1"
                got: list[Any] = []
                while len(got) < 2 or got[-1]["op"] != "advertise":
                    got.append(json.loads(await ws.recv()))
                sub = {"op": "subscribe", "subscriptions": [{"id": 1, "channelId": 7}]}
                await ws.send(json.dumps(sub))
                data = await asyncio.wait_for(ws.recv(), 10)
                assert data == struct.pack("<BIQ", 1, 1, 42) + b"{}"  # after one refusal
                bad = {"op": "subscribe", "subscriptions": [{"id": 2, "channelId": 99}]}
                await ws.send(json.dumps(bad))
                status = json.loads(await asyncio.wait_for(ws.recv(), 10))
                assert status["message"] == "Unknown channel ID: 99"  # never advertised
        finally:
            gate.close()
    assert fake.offered == ["foxglove.sdk.v1"]
    assert fake.subscribes == [
        {"id": 1, "channelId": 7},
        {"id": 1, "channelId": 7},
        {"id": 2, "channelId": 99},
    ]
    assert gate.stats.resubscribed == 1
    assert gate.stats.connections == {"foxglove.websocket.v1": 1}
