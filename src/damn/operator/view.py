"""``damn view``: the live bus in Foxglove, over its WebSocket protocol (layer 6).

A :class:`LiveView` subscribes to ``damn/<ns>/**`` (through
:mod:`damn.transport`) and serves a Foxglove WebSocket server
(``foxglove-sdk``, subprotocol ``foxglove.websocket.v1``) with:

- **every damn key as a channel**: topic = the key, JSON encoding, the schema
  ``damn.<Type>`` of :func:`damn.record.json_schema` (the same channels a
  recording's JSON twins have, so one layout serves live and recorded data);
  a key that carried two message types gets ``<key>#<Type>`` for the second;
- ``view/<ns>/scene`` (``foxglove.SceneUpdate``, at most ``scene_hz``): the
  vehicle, its trajectory, the scan's returns, the candidate arcs of the turn
  arbiter colored by its fused vote (the chosen one thick), and the camera
  footprint from ``state/head``;
- ``view/<ns>/tf`` (``foxglove.FrameTransform``): the world frame to
  ``base_link``, so a 3D panel can follow the vehicle;
- ``view/<ns>/votes/<arbiter>`` (JSON): every arbiter cycle as plot-ready
  curves (:func:`damn.operator.scene.vote_curves`: options, each behavior's
  votes, the fused curves, weights, status, contributions).

Messages go out with the wall-clock time they were received (what a live view
sees), and a damn channel is encoded only while a client subscribes to it.
:func:`layout` builds the Foxglove layout (``docs/foxglove-layout.json`` is
``damn view --write-layout`` for the demo).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec

from damn.camera import HeadModel
from damn.clock import NS
from damn.extras import extra
from damn.messages import (
    ANY_CODEC,
    MESSAGE_TYPES,
    ArbiterReport,
    HeadState,
    Message,
    Pose2D,
    RangeScan,
    VehicleState,
    WireError,
    to_builtins,
    unpack_f32,
)
from damn.operator.scene import (
    Trajectory,
    arc,
    footprint_world,
    scan_world,
    to_world,
    vote_color,
    vote_curves,
)
from damn.record import json_schema
from damn.topics import Topics
from damn.transport.base import Transport

with extra("view", "damn view"):
    import foxglove
    import foxglove.layouts as fl
    from foxglove.channels import FrameTransformChannel, SceneUpdateChannel
    from foxglove.messages import (
        ArrowPrimitive,
        Color,
        CubePrimitive,
        FrameTransform,
        KeyValuePair,
        LinePrimitive,
        LinePrimitiveLineType,
        Point3,
        Pose,
        Quaternion,
        SceneEntity,
        SceneUpdate,
        TextPrimitive,
        Timestamp,
        TriangleListPrimitive,
        Vector3,
    )
    from foxglove.websocket import WebSocketServer

log = logging.getLogger("damn.view")

__all__ = ["VOTES_SCHEMA", "LiveView", "ViewStats", "layout", "scene_update", "topics"]

_JSON = msgspec.json.Encoder()

VOTES_SCHEMA: dict[str, Any] = {
    "title": "damn.VoteCurves",
    "type": "object",
    "description": "One arbiter cycle, plot-ready (damn.operator.scene.vote_curves)",
    "properties": {
        "arbiter": {"type": "string"},
        "seq": {"type": "integer"},
        "stamp_ns": {"type": "integer"},
        "status": {"type": "string"},
        "mode": {"type": "string"},
        "options": {"type": "array", "items": {"type": "number"}},
        "weighted": {"type": "array", "items": {"type": "number"}},
        "smoothed": {"type": "array", "items": {"type": "number"}},
        "command": {"type": ["number", "null"]},
        "chosen_bin": {"type": "integer"},
        "votes": {
            "type": "object",
            "additionalProperties": {"type": "array", "items": {"type": "number"}},
        },
        "weights": {"type": "object", "additionalProperties": {"type": "number"}},
        "status_of": {"type": "object", "additionalProperties": {"type": "string"}},
        "max_speed": {"type": "object", "additionalProperties": {"type": "number"}},
        "contribution": {"type": "object", "additionalProperties": {"type": "number"}},
    },
}
"""The JSON Schema of ``view/<ns>/votes/<arbiter>``."""


def topics(ns: str) -> dict[str, str]:
    """The view's own topics for namespace ``ns``: ``scene``, ``tf``, ``votes`` (a prefix)."""
    return {"scene": f"view/{ns}/scene", "tf": f"view/{ns}/tf", "votes": f"view/{ns}/votes"}


# --------------------------------------------------------------------------- the scene


@dataclass
class SceneState:
    """What the scene is drawn from: the newest of each input."""

    pose: Pose2D | None = None
    trajectory: Trajectory = field(default_factory=Trajectory)
    scan: RangeScan | None = None
    turn: ArbiterReport | None = None
    head: HeadState | None = None
    mode: str = ""


def _q(theta: float) -> Quaternion:
    return Quaternion(x=0.0, y=0.0, z=math.sin(theta / 2), w=math.cos(theta / 2))


def _pose(x: float, y: float, z: float = 0.0, theta: float = 0.0) -> Pose:
    return Pose(position=Vector3(x=x, y=y, z=z), orientation=_q(theta))


def _color(rgba: tuple[float, float, float, float]) -> Color:
    return Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3])


def _points(xy: Iterable[Any], z: float) -> list[Point3]:
    return [Point3(x=float(p[0]), y=float(p[1]), z=z) for p in xy]


def _stamp(ns: int) -> Timestamp:
    return Timestamp(sec=ns // NS, nsec=ns % NS)


def scene_update(
    st: SceneState, *, head_model: HeadModel | None, arc_length_m: float, now_ns: int
) -> SceneUpdate:
    """The scene as one ``foxglove.SceneUpdate`` (entities ``vehicle``, ``trajectory``,
    ``obstacles``, ``arcs``, ``camera``; each only once its input exists)."""
    ents: list[SceneEntity] = []
    frame = st.pose.frame if st.pose is not None else "odom"
    ts = _stamp(now_ns)
    if st.pose is not None:
        p = st.pose
        label = f"{st.mode or '-'}"
        if st.turn is not None and st.turn.command is not None:
            label += f"  k={st.turn.command:+.3f}"
        ents.append(
            SceneEntity(
                timestamp=ts,
                frame_id=frame,
                id="vehicle",
                cubes=[
                    CubePrimitive(
                        pose=_pose(p.x, p.y, 0.25, p.theta),
                        size=Vector3(x=1.0, y=0.7, z=0.5),
                        color=Color(r=0.15, g=0.45, b=0.9, a=0.9),
                    )
                ],
                arrows=[
                    ArrowPrimitive(
                        pose=_pose(p.x, p.y, 0.55, p.theta),
                        shaft_length=0.7,
                        shaft_diameter=0.06,
                        head_length=0.25,
                        head_diameter=0.18,
                        color=Color(r=1.0, g=1.0, b=1.0, a=1.0),
                    )
                ],
                texts=[
                    TextPrimitive(
                        pose=_pose(p.x, p.y, 1.2),
                        billboard=True,
                        font_size=14.0,
                        scale_invariant=True,
                        color=Color(r=1.0, g=1.0, b=1.0, a=1.0),
                        text=label,
                    )
                ],
            )
        )
    if len(st.trajectory.points) >= 2:
        ents.append(
            SceneEntity(
                timestamp=ts,
                frame_id=frame,
                id="trajectory",
                lines=[
                    LinePrimitive(
                        type=LinePrimitiveLineType.LineStrip,
                        thickness=0.06,
                        points=_points(st.trajectory.points, 0.02),
                        color=Color(r=0.3, g=0.8, b=1.0, a=1.0),
                    )
                ],
            )
        )
    if st.scan is not None:
        hits = scan_world(st.scan)
        ents.append(
            SceneEntity(
                timestamp=ts,
                frame_id=st.scan.pose.frame,
                id="obstacles",
                cubes=[
                    CubePrimitive(
                        pose=_pose(float(x), float(y), 0.15),
                        size=Vector3(x=0.12, y=0.12, z=0.3),
                        color=Color(r=0.95, g=0.35, b=0.2, a=0.9),
                    )
                    for x, y in hits
                ],
            )
        )
    rep = st.turn
    origin = rep.pose if rep is not None and rep.pose is not None else st.pose
    if rep is not None and rep.space is not None and origin is not None:
        sp = rep.space
        fused = unpack_f32(rep.smoothed) if rep.smoothed else None
        lines = []
        for i in range(sp.n):
            k = sp.lo + i * (sp.hi - sp.lo) / (sp.n - 1)
            v = float(fused[i]) if fused is not None and i < fused.size else math.nan
            chosen = i == rep.chosen_bin
            lines.append(
                LinePrimitive(
                    type=LinePrimitiveLineType.LineStrip,
                    thickness=0.09 if chosen else 0.025,
                    points=_points(
                        to_world(arc(k, arc_length_m), origin), 0.05 if chosen else 0.04
                    ),
                    color=Color(r=1.0, g=1.0, b=0.2, a=1.0)
                    if chosen
                    else _color(vote_color(v, 0.85)),
                )
            )
        ents.append(
            SceneEntity(
                timestamp=ts,
                frame_id=origin.frame,
                id="arcs",
                lines=lines,
                metadata=[  # which cycle drew them (shown by Foxglove on hover)
                    KeyValuePair(key="arbiter", value=rep.arbiter),
                    KeyValuePair(key="seq", value=str(rep.seq)),
                    KeyValuePair(
                        key="command", value="" if rep.command is None else repr(rep.command)
                    ),
                ],
            )
        )
    if st.head is not None and head_model is not None and st.pose is not None:
        fp = footprint_world(head_model, st.head, st.pose)
        cx, cy = float(fp[:, 0].mean()), float(fp[:, 1].mean())
        tri: list[Point3] = []
        for j in range(len(fp)):  # a fan around the centroid
            a, b = fp[j], fp[(j + 1) % len(fp)]
            tri += [Point3(x=cx, y=cy, z=0.01), *_points([a, b], 0.01)]
        ents.append(
            SceneEntity(
                timestamp=ts,
                frame_id=frame,
                id="camera",
                triangles=[
                    TriangleListPrimitive(points=tri, color=Color(r=1.0, g=0.6, b=0.1, a=0.25))
                ],
                lines=[
                    LinePrimitive(
                        type=LinePrimitiveLineType.LineLoop,
                        thickness=0.04,
                        points=_points(fp, 0.02),
                        color=Color(r=1.0, g=0.6, b=0.1, a=0.9),
                    )
                ],
            )
        )
    return SceneUpdate(entities=ents)


# --------------------------------------------------------------------------- the server


@dataclass
class ViewStats:
    """What a :class:`LiveView` did: samples taken in, undecodable ones, channels, logs."""

    samples: int = 0
    undecodable: int = 0
    channels: dict[str, str] = field(default_factory=dict)  # topic -> schema name
    logged: int = 0
    scenes: int = 0


class LiveView:
    """The live bus of namespace ``ns`` on a Foxglove WebSocket server (see the module doc).

    Create it inside a running event loop; :meth:`run` serves until cancelled.
    ``port`` 0 takes a free port (:attr:`port` tells which, once started).
    """

    def __init__(
        self,
        transport: Transport,
        ns: str,
        *,
        host: str = "127.0.0.1",
        port: int = 8765,
        vehicle: str = "vehicle",
        head: str = "head",
        head_model: HeadModel | None = None,
        turn: str | None = None,
        scene_hz: float = 10.0,
        arc_length_m: float = 4.0,
    ) -> None:
        if not scene_hz > 0:
            raise ValueError(f"scene_hz must be > 0, got {scene_hz}")
        if not arc_length_m > 0:
            raise ValueError(f"arc_length_m must be > 0, got {arc_length_m}")
        self.transport = transport
        self.topics = Topics(ns)
        self.ns = ns
        self.host = host
        self.requested_port = port
        self.vehicle_key = self.topics.state(vehicle)
        self.head_key = self.topics.state(head)
        self.head_model = head_model if head_model is not None else HeadModel()
        self.turn = turn
        self.scene_period = 1.0 / scene_hz
        self.arc_length_m = arc_length_m
        self.stats = ViewStats()
        self.scene = SceneState()
        self.server: WebSocketServer | None = None
        self._ctx = foxglove.Context()
        self._damn: dict[tuple[str, str], foxglove.Channel] = {}
        self._votes: dict[str, foxglove.Channel] = {}
        own = topics(ns)
        self._scene_ch = SceneUpdateChannel(own["scene"], context=self._ctx)
        self._tf_ch = FrameTransformChannel(own["tf"], context=self._ctx)
        self.stats.channels[own["scene"]] = "foxglove.SceneUpdate"
        self.stats.channels[own["tf"]] = "foxglove.FrameTransform"

    @property
    def port(self) -> int:
        return self.server.port if self.server is not None else self.requested_port

    def start(self) -> None:
        """Start the WebSocket server (idempotent)."""
        if self.server is None:
            self.server = foxglove.start_server(
                name=f"damn view {self.ns}",
                host=self.host,
                port=self.requested_port,
                context=self._ctx,
            )

    def stop(self) -> None:
        if self.server is not None:
            self.server.stop()
            self.server = None

    # -- channels -------------------------------------------------------------

    def _channel(self, key: str, type_name: str) -> foxglove.Channel:
        ch = self._damn.get((key, type_name))
        if ch is None:
            taken = {t for (k, _), c in self._damn.items() if k == key for t in [c.topic()]}
            topic = key if key not in taken else f"{key}#{type_name}"
            schema = {**json_schema(MESSAGE_TYPES[type_name]), "title": f"damn.{type_name}"}
            ch = foxglove.Channel(
                topic,
                schema=schema,
                message_encoding="json",
                context=self._ctx,
                metadata={"damn.key": key, "damn.type": type_name},
            )
            self._damn[(key, type_name)] = ch
            self.stats.channels[topic] = f"damn.{type_name}"
        return ch

    def _votes_channel(self, arbiter: str) -> foxglove.Channel:
        ch = self._votes.get(arbiter)
        if ch is None:
            topic = f"{topics(self.ns)['votes']}/{arbiter}"
            ch = foxglove.Channel(
                topic, schema=VOTES_SCHEMA, message_encoding="json", context=self._ctx
            )
            self._votes[arbiter] = ch
            self.stats.channels[topic] = "damn.VoteCurves"
        return ch

    # -- input ----------------------------------------------------------------

    def take(self, key: str, payload: bytes) -> bool:
        """One sample of the bus: log it on its channel and update the scene; True when the
        scene changed."""
        self.stats.samples += 1
        try:
            msg: Message = ANY_CODEC.decode(payload)
        except WireError:
            self.stats.undecodable += 1
            return False
        ch = self._channel(key, type(msg).__name__)
        if ch.has_sinks():
            ch.log(_JSON.encode(to_builtins(msg)))
            self.stats.logged += 1
        return self._update(key, msg)

    def _update(self, key: str, msg: Message) -> bool:
        st = self.scene
        if isinstance(msg, VehicleState) and key == self.vehicle_key:
            st.pose = msg.pose
            st.trajectory.add(msg.pose)
            return True
        if isinstance(msg, RangeScan):
            st.scan = msg
            return True
        if isinstance(msg, HeadState) and key == self.head_key:
            st.head = msg
            return True
        if isinstance(msg, ArbiterReport):
            if msg.space is not None and not msg.axes:
                ch = self._votes_channel(msg.arbiter)
                if ch.has_sinks():
                    ch.log(_JSON.encode(vote_curves(msg)))
                    self.stats.logged += 1
            is_turn = msg.space is not None and msg.space.kind == "curvature" and not msg.axes
            if (self.turn is None and is_turn) or msg.arbiter == self.turn:
                st.turn = msg
                st.mode = msg.mode
                return True
        return False

    def publish_scene(self) -> None:
        now = time.time_ns()
        self._scene_ch.log(
            scene_update(
                self.scene, head_model=self.head_model, arc_length_m=self.arc_length_m, now_ns=now
            )
        )
        p = self.scene.pose
        if p is not None:
            self._tf_ch.log(
                FrameTransform(
                    timestamp=_stamp(now),
                    parent_frame_id=p.frame,
                    child_frame_id="base_link",
                    translation=Vector3(x=p.x, y=p.y, z=0.0),
                    rotation=_q(p.theta),
                )
            )
        self.stats.scenes += 1

    async def run(self, ready: asyncio.Event | None = None) -> None:
        """Serve until cancelled: take every sample of ``damn/<ns>/**``, publish the scene
        at most ``scene_hz``."""
        sub = self.transport.subscribe(self.topics.all(), delivery="fifo", capacity=1 << 16)
        self.start()
        if ready is not None:
            ready.set()
        loop = asyncio.get_running_loop()
        last = -math.inf
        dirty = False
        try:
            while True:
                item = sub.inbox.recv_nowait()
                if item is None:
                    wait = None if not dirty else max(0.0, last + self.scene_period - loop.time())
                    with contextlib.suppress(TimeoutError):  # not wait_for: see damn.record
                        async with asyncio.timeout(wait):
                            await sub.inbox.wait_nonempty()
                else:
                    dirty = self.take(*item) or dirty
                    if self.stats.samples % 256 == 0:
                        await asyncio.sleep(0)  # a busy bus must not starve the loop
                if dirty and loop.time() - last >= self.scene_period:
                    self.publish_scene()
                    last, dirty = loop.time(), False
        finally:
            sub.close()
            self.stop()


# --------------------------------------------------------------------------- the layout


DEMO_BEHAVIORS = ("avoid", "back_out", "follow_road", "planner", "seek_goal")
"""The demo's turn behaviors, for the shipped layout."""


def layout(
    ns: str = "demo",
    *,
    turn: str = "turn",
    speed: str = "speed",
    behaviors: Iterable[str] = DEMO_BEHAVIORS,
) -> fl.Layout:
    """The Foxglove layout: the 3D scene beside the turn arbiter's votes (this cycle),
    the commands and each behavior's contribution over time, the mode, the last report."""
    own = topics(ns)
    votes = f"{own['votes']}/{turn}"
    names = list(behaviors)
    prefix = f"damn/{ns}"
    scene = fl.ThreeDeePanel(
        title="scene",
        config=fl.ThreeDeeConfig(
            follow_tf="base_link",
            follow_mode="follow-position",
            camera_state=fl.ThreeDeeCameraState(perspective=False, distance=35.0),
            topics={
                own["scene"]: fl.BaseRendererSceneUpdateTopicSettings(visible=True),
            },
        ),
    )
    curves = fl.PlotPanel(
        title=f"votes of '{turn}', this cycle",
        config=fl.PlotConfig(
            x_axis_val="currentCustom",
            x_axis_path=fl.PlotXAxisPath(value=f"{votes}.options[:]"),
            x_axis_label="curvature (1/m, + left)",
            min_y_value=-1.05,
            max_y_value=1.05,
            paths=[
                fl.PlotSeries(
                    value=f"{votes}.smoothed[:]", label="fused", line_size=3.0, color="#ffffff"
                ),
                *(fl.PlotSeries(value=f"{votes}.votes.{n}[:]", label=n) for n in names),
            ],
        ),
    )
    commands = fl.PlotPanel(
        title="commands",
        config=fl.PlotConfig(
            paths=[
                fl.PlotSeries(value=f"{prefix}/cmd/{turn}.curvature", label="curvature (1/m)"),
                fl.PlotSeries(value=f"{prefix}/cmd/{speed}.speed", label="speed (m/s)"),
            ],
        ),
    )
    shares = fl.PlotPanel(
        title="contribution to the chosen option",
        config=fl.PlotConfig(
            paths=[fl.PlotSeries(value=f"{votes}.contribution.{n}", label=n) for n in names]
        ),
    )
    modes = fl.StateTransitionsPanel(
        title="mode",
        config=fl.StateTransitionsConfig(
            paths=[
                fl.StateTransitionsSeries(value=f"{prefix}/mode.mode", label="mode"),
                fl.StateTransitionsSeries(value=f"{prefix}/report/{turn}.status", label=f"{turn}"),
            ]
        ),
    )
    report = fl.RawMessagesPanel(
        title=f"report/{turn}", config=fl.RawMessagesConfig(topic_path=f"{prefix}/report/{turn}")
    )
    right = fl.SplitContainer(
        direction="column",
        items=[
            fl.SplitItem(proportion=1.3, content=curves),
            fl.SplitItem(proportion=1, content=commands),
            fl.SplitItem(proportion=1, content=shares),
            fl.SplitItem(proportion=0.5, content=modes),
        ],
    )
    return fl.Layout(
        content=fl.SplitContainer(
            direction="row",
            items=[
                fl.SplitItem(proportion=1.6, content=scene),
                fl.SplitItem(proportion=1.2, content=right),
                fl.SplitItem(proportion=0.7, content=report),
            ],
        )
    )


def layout_json(**kwargs: Any) -> str:
    """:func:`layout` as indented JSON (what ``docs/foxglove-layout.json`` holds)."""
    return json.dumps(json.loads(layout(**kwargs).to_json()), indent=2) + "\n"


def write_layout(path: Path, **kwargs: Any) -> None:
    Path(path).write_text(layout_json(**kwargs))
