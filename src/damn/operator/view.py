"""``damn view``: the live bus in Foxglove, over its WebSocket protocol (layer 6).

A :class:`LiveView` subscribes to ``damn/<ns>/**`` (through
:mod:`damn.transport`) and serves a Foxglove WebSocket server
(``foxglove-sdk``'s, on a loopback port, behind a :class:`~damn.operator.view_gate.Gate`
that accepts the subprotocol under either name, ``foxglove.sdk.v1`` or
``foxglove.websocket.v1``, and sends again a subscription the SDK refused because it
came right after the channel's advertisement) with:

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
sees), and a damn channel is encoded only while a client subscribes to it. A damn
channel is advertised at its key's first sample, or before anything runs when
:meth:`LiveView.declare` names it (``damn view --deployment``: the declared wiring).
:func:`layout` builds the Foxglove layout (``docs/foxglove-layout.json`` is
``damn view --write-layout`` for the demo).

This module is the server; the scene is drawn in :mod:`damn.operator.view_scene`, the
layout in :mod:`damn.operator.view_layout`, the view's own topics and channel
schemas are :mod:`damn.operator.view_channels`, and its public port is
:mod:`damn.operator.view_gate`. Every name is importable from here.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from dataclasses import dataclass, field

import msgspec

from damn.camera import HeadModel
from damn.extras import extra
from damn.messages import (
    ANY_CODEC,
    ArbiterReport,
    HeadState,
    Message,
    RangeScan,
    VehicleState,
    WireError,
    to_builtins,
)
from damn.operator.scene import vote_curves
from damn.operator.view_channels import VOTES_SCHEMA, damn_schema, topics
from damn.operator.view_gate import SUBPROTOCOLS, Gate
from damn.operator.view_layout import DEMO_BEHAVIORS, layout, layout_json, write_layout
from damn.operator.view_scene import SceneState, foxglove_timestamp, scene_update, yaw_quaternion
from damn.topics import Topics
from damn.transport.base import Transport

with extra("view", "damn view"):
    import foxglove
    from foxglove.channels import FrameTransformChannel, SceneUpdateChannel
    from foxglove.messages import FrameTransform, Vector3
    from foxglove.websocket import WebSocketServer

log = logging.getLogger("damn.view")

__all__ = [
    "DEMO_BEHAVIORS",
    "SUBPROTOCOLS",
    "VOTES_SCHEMA",
    "LiveView",
    "SceneState",
    "ViewStats",
    "layout",
    "layout_json",
    "scene_update",
    "topics",
    "write_layout",
]

_JSON = msgspec.json.Encoder()


def _not_a_refusal(record: logging.LogRecord) -> bool:
    """False for the SDK's log of a refused subscription: the gate answers those (it
    subscribes again, or passes the refusal on to the client that made the mistake)."""
    return "attempted to subscribe to unknown channel" not in record.getMessage()


logging.getLogger("foxglove.websocket.connected_client").addFilter(_not_a_refusal)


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

    Create it inside a running event loop; :meth:`start` binds, :meth:`run` serves until
    cancelled. ``port`` 0 takes a free port (:attr:`port` tells which, once started).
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
        self.server: WebSocketServer | None = None  # the SDK's, on a loopback port
        self.gate: Gate | None = None  # the public port, in front of it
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
        """The public port (the gate's)."""
        return self.gate.port if self.gate is not None else self.requested_port

    async def start(self) -> None:
        """Start the SDK's server on a free loopback port and the gate on ``host:port``
        (idempotent). Raises ``OSError`` (or the SDK's ``RuntimeError``) when either
        cannot bind; nothing is left running then."""
        if self.gate is not None:
            return
        if self.server is None:
            self.server = foxglove.start_server(
                name=f"damn view {self.ns}", host="127.0.0.1", port=0, context=self._ctx
            )
        gate = Gate(self.server.port, host=self.host, port=self.requested_port)
        try:
            await gate.start()
        except OSError:
            self.stop()
            raise
        self.gate = gate

    def stop(self) -> None:
        """Close the gate (and every connection through it) and the SDK's server."""
        if self.gate is not None:
            self.gate.close()
            self.gate = None
        if self.server is not None:
            self.server.stop()
            self.server = None

    # -- channels -------------------------------------------------------------

    def declare(self, key: str, type_name: str) -> None:
        """Advertise the channel of ``key`` carrying ``type_name`` messages now, before its
        first sample (a client connecting later finds it among the first advertisements).
        Raises ``KeyError`` for a type that is not a damn message."""
        self._channel(key, type_name)

    def _channel(self, key: str, type_name: str) -> foxglove.Channel:
        ch = self._damn.get((key, type_name))
        if ch is None:
            taken = {t for (k, _), c in self._damn.items() if k == key for t in [c.topic()]}
            topic = key if key not in taken else f"{key}#{type_name}"
            schema = damn_schema(type_name)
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
                    timestamp=foxglove_timestamp(now),
                    parent_frame_id=p.frame,
                    child_frame_id="base_link",
                    translation=Vector3(x=p.x, y=p.y, z=0.0),
                    rotation=yaw_quaternion(p.theta),
                )
            )
        self.stats.scenes += 1

    async def run(self, ready: asyncio.Event | None = None) -> None:
        """Serve until cancelled: take every sample of ``damn/<ns>/**``, publish the scene
        at most ``scene_hz``."""
        sub = self.transport.subscribe(self.topics.all(), delivery="fifo", capacity=1 << 16)
        await self.start()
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
