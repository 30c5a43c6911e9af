"""`damn view` against the running demo, through a client that speaks the Foxglove WebSocket
protocol and decodes what Foxglove would show (JSON by its JSON Schema, the scene by the
protobuf descriptors the server advertises)."""

from __future__ import annotations

import asyncio
import base64
import contextlib
import json
import math
import os
import signal
import struct
import subprocess
import sys
import time
from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import websockets
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from typer.testing import CliRunner

from damn.camera import HeadModel
from damn.cli import app
from damn.messages import (
    ANY_CODEC,
    MESSAGE_TYPES,
    ArbiterReport,
    HeadState,
    RangeScan,
    VehicleState,
    WireError,
    to_builtins,
    unpack_f32,
)
from damn.operator.scene import arc, footprint_world, scan_world, to_world, vote_color, vote_curves
from damn.operator.view import layout_json
from damn.record import json_schema

from .conftest import free_port
from .harness import ROOT, Up, damn_up

pytestmark = [pytest.mark.integration, pytest.mark.timeout(300)]  # a whole demo starts

NS = "demo"
SMALL = Path(__file__).parent / "operator_small.toml"  # the demo, fewer behaviors: quicker up
SUBPROTOCOL = "foxglove.sdk.v1"  # foxglove-sdk's name for the foxglove.websocket.v1 protocol
# the camera of deployments/demo.toml and tests/operator_small.toml (the regard arbiter's)
CAMERA = HeadModel(
    height=1.5, hfov=math.radians(45.0), vfov=math.radians(35.0), range_min=0.5, range_max=15.0
)


@dataclass
class Bus:
    """What the test itself saw on the bus, decoded, by key."""

    keys: set[str] = field(default_factory=set)
    counts: dict[str, int] = field(default_factory=dict)  # samples per key
    states: list[VehicleState] = field(default_factory=list)
    heads: list[HeadState] = field(default_factory=list)
    scans: list[RangeScan] = field(default_factory=list)
    turn: list[ArbiterReport] = field(default_factory=list)


async def watch(up: Up, seen: Bus) -> None:
    sub = up.transport.subscribe(f"damn/{NS}/**", capacity=1 << 18)
    try:
        while True:
            key, data = await sub.inbox.recv()
            seen.keys.add(key)
            seen.counts[key] = seen.counts.get(key, 0) + 1
            try:
                msg = ANY_CODEC.decode(data)
            except WireError:
                continue
            if isinstance(msg, VehicleState) and key.endswith("/state/vehicle"):
                seen.states.append(msg)
            elif isinstance(msg, HeadState):
                seen.heads.append(msg)
            elif isinstance(msg, RangeScan):
                seen.scans.append(msg)
            elif isinstance(msg, ArbiterReport) and msg.arbiter == "turn":
                seen.turn.append(msg)
    finally:
        sub.close()


@contextlib.asynccontextmanager
async def damn_view(up: Up, tmp: Path, port: int) -> AsyncIterator[subprocess.Popen[bytes]]:
    log = tmp / "view.log"
    with log.open("wb") as fh:
        proc = subprocess.Popen(  # noqa: ASYNC220  Popen returns once the child is started; the test drives its sync handle (poll, wait, kill)
            [
                sys.executable,
                "-m",
                "damn",
                "--ns",
                NS,
                "view",
                "--port",
                str(port),
                "--deployment",
                str(SMALL),
            ],
            env=up.env,
            cwd=ROOT,
            stdout=fh,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
    try:
        loop = asyncio.get_running_loop()
        end = loop.time() + 60
        while f"ws://127.0.0.1:{port}" not in log.read_text():
            assert proc.poll() is None, log.read_text()
            assert loop.time() < end, log.read_text()
            await asyncio.sleep(0.05)
        yield proc
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def protobuf_class(channel: dict[str, Any]) -> Any:
    """The message class of a protobuf channel, from its advertised FileDescriptorSet."""
    assert channel["schemaEncoding"] == "protobuf"
    assert channel["encoding"] == "protobuf"
    fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(channel["schema"]))
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:
        pool.AddSerializedFile(f.SerializeToString())
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(channel["schemaName"]))


class Client:
    """The Foxglove side of the protocol: serverInfo, advertise, subscribe, messageData."""

    def __init__(self, ws: Any) -> None:
        self.ws = ws
        self.info: dict[str, Any] | None = None
        self.channels: dict[str, dict[str, Any]] = {}  # topic -> channel
        self.subs: dict[int, str] = {}  # subscription id -> topic
        self.data: dict[str, list[tuple[int, bytes]]] = {}  # topic -> [(log time, payload)]

    async def pump(self, until: Any, timeout: float, what: str) -> None:
        loop = asyncio.get_running_loop()
        end = loop.time() + timeout
        while not until():
            left = end - loop.time()
            assert left > 0, f"timed out waiting for {what}"
            with contextlib.suppress(TimeoutError):
                frame = await asyncio.wait_for(self.ws.recv(), left)
                self.take(frame)

    def take(self, frame: str | bytes) -> None:
        if isinstance(frame, str):
            msg = json.loads(frame)
            if msg["op"] == "serverInfo":
                self.info = msg
            elif msg["op"] == "advertise":
                for ch in msg["channels"]:
                    self.channels[ch["topic"]] = ch
            return
        opcode, sub_id, log_ns = struct.unpack_from("<BIQ", frame)
        assert opcode == 0x01  # messageData
        self.data.setdefault(self.subs[sub_id], []).append((log_ns, frame[13:]))

    async def subscribe(self, topics: list[str]) -> None:
        subs = []
        for topic in topics:
            sid = len(self.subs) + 1
            self.subs[sid] = topic
            subs.append({"id": sid, "channelId": self.channels[topic]["id"]})
        await self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))


def _xy(p: Any) -> tuple[float, float]:
    return (p.x, p.y)


async def test_damn_view_serves_the_live_demo_to_foxglove(tmp_path: Path) -> None:
    seen = Bus()
    async with damn_up(SMALL, tmp_path, NS, "--quiet") as up:
        watcher = asyncio.create_task(watch(up, seen))
        port = free_port()
        try:
            # `damn view` comes up while the deployment does
            async with damn_view(up, tmp_path, port):
                loop = asyncio.get_running_loop()
                end = loop.time() + 120
                while len(seen.turn) < 5 or not seen.heads:  # the arbiter cycles, the head moves
                    assert loop.time() < end, (len(seen.turn), len(seen.heads))
                    await asyncio.sleep(0.05)
                async with websockets.connect(
                    f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL], max_size=None
                ) as ws:
                    assert ws.subprotocol == SUBPROTOCOL
                    t_open = time.time_ns()
                    before = dict(seen.counts)
                    client = Client(ws)
                    wanted = ["view/demo/scene", "view/demo/votes/turn", f"damn/{NS}/state/vehicle"]
                    await client.pump(
                        lambda: (
                            client.info is not None and all(t in client.channels for t in wanted)
                        ),
                        30,
                        "serverInfo and the advertised channels",
                    )
                    await client.subscribe(wanted)
                    await client.pump(
                        lambda: all(len(client.data.get(t, [])) >= 3 for t in wanted),
                        30,
                        "3 messages on each subscribed channel",
                    )
                    # every key that kept carrying samples meanwhile is a channel
                    live = {k for k, n in seen.counts.items() if n - before.get(k, 0) >= 2}
                    await client.pump(
                        lambda: live <= set(client.channels), 15, "every live key as a channel"
                    )
                    t_close = time.time_ns()
        finally:
            watcher.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await watcher
    assert len(live) >= 20, live  # the demo's keys: votes, commands, reports, states, ...
    check_channels(client, seen.keys)
    check_json(client, seen)
    check_votes(client, seen)
    check_scene(client, seen)
    for topic in wanted:  # messageData carries the wall-clock time the view received it
        assert all(t_open - 10**9 <= t <= t_close for t, _ in client.data[topic])
    check_layout(client)


def check_channels(client: Client, keys: set[str]) -> None:
    """Each damn channel is a key the bus carried, with its type's JSON schema."""
    assert client.info is not None
    assert client.info["name"] == f"damn view {NS}"
    damn_topics = {t for t in client.channels if t.startswith(f"damn/{NS}/")}
    assert damn_topics <= keys
    for key in damn_topics:
        ch = client.channels[key]
        assert ch["encoding"] == "json"
        assert ch["schemaEncoding"] == "jsonschema"
        type_name = ch["schemaName"].removeprefix("damn.")
        expected = {**json_schema(MESSAGE_TYPES[type_name]), "title": f"damn.{type_name}"}
        assert json.loads(ch["schema"]) == expected, key
    scene = client.channels["view/demo/scene"]
    assert scene["schemaName"] == "foxglove.SceneUpdate"
    assert client.channels["view/demo/tf"]["schemaName"] == "foxglove.FrameTransform"


def check_json(client: Client, seen: Bus) -> None:
    """A damn channel's message is the bus message as damn.messages.to_builtins renders it."""
    by_stamp = {s.stamp_ns: s for s in seen.states}
    for _, payload in client.data[f"damn/{NS}/state/vehicle"]:
        obj = json.loads(payload)
        assert obj == json.loads(json.dumps(to_builtins(by_stamp[obj["stamp_ns"]])))


def check_votes(client: Client, seen: Bus) -> None:
    by_seq = {r.seq: r for r in seen.turn}
    curves = [json.loads(payload) for _, payload in client.data["view/demo/votes/turn"]]
    # Reports are sent with congestion control DROP: under load the test's own watcher
    # can miss one the view got. Every curve whose report the watcher saw must match.
    matched = [obj for obj in curves if obj["seq"] in by_seq]
    assert len(matched) >= max(1, len(curves) // 2), (len(matched), len(curves))
    for obj in matched:
        assert obj == json.loads(json.dumps(vote_curves(by_seq[obj["seq"]])))
        assert len(obj["options"]) == 51
        assert len(obj["smoothed"]) in (0, 51)  # 0: no command


def check_scene(client: Client, seen: Bus) -> None:
    cls = protobuf_class(client.channels["view/demo/scene"])
    poses = {_xy(s.pose): s.pose for s in seen.states}
    scans = [scan_world(s) for s in seen.scans]
    by_seq = {r.seq: r for r in seen.turn}
    kinds: set[str] = set()
    arcs_checked = 0
    for _, payload in client.data["view/demo/scene"][-5:]:
        update = cls.FromString(payload)
        ents = {e.id: e for e in update.entities}
        kinds |= set(ents)
        vehicle = ents["vehicle"].cubes[0].pose.position
        pose = poses[(vehicle.x, vehicle.y)]  # a pose the bridge published, exactly
        if "arcs" in ents:
            lines = ents["arcs"].lines
            assert len(lines) == 51
            meta = {kv.key: kv.value for kv in ents["arcs"].metadata}
            assert meta["arbiter"] == "turn"
            # Reports go out with congestion control DROP: the test's own watcher can miss
            # one the view got. The arcs of every report the watcher saw must match it.
            rep = by_seq.get(int(meta["seq"]))
            if rep is not None:
                start = (lines[0].points[0].x, lines[0].points[0].y)
                assert rep.pose is not None
                assert _xy(rep.pose) == start
                assert arcs_of(rep, lines), "the arcs of the report the arbiter sent"
                assert meta["command"] == ("" if rep.command is None else repr(rep.command))
                arcs_checked += 1
        if "obstacles" in ents:
            cubes = [(c.pose.position.x, c.pose.position.y) for c in ents["obstacles"].cubes]
            assert any(
                len(w) == len(cubes) and np.allclose(w, cubes, atol=1e-9) for w in reversed(scans)
            )
        if "camera" in ents:
            loop_pts = [(p.x, p.y) for p in ents["camera"].lines[0].points]
            assert any(
                np.allclose(footprint_world(CAMERA, h, pose), loop_pts, atol=1e-9)
                for h in reversed(seen.heads)
            ), "the footprint of a head state the bridge published, at the vehicle's pose"
    assert {"vehicle", "trajectory", "obstacles", "arcs", "camera"} <= kinds
    assert arcs_checked >= 1


def arcs_of(rep: ArbiterReport, lines: Any) -> bool:
    """Whether ``lines`` are ``rep``'s candidate arcs: from its pose, 4 m long, colored by
    its fused vote, the chosen one thick (and yellow)."""
    assert rep.space is not None
    assert rep.pose is not None
    fused = unpack_f32(rep.smoothed)
    if [i for i, ln in enumerate(lines) if ln.thickness > 0.05] != [rep.chosen_bin]:
        return False
    for i, ln in enumerate(lines):
        k = rep.space.lo + i * (rep.space.hi - rep.space.lo) / (rep.space.n - 1)
        end = to_world(arc(k, 4.0), rep.pose)[-1]
        if not np.allclose((ln.points[-1].x, ln.points[-1].y), end, atol=1e-9):
            return False
        want = (1.0, 1.0, 0.2, 1.0) if i == rep.chosen_bin else vote_color(float(fused[i]), 0.85)
        if not np.allclose((ln.color.r, ln.color.g, ln.color.b, ln.color.a), want, atol=1e-12):
            return False
    return True


def check_layout(client: Client) -> None:
    """The shipped layout is the generated one, and every topic it names is served."""
    shipped = (ROOT / "docs" / "foxglove-layout.json").read_text()
    assert shipped == layout_json(ns=NS)
    paths: list[str] = []

    def walk(node: Any, key: str = "") -> None:
        if isinstance(node, dict):
            for k, v in node.items():
                if k == "topics" and isinstance(v, dict):
                    paths.extend(v)
                walk(v, k)
        elif isinstance(node, list):
            for v in node:
                walk(v, key)
        elif isinstance(node, str) and key in ("value", "topicPath"):
            paths.append(node)

    walk(json.loads(shipped))
    topics = {p.split(".", 1)[0] for p in paths}
    assert topics, topics - set(client.channels)
    assert topics <= set(client.channels), topics - set(client.channels)


def test_write_layout_makes_the_shipped_file(tmp_path: Path) -> None:
    out = tmp_path / "layout.json"
    args = ["--ns", NS, "view", "--write-layout", str(out), "--deployment", "deployments/demo.toml"]
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 0, r.stderr
    assert out.read_text() == (ROOT / "docs" / "foxglove-layout.json").read_text()


@pytest.mark.parametrize(
    ("args", "named"),
    [
        (["--port", "70000"], "--port"),
        (["--scene-hz", "0"], "--scene-hz"),
        (["--arc-length", "-1"], "--arc-length"),
        (["--deployment", "nosuch.toml"], "nosuch.toml"),
    ],
)
def test_bad_arguments_are_one_line_naming_them(args: list[str], named: str) -> None:
    r = CliRunner().invoke(app, ["view", *args])  # refused before any session opens
    assert r.exit_code == 2, (r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert named in lines[0], r.stderr
