"""The ROS 2 driver: ``geometry_msgs/Twist`` or ``TwistStamped`` on ``cmd_vel``, odometry back.

Three paths, chosen by the ``via`` parameter:

- ``via="zenoh"`` (default): CDR bytes on a Zenoh key of damn's own bus, no ROS
  install needed, the zenoh-bridge-ros2dds convention: a ROS 2 topic ``/cmd_vel``
  is the Zenoh key ``cmd_vel`` (topic name without the leading slash) carrying the
  message's CDR serialization (little-endian encapsulation header ``00 01 00 00``;
  a Twist is 52 bytes). Odometry from the key ``odom_key``.
- ``via="rmw_zenoh"``: ROS 2 itself over Zenoh, as ROS 2 Kilted's Tier-1
  middleware rmw_zenoh does it, with no bridge and no ROS install: a Zenoh session
  of its own (rmw_zenoh's default: peer, connecting to ``tcp/localhost:7447``, the
  ``rmw_zenohd`` router; ``zenoh_connect``, ``zenoh_listen``, ``zenoh_config`` or
  ``ZENOH_SESSION_CONFIG_URI`` change it), keys
  ``<domain>/<topic>/<DDS type>/<RIHS01 hash>``, the 33-byte attachment on every
  sample, and liveliness tokens for the node and each publisher and subscription,
  so ``ros2 topic list`` lists them (:mod:`bridges.drivers.rmw_zenoh`). Odometry
  from the ROS topic ``odom_topic``; samples without rmw_zenoh's attachment are
  dropped and counted, as rmw_zenoh drops them.
- ``via="rclpy"``: a real ROS 2 node (rclpy, DDS) with a publisher on ``topic``
  and, with ``odom_topic``, a ``nav_msgs/msg/Odometry`` subscription; needs the
  ``ros2-rclpy`` extra (``pip install 'ros-kilted-rclpy[fastrtps]'
  ros-kilted-geometry-msgs``, and ``ros-kilted-nav-msgs`` for odometry). rclpy is
  imported only then. The node is created in a worker thread (DDS participant
  creation takes a while); one thread publishes the newest command, so
  :meth:`Ros2Driver.send` never waits on DDS, and with odometry one more spins an
  executor of the node's own context. rclpy gets ``args=[]`` (damn's command line
  is not ROS arguments) and no signal handlers (damn handles SIGINT/SIGTERM).

Parameters: ``message`` (``"Twist"`` or ``"TwistStamped"``: ros2_control's
``diff_drive_controller`` takes TwistStamped from Jazzy on), ``frame_id``
(``"base_link"``, the TwistStamped header's frame; its stamp is the bridge clock
when sent), ``topic`` (``"cmd_vel"``), ``node_name`` (``"damn_bridge"``),
``namespace`` (``"/"``), ``domain_id`` (None: ``ROS_DOMAIN_ID`` or 0),
``qos_depth`` (10), ``reliable`` (True; a best-effort publisher does not reach
reliable DDS subscribers), ``odom_topic`` (rclpy and rmw_zenoh; its subscription
is best-effort, which matches reliable and best-effort publishers), ``key`` and
``odom_key`` (zenoh), ``distro`` (rosbags type store, ``"latest"``), ``frame``
(the pose frame of states whose header has none, ``"odom"``).

Mapping (REP 103, base_link: x forward, y left, z up; yaw CCW, like damn's
curvature): ``linear.x = speed``, ``angular.z = speed * curvature``, every
other field 0.

Odometry -> VehicleState: x, y and yaw of ``pose.pose``, speed
``twist.twist.linear.x``, curvature ``angular.z / linear.x`` when moving. Stamps
are the bridge clock at arrival (the ROS stamp's clock may differ). A message
that fails to decode or holds non-finite values is counted (``odom_bad``) and
dropped.
"""

from __future__ import annotations

import asyncio
import importlib.util
import logging
import math
import os
import threading
import time
from typing import TYPE_CHECKING, Any, Literal

from damn.messages import DriveCommand, Pose2D, VehicleState

if TYPE_CHECKING:
    from bridges.drivers.rmw_zenoh import RmwNode, RmwPublisher, RmwSubscription
    from damn.bridge import VehicleDriverContext
    from damn.transport.base import RawPublisher, RawSubscription

log = logging.getLogger("damn.bridge.ros2")

TWIST = "geometry_msgs/msg/Twist"
TWIST_STAMPED = "geometry_msgs/msg/TwistStamped"
ODOMETRY = "nav_msgs/msg/Odometry"
MESSAGES = {
    "Twist": TWIST,
    "TwistStamped": TWIST_STAMPED,
    TWIST: TWIST,
    TWIST_STAMPED: TWIST_STAMPED,
}
"""The ``message`` parameter's accepted values -> ROS 2 type names."""
MIN_SPEED_FOR_CURVATURE = 0.05
"""Below this speed (m/s) a measured curvature is meaningless and reported as 0."""
RCLPY_MISSING = (
    "install the ros2-rclpy extra: "
    "pip install 'ros-kilted-rclpy[fastrtps]' ros-kilted-geometry-msgs"
)
"""The error for ``via="rclpy"`` without rclpy installed."""
NAV_MSGS_MISSING = "odom_topic with via='rclpy' needs nav_msgs: pip install ros-kilted-nav-msgs"
ROSBAGS_MISSING = (
    "via={via!r} needs rosbags (CDR and message definitions): pip install 'damn[ros2]'"
)
XXHASH_MISSING = "via='rmw_zenoh' needs xxhash (rmw_zenoh's entity GIDs): pip install xxhash"
Via = Literal["zenoh", "rclpy", "rmw_zenoh"]
VIAS = ("zenoh", "rclpy", "rmw_zenoh")


def rclpy_available() -> bool:
    """Whether rclpy and geometry_msgs are installed (found, not imported)."""
    return all(importlib.util.find_spec(m) is not None for m in ("rclpy", "geometry_msgs"))


def _found(module: str) -> bool:
    return importlib.util.find_spec(module) is not None


def typestore(name: str = "latest") -> Any:
    """A rosbags type store (``latest``, ``ros2_humble``, ``ros2_jazzy``, ...)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores(name))


def command_type(message: str) -> str:
    """The ROS 2 type of the ``message`` parameter (ValueError naming it otherwise)."""
    try:
        return MESSAGES[message]
    except (KeyError, TypeError):
        raise ValueError(f"message must be 'Twist' or 'TwistStamped', got {message!r}") from None


def encode_twist(store: Any, linear_x: float, angular_z: float) -> bytes:
    """CDR bytes of a Twist with only ``linear.x`` and ``angular.z`` set."""
    return encode_command(store, TWIST, linear_x, angular_z)


def encode_command(
    store: Any,
    typename: str,
    linear_x: float,
    angular_z: float,
    stamp_ns: int = 0,
    frame_id: str = "",
) -> bytes:
    """CDR bytes of a Twist or a TwistStamped (header ``stamp_ns``, ``frame_id``) with only
    ``linear.x`` and ``angular.z`` set."""
    ty = store.types
    vec_t = ty["geometry_msgs/msg/Vector3"]
    twist = ty[TWIST](
        linear=vec_t(x=linear_x, y=0.0, z=0.0), angular=vec_t(x=0.0, y=0.0, z=angular_z)
    )
    if typename == TWIST:
        return bytes(store.serialize_cdr(twist, TWIST))
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    header = ty["std_msgs/msg/Header"](
        stamp=ty["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), frame_id=frame_id
    )
    return bytes(store.serialize_cdr(ty[TWIST_STAMPED](header=header, twist=twist), TWIST_STAMPED))


def yaw_of(qx: float, qy: float, qz: float, qw: float) -> float:
    """Yaw (rad, CCW about +z) of a unit quaternion."""
    return math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))


def odometry_to_state(msg: Any, stamp_ns: int, default_frame: str = "odom") -> VehicleState:
    """A VehicleState from a decoded ``nav_msgs/Odometry`` (rosbags or rclpy message)."""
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
    """A ROS 2 node with one Twist (or TwistStamped) publisher, fed from any thread, and
    optionally an Odometry subscription.

    :meth:`start` (blocking: run it in a worker thread) imports rclpy, initialises a
    private context and creates the node, the publisher and, with ``odom_topic``, the
    subscription and a thread spinning an executor of that context. :meth:`post`
    stores the newest ``(linear_x, angular_z, stamp_ns)`` and wakes the publishing
    thread; commands overwritten before the thread gets to them are counted as
    ``dropped`` (only the newest matters). :meth:`take_odometry` returns the newest
    Odometry received since the last call. :meth:`stop` publishes what is pending,
    then ``final`` if given, and tears everything down (blocking as well).
    """

    def __init__(
        self,
        *,
        topic: str,
        node_name: str,
        domain_id: int | None,
        qos_depth: int,
        reliable: bool,
        message: str = TWIST,
        frame_id: str = "base_link",
        namespace: str = "",
        odom_topic: str | None = None,
    ) -> None:
        self.topic = topic
        self.node_name = node_name
        self.domain_id = domain_id
        self.qos_depth = qos_depth
        self.reliable = reliable
        self.message = command_type(message)
        self.frame_id = frame_id
        self.namespace = namespace
        self.odom_topic = odom_topic
        self._cond = threading.Condition()
        self._pending: tuple[float, float, int] | None = None
        self._closing = False
        self._thread: threading.Thread | None = None
        self._spinner: threading.Thread | None = None
        self._executor: Any = None
        self._context: Any = None
        self._node: Any = None
        self._pub: Any = None
        self._sub: Any = None
        self._msg_t: Any = None
        self._odom_lock = threading.Lock()
        self._odom: Any = None
        self.published = 0
        self.dropped = 0
        self.errors = 0
        self.odom_in = 0
        self._last_error_log = 0.0

    def start(self) -> None:
        try:
            import rclpy
            from geometry_msgs.msg import (  # type: ignore[import-untyped, unused-ignore]
                Twist,
                TwistStamped,
            )
            from rclpy.context import Context
            from rclpy.executors import SingleThreadedExecutor
            from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
            from rclpy.signals import SignalHandlerOptions
        except ImportError as e:
            raise ImportError(f"{RCLPY_MISSING} ({e})") from e
        odometry_t: Any = None
        if self.odom_topic:
            try:
                from nav_msgs.msg import Odometry  # type: ignore[import-untyped, unused-ignore]
            except ImportError as e:
                raise ImportError(f"{NAV_MSGS_MISSING} ({e})") from e
            odometry_t = Odometry
        self._msg_t = TwistStamped if self.message == TWIST_STAMPED else Twist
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
                namespace=self.namespace or None,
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
            self._pub = self._node.create_publisher(self._msg_t, self.topic, qos)
            if odometry_t is not None:
                odom_qos = QoSProfile(
                    history=HistoryPolicy.KEEP_LAST,
                    depth=self.qos_depth,
                    reliability=ReliabilityPolicy.BEST_EFFORT,  # matches either publisher
                )
                self._sub = self._node.create_subscription(
                    odometry_t, self.odom_topic, self._on_odometry, odom_qos
                )
                self._executor = SingleThreadedExecutor(context=ctx)
                self._executor.add_node(self._node)
        except Exception:
            self._teardown()
            raise
        self._closing = False
        self._thread = threading.Thread(target=self._run, name="ros2-pub", daemon=True)
        self._thread.start()
        if self._executor is not None:
            self._spinner = threading.Thread(target=self._spin, name="ros2-spin", daemon=True)
            self._spinner.start()
        log.info(
            "rclpy node %s publishing %s on %s%s (domain %s)",
            self._node.get_fully_qualified_name(),
            self.message.rsplit("/", 1)[-1],
            self._pub.topic_name,
            f", Odometry from {self._sub.topic_name}" if self._sub is not None else "",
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

    def post(self, linear_x: float, angular_z: float, stamp_ns: int = 0) -> None:
        """Hand the newest command to the publishing thread (never blocks on DDS)."""
        with self._cond:
            if self._closing or self._thread is None:
                return
            if self._pending is not None:
                self.dropped += 1
            self._pending = (linear_x, angular_z, stamp_ns)
            self._cond.notify()

    def take_odometry(self) -> Any:
        """The newest Odometry received since the last call, or None."""
        with self._odom_lock:
            msg, self._odom = self._odom, None
        return msg

    def _on_odometry(self, msg: Any) -> None:  # the spinning thread
        with self._odom_lock:
            self._odom = msg
            self.odom_in += 1

    def _spin(self) -> None:
        while not self._closing:
            try:
                self._executor.spin_once(timeout_sec=0.1)
            except Exception as e:  # shutdown races, DDS trouble: never kill the thread
                if self._closing:
                    return
                self.errors += 1
                self._rate_limited_warning("rclpy spin failed: %r", e)

    def stop(self, final: tuple[float, float, int] | None = None, timeout: float = 3.0) -> None:
        """Publish what is pending (then ``final``), stop the threads, destroy the node."""
        th = self._thread
        if th is not None:
            with self._cond:
                if final is not None:
                    self._pending = final
                self._closing = True
                self._cond.notify()
            th.join(timeout)
            self._thread = None
        self._closing = True
        if self._spinner is not None:
            self._spinner.join(timeout)
            self._spinner = None
        self._teardown()

    def _run(self) -> None:
        msg = self._msg_t()
        stamped = self.message == TWIST_STAMPED
        if stamped:
            msg.header.frame_id = self.frame_id
        twist = msg.twist if stamped else msg
        while True:
            with self._cond:
                while self._pending is None and not self._closing:
                    self._cond.wait()
                item, self._pending = self._pending, None
                closing = self._closing
            if item is not None:
                twist.linear.x, twist.angular.z, stamp_ns = item
                if stamped:
                    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(
                        int(stamp_ns), 1_000_000_000
                    )
                try:
                    self._pub.publish(msg)
                    self.published += 1
                except Exception as e:  # DDS trouble must not kill the thread
                    self.errors += 1
                    self._rate_limited_warning("rclpy publish on %s failed: %r", self.topic, e)
            elif closing:
                return

    def _rate_limited_warning(self, fmt: str, *args: Any) -> None:
        now = time.monotonic()
        if now - self._last_error_log > 2.0:
            self._last_error_log = now
            log.warning(fmt, *args)

    def _teardown(self) -> None:
        if self._executor is not None:
            try:
                self._executor.shutdown(timeout_sec=1.0)
            except Exception as e:
                log.debug("executor shutdown: %r", e)
            self._executor = None
        if self._node is not None:
            for entity, destroy in (
                (self._sub, self._node.destroy_subscription),
                (self._pub, self._node.destroy_publisher),
            ):
                if entity is not None:
                    try:
                        destroy(entity)
                    except Exception as e:
                        log.debug("destroy %r: %r", entity, e)
            self._sub = self._pub = None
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
    """Publishes Twist or TwistStamped on ``cmd_vel``: CDR on a Zenoh ``key`` of damn's bus
    (``via="zenoh"``), ROS 2 over rmw_zenoh (``via="rmw_zenoh"``) or through rclpy
    (``via="rclpy"``); reads Odometry from ``odom_key`` (zenoh) or ``odom_topic``."""

    def __init__(
        self,
        *,
        via: Via = "zenoh",
        message: str = "Twist",
        frame_id: str = "base_link",
        key: str = "cmd_vel",
        odom_key: str | None = None,
        odom_topic: str | None = None,
        distro: str = "latest",
        frame: str = "odom",
        topic: str = "cmd_vel",
        node_name: str = "damn_bridge",
        namespace: str = "/",
        domain_id: int | None = None,
        qos_depth: int = 10,
        reliable: bool = True,
        zenoh_connect: list[str] | None = None,
        zenoh_listen: list[str] | None = None,
        zenoh_config: str | None = None,
    ) -> None:
        if via not in VIAS:
            raise ValueError(f"via must be 'zenoh', 'rmw_zenoh' or 'rclpy', got {via!r}")
        self.message = command_type(message)
        if via == "zenoh":
            if not key or key.startswith("/") or "*" in key:
                raise ValueError(
                    f"key must be a concrete Zenoh key without leading '/', got {key!r}"
                )
            if odom_topic:
                raise ValueError("odom_topic is a ROS 2 topic: with via='zenoh' give odom_key")
        else:
            if odom_key:
                raise ValueError(
                    f"odom_key is read over damn's Zenoh bus (via='zenoh'); with via={via!r} "
                    "give odom_topic"
                )
            if not topic or "*" in topic:
                raise ValueError(f"topic must be a ROS 2 topic name, got {topic!r}")
            if domain_id is not None and not 0 <= domain_id <= 232:
                raise ValueError(f"domain_id must be in [0, 232], got {domain_id}")
            if qos_depth < 1:
                raise ValueError(f"qos_depth must be >= 1, got {qos_depth}")
        if via != "rmw_zenoh" and (zenoh_connect or zenoh_listen or zenoh_config):
            raise ValueError("zenoh_connect, zenoh_listen and zenoh_config need via='rmw_zenoh'")
        if via == "rclpy":
            if not rclpy_available():
                raise ValueError(RCLPY_MISSING)
            if odom_topic and not _found("nav_msgs"):
                raise ValueError(NAV_MSGS_MISSING)
        else:
            if not _found("rosbags"):
                raise ValueError(ROSBAGS_MISSING.format(via=via))
        self.fqn = self.odom_fqn = ""
        if via == "rmw_zenoh":
            from bridges.drivers import rmw_zenoh

            rmw_zenoh.check_name(
                namespace if namespace.startswith("/") else "/" + namespace, "namespace"
            )
            rmw_zenoh.check_node_name(node_name)
            self.fqn = rmw_zenoh.resolve_topic(topic, namespace, node_name)
            if odom_topic:
                self.odom_fqn = rmw_zenoh.resolve_topic(
                    odom_topic, namespace, node_name, "odom_topic"
                )
            for name, endpoints in (
                ("zenoh_connect", zenoh_connect),
                ("zenoh_listen", zenoh_listen),
            ):
                if endpoints is not None and (
                    not isinstance(endpoints, list)
                    or not all(isinstance(e, str) and "/" in e for e in endpoints)
                ):
                    raise ValueError(
                        f"{name} must be a list of Zenoh endpoints like 'tcp/host:7447', "
                        f"got {endpoints!r}"
                    )
            if not _found("xxhash"):
                raise ValueError(XXHASH_MISSING)
        self.via: Via = via
        self.frame_id = frame_id
        self.key = key
        self.odom_key = odom_key
        self.odom_topic = odom_topic
        self.distro = distro
        self.frame = frame
        self.topic = topic
        self.node_name = node_name
        self.namespace = namespace
        self.domain_id = domain_id
        self.qos_depth = qos_depth
        self.reliable = reliable
        self.zenoh_connect = zenoh_connect
        self.zenoh_listen = zenoh_listen
        self.zenoh_config = zenoh_config
        self._ctx: VehicleDriverContext | None = None
        self._store: Any = None
        self._pub: RawPublisher | None = None
        self._odom: RawSubscription | None = None
        self._rclpy: RclpyTwistPublisher | None = None
        self._rmw: RmwNode | None = None
        self._rmw_pub: RmwPublisher | None = None
        self._rmw_sub: RmwSubscription | None = None
        if via == "rclpy":
            self._rclpy = RclpyTwistPublisher(
                topic=topic,
                node_name=node_name,
                domain_id=domain_id,
                qos_depth=qos_depth,
                reliable=reliable,
                message=self.message,
                frame_id=frame_id,
                namespace="" if namespace == "/" else namespace,
                odom_topic=odom_topic,
            )
        self._rclpy_open = False
        self.sent = 0
        self.odom_in = 0
        self.odom_bad = 0
        self._last_bad_log = 0.0

    # ------------------------------------------------------------------ lifecycle

    async def open(self, ctx: VehicleDriverContext) -> None:
        self._ctx = ctx
        if self._rclpy is not None:
            await asyncio.to_thread(self._rclpy.start)
            self._rclpy_open = True
            return
        self._store = typestore(self.distro)
        if self.via == "rmw_zenoh":
            await asyncio.to_thread(self._open_rmw)
            return
        self._pub = ctx.bus.transport.publisher(self.key, kind="command")
        if self.odom_key:
            self._odom = ctx.bus.transport.subscribe(self.odom_key, delivery="latest")

    def _open_rmw(self) -> None:
        from bridges.drivers import rmw_zenoh as rz

        domain = rz.domain_from_env(self.domain_id)
        node = rz.RmwNode(
            name=self.node_name,
            namespace=self.namespace if self.namespace.startswith("/") else "/" + self.namespace,
            domain_id=domain,
            connect=self.zenoh_connect if self.zenoh_connect is not None else rz.DEFAULT_CONNECT,
            listen=self.zenoh_listen if self.zenoh_listen is not None else rz.DEFAULT_LISTEN,
            config_file=self.zenoh_config or _env_config(),
        )
        try:
            qos = rz.qos_keyexpr(reliable=self.reliable, depth=self.qos_depth)
            self._rmw_pub = node.publisher(
                self.fqn, self.message, rz.type_hash(self._store, self.message), qos
            )
            if self.odom_fqn:
                self._rmw_sub = node.subscription(
                    self.odom_fqn,
                    ODOMETRY,
                    rz.type_hash(self._store, ODOMETRY),
                    rz.qos_keyexpr(reliable=False, depth=self.qos_depth),
                )
        except Exception:
            node.close()
            raise
        self._rmw = node
        log.info(
            "rmw_zenoh node %s (session %s) publishing on %s%s",
            self.node_name,
            node.zid,
            self._rmw_pub.key,
            f", Odometry from {self._rmw_sub.key}" if self._rmw_sub is not None else "",
        )

    def _encode(self, speed: float, curvature: float, now_ns: int) -> bytes:
        return encode_command(
            self._store, self.message, speed, speed * curvature, now_ns, self.frame_id
        )

    def send(self, command: DriveCommand, now_ns: int) -> None:
        """``command`` as a Twist (linear.x = speed m/s, angular.z = speed * curvature
        rad/s, REP-103), stamped ``now_ns`` in a TwistStamped. Never blocks."""
        curvature, speed = command.curvature, command.speed
        if self._rclpy is not None:
            if self._rclpy_open:
                self._rclpy.post(speed, speed * curvature, now_ns)
                self.sent += 1
            return
        if self._rmw_pub is not None:
            self._rmw_pub.put(self._encode(speed, curvature, now_ns))
            self.sent += 1
            return
        if self._pub is None:
            return
        self._pub.put(self._encode(speed, curvature, now_ns))
        self.sent += 1

    def poll_state(self) -> VehicleState | None:
        if self._ctx is None:
            return None
        msg: Any = None
        data: bytes | None = None
        if self._rclpy is not None:
            msg = self._rclpy.take_odometry() if self._rclpy_open else None
            if msg is None:
                return None
        elif self._rmw_sub is not None:
            got = self._rmw_sub.take()
            if got is None:
                return None
            data = got[0]
        elif self._odom is not None:
            pending = self._odom.inbox.drain()
            if not pending:
                return None
            data = pending[-1][1]
        else:
            return None
        try:
            if msg is None:
                msg = self._store.deserialize_cdr(data, ODOMETRY)
            state = odometry_to_state(msg, self._ctx.clock.now_ns(), self.frame)
            state.check()
        except Exception as e:  # garbage from the network: count, log rarely, drop
            self.odom_bad += 1
            now = time.monotonic()
            if now - self._last_bad_log > 2.0:
                self._last_bad_log = now
                log.warning("dropped bad Odometry on %s: %r", self._odom_source(), e)
            return None
        self.odom_in += 1
        return state

    def _odom_source(self) -> str:
        return str(self.odom_key or self.odom_topic)

    def _handed_over(self) -> bool:
        return self._ctx is not None and self._ctx.handed_over()

    def _stop_now_ns(self) -> int:
        return self._ctx.clock.now_ns() if self._ctx is not None else time.time_ns()

    async def close(self) -> None:
        last_stop = not self._handed_over()  # a replacement drives: no last stop from here
        if self._rclpy is not None:
            if self._rclpy_open:
                self._rclpy_open = False
                final = (0.0, 0.0, self._stop_now_ns()) if last_stop else None
                await asyncio.to_thread(self._rclpy.stop, final)
            return
        if self._rmw is not None:
            node, self._rmw = self._rmw, None
            if last_stop and self._rmw_pub is not None:
                self._rmw_pub.put(self._encode(0.0, 0.0, self._stop_now_ns()))
            self._rmw_pub = self._rmw_sub = None
            await asyncio.to_thread(node.close)
            return
        if self._pub is not None:
            if last_stop:
                self._pub.put(self._encode(0.0, 0.0, self._stop_now_ns()))
            self._pub.close()
            self._pub = None
        if self._odom is not None:
            self._odom.close()
            self._odom = None

    def info(self) -> dict[str, str]:
        out = {"via": self.via, "message": self.message, "sent": str(self.sent)}
        if self._rclpy is not None:
            r = self._rclpy
            out.update(
                topic=r.resolved_topic,
                published=str(r.published),
                dropped=str(r.dropped),
                publish_errors=str(r.errors),
                subscribers=str(r.subscribers()),
            )
        elif self.via == "rmw_zenoh":
            out["topic"] = self.fqn
            if self._rmw_pub is not None:
                out.update(key=self._rmw_pub.key, seq=str(self._rmw_pub.seq))
            if self._rmw is not None:
                out["zid"] = self._rmw.zid
            if self._rmw_sub is not None:
                out.update(
                    odom_key=self._rmw_sub.key,
                    odom_no_attachment=str(self._rmw_sub.no_attachment),
                    odom_bad_attachment=str(self._rmw_sub.bad_attachment),
                )
        else:
            out["key"] = self.key
        if self.odom_key or self.odom_topic:
            out.update(odom_in=str(self.odom_in), odom_bad=str(self.odom_bad))
        return out


def _env_config() -> str | None:
    """rmw_zenoh's ``ZENOH_SESSION_CONFIG_URI`` (a file path), when set."""
    return os.environ.get("ZENOH_SESSION_CONFIG_URI") or None
