"""The ROS 2 driver through real rclpy (``via="rclpy"``) against a real ROS 2 subscriber.

Everything runs inside a private network namespace that has only ``lo`` (Fast DDS
and Zenoh would otherwise discover peers on every interface): a rclpy subscriber
on ``cmd_vel`` printing each Twist as a JSON line, a damn Zenoh router, the vehicle
bridge with ``driver="ros2", via="rclpy"``, and ``damn pub`` sending DriveCommands.
The test process itself stays outside and only reads the processes' output files.
The second integration test swaps the subscriber for a ROS 2 node that takes
``geometry_msgs/TwistStamped`` (as ros2_control's diff_drive_controller does from
Jazzy on) and publishes ``nav_msgs/Odometry``, which the bridge republishes as
VehicleState (``damn echo`` prints them).

Needs the ``ros2-rclpy`` extra (skipped without it) and root (``ip netns``).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import secrets
import signal
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from bridges.drivers import ros2
from bridges.drivers.ros2 import RCLPY_MISSING, RclpyTwistPublisher, Ros2Driver

from damn.settings import ZenohSettings

from .conftest import free_port, wait_for

ROOT = Path(__file__).resolve().parent.parent
NS = "test"

SUBSCRIBER = """\
import json
import sys

import rclpy
from geometry_msgs.msg import Twist
from rclpy.executors import ExternalShutdownException


def main() -> None:
    rclpy.init()
    node = rclpy.create_node("twist_probe")

    def on_twist(m: Twist) -> None:
        print(json.dumps({
            "lx": m.linear.x, "ly": m.linear.y, "lz": m.linear.z,
            "ax": m.angular.x, "ay": m.angular.y, "az": m.angular.z,
        }), flush=True)

    node.create_subscription(Twist, sys.argv[1], on_twist, 10)
    print(json.dumps({"ready": True}), flush=True)
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass


main()
"""


class Namespace:
    """A private network namespace with only ``lo`` up, and the processes started in it."""

    def __init__(self, name: str, tmp: Path) -> None:
        self.name = name
        self.tmp = tmp
        self.procs: dict[str, subprocess.Popen[bytes]] = {}

    def spawn(self, label: str, args: list[str], env: dict[str, str]) -> Path:
        """Run ``python ARGS`` in the namespace; its output goes to ``TMP/LABEL.log``."""
        out = self.tmp / f"{label}.log"
        with out.open("wb") as fh:
            # `ip netns exec` enters the namespace and execs: the pid is the python process
            self.procs[label] = subprocess.Popen(
                ["ip", "netns", "exec", self.name, sys.executable, *args],
                env=env,
                cwd=ROOT,
                stdin=subprocess.DEVNULL,
                stdout=fh,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )
        return out

    def stop(self, label: str, timeout: float = 10.0) -> int:
        """SIGTERM, then SIGKILL after ``timeout`` s; reap; the exit code."""
        p = self.procs[label]
        if p.poll() is None:
            os.kill(p.pid, signal.SIGTERM)
            try:
                return p.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                os.kill(p.pid, signal.SIGKILL)
        return p.wait(timeout=timeout)

    def kill_all(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                os.kill(p.pid, signal.SIGKILL)
        for p in self.procs.values():
            with contextlib.suppress(subprocess.TimeoutExpired):
                p.wait(timeout=10)


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, timeout=10)


@contextlib.contextmanager
def private_netns(tmp: Path) -> Iterator[Namespace]:
    name = f"damn-rclpy-{os.getpid()}-{secrets.token_hex(3)}"
    _ip("netns", "add", name)
    ns = Namespace(name, tmp)
    try:
        _ip("netns", "exec", name, "ip", "link", "set", "lo", "up")
        yield ns
    finally:
        ns.kill_all()
        subprocess.run(["ip", "netns", "delete", name], capture_output=True, timeout=10)


def twists(path: Path) -> list[dict[str, Any]]:
    out = []
    for line in path.read_text(errors="replace").splitlines():
        with contextlib.suppress(json.JSONDecodeError):
            obj = json.loads(line)
            if isinstance(obj, dict) and "lx" in obj:
                out.append(obj)
    return out


def ready(path: Path) -> bool:
    return '{"ready": true}' in path.read_text(errors="replace")


def is_moving(t: dict[str, Any]) -> bool:
    return bool(abs(t["lx"] - 1.0) < 1e-6 and abs(t["az"] - 0.2) < 1e-6)


def is_zero(t: dict[str, Any]) -> bool:
    return all(t[k] == 0.0 for k in ("lx", "ly", "lz", "ax", "ay", "az"))


# =========================================================================== unit: configuration


def envs(port: int, domain: str) -> tuple[dict[str, str], dict[str, str], dict[str, str]]:
    """The environments of one test: the ROS 2 side's (``ROS_DOMAIN_ID``), the hub's and
    a damn peer's (Zenoh on the namespace's loopback at ``port``)."""
    base = dict(os.environ)
    base.update(PYTHONUNBUFFERED="1", ROS_DOMAIN_ID=domain, DAMN_NS=NS, DAMN_LOG="INFO")
    hub_env = {**base, "DAMN_ZENOH": ZenohSettings.loopback(port, hub=True).to_env()}
    peer_env = {**base, "DAMN_ZENOH": ZenohSettings.loopback(port).to_env()}
    return base, hub_env, peer_env


def spawn_bridge(
    ns: Namespace, params: dict[str, Any], env: dict[str, str]
) -> tuple[Path, Callable[[], bool]]:
    """Start the vehicle bridge with ``params``: its log, and a check that raises (with
    the log) once it has exited, and is False while it runs."""
    log = ns.spawn(
        "bridge",
        [
            *("-m", "damn", "run", "bridges.vehicle:VehicleBridge"),
            *("--name", "bridge", "--params", json.dumps(params)),
        ],
        env,
    )

    def failed() -> bool:
        if ns.procs["bridge"].poll() is not None:
            raise AssertionError(f"bridge exited:\n{log.read_text()[-3000:]}")
        return False

    return log, failed


def publish_drive(ns: Namespace, env: dict[str, str], repeat: int) -> None:
    """Publish ``repeat`` drive commands (curvature 0.2, speed 1.0) at 20 Hz."""
    drive = {
        "type": "DriveCommand",
        "source": "t",
        "seq": 1,
        "stamp_ns": 0,
        "curvature": 0.2,
        "speed": 1.0,
    }
    ns.spawn(
        "pub",
        [
            *("-m", "damn", "pub", f"damn/{NS}/cmd/drive", json.dumps(drive)),
            *("--repeat", str(repeat), "--rate", "20"),
        ],
        env,
    )


async def stop_then_move(
    ns: Namespace,
    env: dict[str, str],
    log: Path,
    failed: Callable[[], bool],
    repeat: int,
    what: str,
) -> dict[str, Any]:
    """The idle bridge commands a stop every cycle (zero ``what`` messages arrive over
    DDS at the ROS 2 side logging to ``log``); with ``repeat`` drive commands published,
    a moving one arrives: linear.x and angular.z only. Returns it."""
    await wait_for(
        lambda: failed() or any(is_zero(t) for t in twists(log)),
        timeout=30,
        what=f"stop {what} from the idle bridge",
    )
    publish_drive(ns, env, repeat)
    await wait_for(
        lambda: failed() or any(is_moving(t) for t in twists(log)),
        timeout=30,
        what=f"{what} linear.x 1.0, angular.z 0.2 at the ROS 2 side",
    )
    moving = next(t for t in twists(log) if is_moving(t))
    assert (moving["ly"], moving["lz"], moving["ax"], moving["ay"]) == (0, 0, 0, 0)
    return moving


def test_rclpy_missing_names_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(ros2, "rclpy_available", lambda: False)
    with pytest.raises(ValueError, match="install the ros2-rclpy extra") as e:
        Ros2Driver(via="rclpy")
    assert str(e.value) == RCLPY_MISSING
    assert "ros-kilted-rclpy[fastrtps]" in RCLPY_MISSING
    assert "ros-kilted-geometry-msgs" in RCLPY_MISSING
    Ros2Driver(via="zenoh")  # the Zenoh path never needs rclpy
    # found but not importable (a broken install): the import in start() says the same
    monkeypatch.setitem(sys.modules, "rclpy", None)
    pub = RclpyTwistPublisher(
        topic="cmd_vel", node_name="n", domain_id=None, qos_depth=10, reliable=True
    )
    with pytest.raises(ImportError, match="install the ros2-rclpy extra"):
        pub.start()
    pub.stop()  # safe after a failed start


def test_odometry_through_rclpy_names_nav_msgs(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(ros2, "rclpy_available", lambda: True)
    monkeypatch.setattr(ros2, "_found", lambda m: m != "nav_msgs")
    with pytest.raises(ValueError, match="ros-kilted-nav-msgs"):
        Ros2Driver(via="rclpy", odom_topic="odom")
    Ros2Driver(via="rclpy")  # commands alone need no nav_msgs


@pytest.mark.parametrize(
    ("params", "match"),
    [
        ({"via": "dds"}, "via must be 'zenoh', 'rmw_zenoh' or 'rclpy', got 'dds'"),
        ({"via": "rclpy", "message": "Pose"}, "message must be 'Twist' or 'TwistStamped'"),
        ({"via": "rclpy", "odom_key": "odom"}, "with via='rclpy' give odom_topic"),
        ({"via": "rclpy", "topic": ""}, "topic must be a ROS 2 topic name, got ''"),
        ({"via": "rclpy", "domain_id": 300}, r"domain_id must be in \[0, 232\], got 300"),
        ({"via": "rclpy", "qos_depth": 0}, "qos_depth must be >= 1, got 0"),
    ],
    ids=["via", "message", "odom_key", "topic", "domain_id", "qos_depth"],
)
def test_bad_rclpy_parameters_are_refused(
    params: dict[str, Any], match: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(ros2, "rclpy_available", lambda: True)
    with pytest.raises(ValueError, match=match):
        Ros2Driver(**params)


# =========================================================================== integration


@pytest.mark.netns  # private_netns: needs root
async def test_bridge_drives_a_real_ros2_subscriber_through_rclpy(tmp_path: Path) -> None:
    pytest.importorskip("rclpy", reason="needs the ros2-rclpy extra (ros-kilted-rclpy[fastrtps])")
    pytest.importorskip("geometry_msgs", reason="needs the ros2-rclpy extra (geometry_msgs)")
    port = free_port()  # any port: the namespace has its own loopback
    domain = str(1 + secrets.randbelow(100))
    base, hub_env, peer_env = envs(port, domain)
    script = tmp_path / "sub.py"
    script.write_text(SUBSCRIBER)

    with private_netns(tmp_path) as ns:
        sub_log = ns.spawn("sub", [str(script), "cmd_vel"], base)
        await wait_for(lambda: ready(sub_log), timeout=30, what="ROS 2 subscriber ready")
        ns.spawn("router", ["-m", "damn", "router"], hub_env)
        params = {
            "driver": "ros2",
            "via": "rclpy",
            "topic": "cmd_vel",
            "domain_id": int(domain),
            "max_accel": None,
            "max_curvature_rate": None,
            "deadline_s": 0.3,
        }
        bridge_log, bridge_failed = spawn_bridge(ns, params, peer_env)

        await stop_then_move(ns, peer_env, sub_log, bridge_failed, 60, "Twist")
        pub = ns.procs["pub"]
        await wait_for(lambda: pub.poll() is not None, timeout=30, what="publisher done")
        assert pub.wait() == 0, (tmp_path / "pub.log").read_text()
        # After the commands stop, the bridge watchdog commands a stop, and keeps doing so.
        seen = twists(sub_log)
        last_moving = max(i for i, t in enumerate(seen) if is_moving(t))

        def stops_after_moving() -> int:
            return sum(1 for t in twists(sub_log)[last_moving + 1 :] if is_zero(t))

        await wait_for(
            lambda: bridge_failed() or stops_after_moving() >= 10,
            timeout=30,
            what="zero Twists after the commands stopped",
        )
        assert all(is_zero(t) for t in twists(sub_log)[-5:])
        await wait_for(
            lambda: "watchdog_stop" in bridge_log.read_text(errors="replace"),
            what="the bridge's watchdog_stop transition in its log",
        )
        # SIGTERM: a graceful exit (stop sent, rclpy node and context torn down).
        code = await asyncio.to_thread(ns.stop, "bridge")
        assert code == 0, bridge_log.read_text()[-3000:]
        ns.stop("router")
        ns.stop("sub")


STAMPED_NODE = """\
import json
import math
import sys

import rclpy
from geometry_msgs.msg import TwistStamped
from nav_msgs.msg import Odometry
from rclpy.executors import ExternalShutdownException


def main() -> None:
    rclpy.init()
    node = rclpy.create_node("base_controller")

    def on_cmd(m: TwistStamped) -> None:
        t = m.twist
        print(json.dumps({
            "lx": t.linear.x, "ly": t.linear.y, "lz": t.linear.z,
            "ax": t.angular.x, "ay": t.angular.y, "az": t.angular.z,
            "frame_id": m.header.frame_id,
            "stamp_ns": m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec,
        }), flush=True)

    node.create_subscription(TwistStamped, sys.argv[1], on_cmd, 10)
    pub = node.create_publisher(Odometry, sys.argv[2], 10)
    ticks = [0]

    def publish_odometry() -> None:
        ticks[0] += 1
        m = Odometry()
        m.header.frame_id = "odom"
        m.pose.pose.position.x = 0.01 * ticks[0]
        m.pose.pose.position.y = -2.0
        m.pose.pose.orientation.z = math.sin(0.25)  # yaw 0.5 rad
        m.pose.pose.orientation.w = math.cos(0.25)
        m.twist.twist.linear.x = 0.5
        m.twist.twist.angular.z = 0.1
        if ticks[0] % 5 == 0:
            m.pose.pose.position.x = math.nan  # must be counted and dropped, never published
        pub.publish(m)

    node.create_timer(0.05, publish_odometry)
    print(json.dumps({"ready": True}), flush=True)
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass


main()
"""


def states(path: Path) -> list[dict[str, Any]]:
    """VehicleStates printed by ``damn echo`` (one JSON object per line)."""
    out = []
    for line in path.read_text(errors="replace").splitlines():
        with contextlib.suppress(json.JSONDecodeError):
            obj = json.loads(line)
            if isinstance(obj, dict) and obj.get("type") == "VehicleState":
                out.append(obj)
    return out


@pytest.mark.netns
async def test_twist_stamped_out_and_odometry_back_through_rclpy(tmp_path: Path) -> None:
    pytest.importorskip("rclpy", reason="needs the ros2-rclpy extra (ros-kilted-rclpy[fastrtps])")
    pytest.importorskip("nav_msgs", reason="needs nav_msgs (ros-kilted-nav-msgs)")
    port = free_port()
    domain = str(101 + secrets.randbelow(100))
    base, hub_env, peer_env = envs(port, domain)
    script = tmp_path / "base_controller.py"
    script.write_text(STAMPED_NODE)

    with private_netns(tmp_path) as ns:
        node_log = ns.spawn("node", [str(script), "cmd_vel", "odom"], base)
        await wait_for(lambda: ready(node_log), timeout=30, what="ROS 2 node ready")
        ns.spawn("router", ["-m", "damn", "router"], hub_env)
        echo_log = ns.spawn(
            "echo", ["-m", "damn", "echo", f"damn/{NS}/state/vehicle", "--raw"], peer_env
        )
        params = {
            "driver": "ros2",
            "via": "rclpy",
            "message": "TwistStamped",
            "frame_id": "base_footprint",
            "odom_topic": "odom",
            "domain_id": int(domain),
            "max_accel": None,
            "max_curvature_rate": None,
            "deadline_s": 0.3,
        }
        bridge_log, bridge_failed = spawn_bridge(ns, params, peer_env)

        moving = await stop_then_move(ns, peer_env, node_log, bridge_failed, 40, "TwistStamped")
        assert moving["frame_id"] == "base_footprint"
        assert moving["stamp_ns"] > 1_600_000_000 * 10**9  # the bridge's clock, epoch ns
        stamps = [t["stamp_ns"] for t in twists(node_log)]
        assert stamps == sorted(stamps)
        # Odometry back through the rclpy subscription, republished as VehicleState;
        # the NaN ones are dropped (and logged), never published.
        await wait_for(
            lambda: bridge_failed() or len(states(echo_log)) >= 15,
            timeout=30,
            what="VehicleStates from the ROS 2 odometry",
        )
        got = states(echo_log)
        assert all(math.isfinite(s["pose"]["x"]) for s in got)
        last = got[-1]
        assert last["pose"]["y"] == -2.0
        assert last["pose"]["theta"] == pytest.approx(0.5)
        assert last["speed"] == 0.5
        assert last["curvature"] == pytest.approx(0.2)
        xs = [s["pose"]["x"] for s in got]
        assert xs[-1] > xs[0]
        await wait_for(
            lambda: "dropped bad Odometry" in bridge_log.read_text(errors="replace"),
            what="the bridge's warning about the NaN odometry",
        )
        code = await asyncio.to_thread(ns.stop, "bridge")
        assert code == 0, bridge_log.read_text()[-3000:]
        for label in ("echo", "router", "node"):
            ns.stop(label)
