"""The ROS 2 driver: ``geometry_msgs/Twist`` on ``cmd_vel``, over Zenoh (no ROS) or rclpy.

Two publishing paths, chosen by the ``via`` parameter:

- ``via="zenoh"`` (default): CDR bytes on a Zenoh key, no ROS install needed.
- ``via="rclpy"``: a real ROS 2 node (rclpy, DDS) with a ``geometry_msgs/msg/Twist``
  publisher on ``topic`` (``"cmd_vel"``); needs the ``ros2-rclpy`` extra
  (``pip install 'ros-kilted-rclpy[fastrtps]' ros-kilted-geometry-msgs``). rclpy is
  imported only then. A publisher needs no executor, so nothing spins: the node is
  created in a worker thread (DDS participant creation takes a while) and one
  dedicated thread publishes the newest command, so :meth:`Ros2Driver.send` never
  waits on DDS. rclpy gets its own context with ``args=[]`` (damn's command line is
  not ROS arguments) and without signal handlers (damn handles SIGINT/SIGTERM).
  Parameters: ``topic``, ``node_name`` (``"damn_bridge"``), ``domain_id`` (None:
  ``ROS_DOMAIN_ID`` or 0), ``qos_depth`` (10), ``reliable`` (True; a best-effort
  publisher does not reach reliable subscribers). Odometry input is Zenoh-only.

Zenoh path: follows the zenoh-bridge-ros2dds convention: a ROS 2 topic ``/cmd_vel`` is the
Zenoh key ``cmd_vel`` (topic name without the leading slash) carrying the
message's CDR serialization (little-endian encapsulation header
``00 01 00 00``; a Twist is 52 bytes). Encoding and decoding use ``rosbags``
(pure Python, no ROS needed).

Mapping (REP 103, base_link: x forward, y left, z up; yaw CCW, like damn's
curvature): ``linear.x = speed``, ``angular.z = speed * curvature``, every
other field 0.

Optional state input: with ``odom_key`` set, the newest ``nav_msgs/Odometry``
on that key becomes the VehicleState (x, y and yaw of ``pose.pose``, speed
``twist.twist.linear.x``, curvature ``angular.z / linear.x`` when moving).
Stamps are the bridge clock at arrival (the ROS stamp's clock may differ).
"""

from __future__ import annotations

import asyncio
import importlib.util
import logging
import math
import threading
import time
from typing import TYPE_CHECKING, Any, Literal

from damn.messages import Pose2D, VehicleState

if TYPE_CHECKING:
    from damn.bridge import VehicleBridge
    from damn.transport.base import RawPublisher, RawSubscription

log = logging.getLogger("damn.bridge.ros2")

TWIST = "geometry_msgs/msg/Twist"
ODOMETRY = "nav_msgs/msg/Odometry"
MIN_SPEED_FOR_CURVATURE = 0.05
"""Below this speed (m/s) a measured curvature is meaningless and reported as 0."""
RCLPY_MISSING = (
    "install the ros2-rclpy extra: "
    "pip install 'ros-kilted-rclpy[fastrtps]' ros-kilted-geometry-msgs"
)
"""The error for ``via="rclpy"`` without rclpy installed."""
Via = Literal["zenoh", "rclpy"]


def rclpy_available() -> bool:
    """Whether rclpy and geometry_msgs are installed (found, not imported)."""
    return all(importlib.util.find_spec(m) is not None for m in ("rclpy", "geometry_msgs"))


def typestore(name: str = "latest") -> Any:
    """A rosbags type store (``latest``, ``ros2_humble``, ``ros2_jazzy``, ...)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores(name))


def encode_twist(store: Any, linear_x: float, angular_z: float) -> bytes:
    """CDR bytes of a Twist with only ``linear.x`` and ``angular.z`` set."""
    twist_t = store.types[TWIST]
    vec_t = store.types["geometry_msgs/msg/Vector3"]
    msg = twist_t(linear=vec_t(x=linear_x, y=0.0, z=0.0), angular=vec_t(x=0.0, y=0.0, z=angular_z))
    return bytes(store.serialize_cdr(msg, TWIST))


def yaw_of(qx: float, qy: float, qz: float, qw: float) -> float:
    """Yaw (rad, CCW about +z) of a unit quaternion."""
    return math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))


def odometry_to_state(msg: Any, stamp_ns: int, default_frame: str = "odom") -> VehicleState:
    """A VehicleState from a decoded ``nav_msgs/Odometry``."""
    p = msg.pose.pose.position
    q = msg.pose.pose.orientation
    v = float(msg.twist.twist.linear.x)
    w = float(msg.twist.twist.angular.z)
    k = w / v if abs(v) >= MIN_SPEED_FOR_CURVATURE else 0.0
    return VehicleState(
        stamp_ns=stamp_ns,
        pose=Pose2D(
            x=float(p.x),
            y=float(p.y),
            theta=yaw_of(float(q.x), float(q.y), float(q.z), float(q.w)),
            frame=str(msg.header.frame_id) or default_frame,
        ),
        speed=v,
        curvature=k,
    )


class RclpyTwistPublisher:
    """A ROS 2 node with one ``geometry_msgs/msg/Twist`` publisher, fed from any thread.

    :meth:`start` (blocking: run it in a worker thread) imports rclpy, initialises a
    private context and creates the node and the publisher. :meth:`post` stores the
    newest ``(linear_x, angular_z)`` and wakes the publishing thread; commands that
    are overwritten before the thread gets to them are counted as ``dropped`` (only
    the newest matters). :meth:`stop` publishes what is pending, then ``final`` if
    given, and tears everything down (blocking as well).
    """

    def __init__(
        self,
        *,
        topic: str,
        node_name: str,
        domain_id: int | None,
        qos_depth: int,
        reliable: bool,
    ) -> None:
        self.topic = topic
        self.node_name = node_name
        self.domain_id = domain_id
        self.qos_depth = qos_depth
        self.reliable = reliable
        self._cond = threading.Condition()
        self._pending: tuple[float, float] | None = None
        self._closing = False
        self._thread: threading.Thread | None = None
        self._context: Any = None
        self._node: Any = None
        self._pub: Any = None
        self._twist_t: Any = None
        self.published = 0
        self.dropped = 0
        self.errors = 0
        self._last_error_log = 0.0

    def start(self) -> None:
        try:
            import rclpy
            from geometry_msgs.msg import Twist  # type: ignore[import-untyped, unused-ignore]
            from rclpy.context import Context
            from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
            from rclpy.signals import SignalHandlerOptions
        except ImportError as e:
            raise ImportError(f"{RCLPY_MISSING} ({e})") from e
        self._twist_t = Twist
        ctx = Context()
        rclpy.init(
            args=[],
            context=ctx,
            domain_id=self.domain_id,
            signal_handler_options=SignalHandlerOptions.NO,
        )
        self._context = ctx
        try:
            self._node = rclpy.create_node(
                self.node_name,
                context=ctx,
                use_global_arguments=False,
                start_parameter_services=False,  # services would need spinning
            )
            qos = QoSProfile(
                history=HistoryPolicy.KEEP_LAST,
                depth=self.qos_depth,
                reliability=ReliabilityPolicy.RELIABLE
                if self.reliable
                else ReliabilityPolicy.BEST_EFFORT,
            )
            self._pub = self._node.create_publisher(Twist, self.topic, qos)
        except Exception:
            self._teardown()
            raise
        self._closing = False
        self._thread = threading.Thread(target=self._run, name="ros2-pub", daemon=True)
        self._thread.start()
        log.info(
            "rclpy node %s publishing Twist on %s (domain %s)",
            self._node.get_fully_qualified_name(),
            self._pub.topic_name,
            ctx.get_domain_id(),
        )

    @property
    def resolved_topic(self) -> str:
        return str(self._pub.topic_name) if self._pub is not None else self.topic

    def subscribers(self) -> int:
        """How many ROS 2 subscriptions are matched right now (-1 before start)."""
        if self._pub is None:
            return -1
        try:
            return int(self._pub.get_subscription_count())
        except Exception:
            return -1

    def post(self, linear_x: float, angular_z: float) -> None:
        """Hand the newest command to the publishing thread (never blocks on DDS)."""
        with self._cond:
            if self._closing or self._thread is None:
                return
            if self._pending is not None:
                self.dropped += 1
            self._pending = (linear_x, angular_z)
            self._cond.notify()

    def stop(self, final: tuple[float, float] | None = None, timeout: float = 3.0) -> None:
        """Publish what is pending (then ``final``), stop the thread, destroy the node."""
        th = self._thread
        if th is not None:
            with self._cond:
                if final is not None:
                    self._pending = final
                self._closing = True
                self._cond.notify()
            th.join(timeout)
            self._thread = None
        self._teardown()

    def _run(self) -> None:
        msg = self._twist_t()
        while True:
            with self._cond:
                while self._pending is None and not self._closing:
                    self._cond.wait()
                item, self._pending = self._pending, None
                closing = self._closing
            if item is not None:
                msg.linear.x, msg.angular.z = item
                try:
                    self._pub.publish(msg)
                    self.published += 1
                except Exception as e:  # DDS trouble must not kill the thread
                    self.errors += 1
                    now = time.monotonic()
                    if now - self._last_error_log > 2.0:
                        self._last_error_log = now
                        log.warning("rclpy publish on %s failed: %r", self.topic, e)
            elif closing:
                return

    def _teardown(self) -> None:
        if self._node is not None:
            if self._pub is not None:
                try:
                    self._node.destroy_publisher(self._pub)
                except Exception as e:
                    log.debug("destroy_publisher: %r", e)
                self._pub = None
            try:
                self._node.destroy_node()
            except Exception as e:
                log.debug("destroy_node: %r", e)
            self._node = None
        if self._context is not None:
            try:
                self._context.try_shutdown()
            except Exception as e:
                log.debug("rclpy context shutdown: %r", e)
            self._context = None


class Ros2Driver:
    """Publishes Twist on ``cmd_vel``: CDR on a Zenoh ``key`` (``via="zenoh"``) or a real
    ROS 2 topic ``topic`` through rclpy (``via="rclpy"``); reads Odometry CDR from
    ``odom_key`` if given (Zenoh only)."""

    def __init__(
        self,
        *,
        via: Via = "zenoh",
        key: str = "cmd_vel",
        odom_key: str | None = None,
        distro: str = "latest",
        frame: str = "odom",
        topic: str = "cmd_vel",
        node_name: str = "damn_bridge",
        domain_id: int | None = None,
        qos_depth: int = 10,
        reliable: bool = True,
    ) -> None:
        if via not in ("zenoh", "rclpy"):
            raise ValueError(f"via must be 'zenoh' or 'rclpy', got {via!r}")
        if via == "zenoh":
            if not key or key.startswith("/") or "*" in key:
                raise ValueError(
                    f"key must be a concrete Zenoh key without leading '/', got {key!r}"
                )
        else:
            if odom_key:
                raise ValueError("odom_key is read over Zenoh: it needs via='zenoh'")
            if not topic or "*" in topic:
                raise ValueError(f"topic must be a ROS 2 topic name, got {topic!r}")
            if domain_id is not None and not 0 <= domain_id <= 232:
                raise ValueError(f"domain_id must be in [0, 232], got {domain_id}")
            if qos_depth < 1:
                raise ValueError(f"qos_depth must be >= 1, got {qos_depth}")
            if not rclpy_available():
                raise ValueError(RCLPY_MISSING)
        self.via: Via = via
        self.key = key
        self.odom_key = odom_key
        self.distro = distro
        self.frame = frame
        self.topic = topic
        self._bridge: VehicleBridge | None = None
        self._store: Any = None
        self._pub: RawPublisher | None = None
        self._odom: RawSubscription | None = None
        self._rclpy: RclpyTwistPublisher | None = None
        if via == "rclpy":
            self._rclpy = RclpyTwistPublisher(
                topic=topic,
                node_name=node_name,
                domain_id=domain_id,
                qos_depth=qos_depth,
                reliable=reliable,
            )
        self._rclpy_open = False
        self.sent = 0
        self.odom_in = 0
        self.odom_bad = 0
        self._last_bad_log = 0.0

    async def open(self, bridge: VehicleBridge) -> None:
        self._bridge = bridge
        if self._rclpy is not None:
            await asyncio.to_thread(self._rclpy.start)
            self._rclpy_open = True
            return
        self._store = typestore(self.distro)
        self._pub = bridge.bus.transport.publisher(self.key, kind="command")
        if self.odom_key:
            self._odom = bridge.bus.transport.subscribe(self.odom_key, delivery="latest")

    def send(self, curvature: float, speed: float, now_ns: int) -> None:
        if self._rclpy is not None:
            if self._rclpy_open:
                self._rclpy.post(speed, speed * curvature)
                self.sent += 1
            return
        if self._pub is None:
            return
        self._pub.put(encode_twist(self._store, speed, speed * curvature))
        self.sent += 1

    def poll_state(self) -> VehicleState | None:
        if self._odom is None or self._bridge is None:
            return None
        pending = self._odom.inbox.drain()
        if not pending:
            return None
        _key, data = pending[-1]
        try:
            msg = self._store.deserialize_cdr(data, ODOMETRY)
            state = odometry_to_state(msg, self._bridge.clock.now_ns(), self.frame)
            state.check()
        except Exception as e:  # garbage from the network: count, log rarely, drop
            self.odom_bad += 1
            now = time.monotonic()
            if now - self._last_bad_log > 2.0:
                self._last_bad_log = now
                log.warning("dropped bad Odometry on %s: %r", self.odom_key, e)
            return None
        self.odom_in += 1
        return state

    def _handed_over(self) -> bool:
        return self._bridge is not None and self._bridge.handed_over

    async def close(self) -> None:
        if self._rclpy is not None:
            if self._rclpy_open:
                self._rclpy_open = False
                final = None if self._handed_over() else (0.0, 0.0)
                await asyncio.to_thread(self._rclpy.stop, final)
            return
        if self._pub is not None:
            if not self._handed_over():  # a replacement drives: no last stop from here
                self._pub.put(encode_twist(self._store, 0.0, 0.0))
            self._pub.close()
            self._pub = None
        if self._odom is not None:
            self._odom.close()
            self._odom = None

    def info(self) -> dict[str, str]:
        if self._rclpy is not None:
            r = self._rclpy
            return {
                "via": "rclpy",
                "topic": r.resolved_topic,
                "sent": str(self.sent),
                "published": str(r.published),
                "dropped": str(r.dropped),
                "publish_errors": str(r.errors),
                "subscribers": str(r.subscribers()),
            }
        return {
            "via": "zenoh",
            "key": self.key,
            "sent": str(self.sent),
            "odom_in": str(self.odom_in),
            "odom_bad": str(self.odom_bad),
        }
