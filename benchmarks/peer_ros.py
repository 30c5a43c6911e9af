"""The chain on ROS 2 (rclpy, Fast DDS): nodes and their orchestration.

What a ROS developer would write for the same system, one process per node, with the
application logic of :mod:`benchmarks.peer_common` (so only the runtime and the
middleware differ from damn's chain):

- every message is the damn wire message (msgspec, float32 vote arrays) carried in a
  ``std_msgs/UInt8MultiArray``; one topic per behavior (``/chain/votes/turn/<name>``,
  as damn's keys);
- ROS defaults: QoS reliable, keep-last 10; the EventsExecutor (the fast one); timers
  on the ROS clock (wall time). On-arrival mode cycles in the vote callback, at most
  every 2 ms (a one-shot timer defers the early ones), with a 50 Hz fallback.

The processes run inside a private network namespace with only loopback (Fast DDS
discovers by multicast on every interface; the namespace gets a multicast route on
``lo``) and a domain id of their own. Fast DDS also moves data through shared memory
between processes on one host (its default), which a namespace does not separate; the
domain id keeps its segments apart from any other run.

Child roles (in ``.venv-peers-ros2``): ``python -m benchmarks.peer_ros {behavior,
arbiter,bridge,recorder} ...``.
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import threading
import time
from typing import Any

from benchmarks import ROOT, Children
from benchmarks.chain import ARBITER_RATE_HZ, PROBE, SPEED_BEHAVIOR, background_names
from benchmarks.peer_common import (
    VOTE_RATE_HZ,
    ArbiterLogic,
    BridgeLogic,
    Feed,
    ProbeSchedule,
    RecorderLogic,
    VoteSender,
    measure_window,
    peer_env,
    run_role,
)

ROS_VENV = ROOT / ".venv-peers-ros2"
TOPIC = "/chain"


def topic(*parts: str) -> str:
    return "/".join((TOPIC, *parts))


# --------------------------------------------------------------------------- ROS 2 nodes


def _qos() -> Any:
    from rclpy.qos import QoSProfile

    return QoSProfile(depth=10)  # reliable, keep last 10: the ROS default


def _msg(data: bytes) -> Any:
    from std_msgs.msg import UInt8MultiArray

    m = UInt8MultiArray()
    m.data = data
    return m


def _node(name: str) -> Any:
    import rclpy

    rclpy.init()
    return rclpy.create_node(name)


def _spin(node: Any) -> None:
    """Run ``node`` on the EventsExecutor until SIGTERM/SIGINT (rclpy handles both)."""
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.experimental import EventsExecutor

    ex = EventsExecutor()
    ex.add_node(node)
    sys.stdout.write("ready\n")
    sys.stdout.flush()
    try:
        # EventsExecutor.spin() of rclpy 9.1.2 busy-waits (a full core) and never sees
        # SIGTERM; spin_once() in a loop sleeps in the executor and stops on shutdown.
        while rclpy.ok():
            ex.spin_once(timeout_sec=0.5)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        with contextlib.suppress(Exception):
            ex.shutdown()
        with contextlib.suppress(Exception):
            node.destroy_node()
        rclpy.try_shutdown()


def ros_behavior(name: str, kind: str, desired: float, seed: int) -> None:
    """A turn behavior (``probe`` or ``bump``) or the fixed speed behavior."""
    from std_msgs.msg import UInt8MultiArray

    node = _node(f"b_{name}")
    sender = VoteSender(name)
    node.create_subscription(UInt8MultiArray, topic("state", "vehicle"), lambda m: None, _qos())
    arb = "speed" if kind == "speed" else "turn"
    pub = node.create_publisher(UInt8MultiArray, topic("votes", arb, name), _qos())
    if kind == "speed":
        node.create_timer(1.0 / VOTE_RATE_HZ, lambda: pub.publish(_msg(sender.speed())))
    elif kind == "bump":
        shape = sender.bump(desired)
        node.create_timer(1.0 / VOTE_RATE_HZ, lambda: pub.publish(_msg(sender.turn(shape))))
    else:  # the probe: a one-shot timer per change, random intervals
        probe = ProbeSchedule(sender, seed)
        holder: dict[str, Any] = {"timer": None}

        def fire() -> None:
            node.destroy_timer(holder["timer"])
            pub.publish(_msg(probe.next_vote()))
            holder["timer"] = node.create_timer(probe.interval(), fire)

        holder["timer"] = node.create_timer(probe.interval(), fire)
    _spin(node)


def ros_arbiter(n: int, mode: str) -> None:
    """The drive arbiter of :class:`damn.arbiter.ArbiterNode`, as an rclpy node."""
    from std_msgs.msg import UInt8MultiArray

    node = _node("drive")
    logic = ArbiterLogic(n, mode)
    qos = _qos()
    pubs = {
        "cmd_turn": topic("cmd", "turn"),
        "cmd_speed": topic("cmd", "speed"),
        "report_turn": topic("report", "turn"),
        "report_speed": topic("report", "speed"),
        "drive": topic("cmd", "drive"),
    }
    publishers = {k: node.create_publisher(UInt8MultiArray, t, qos) for k, t in pubs.items()}
    deferred: dict[str, Any] = {"timer": None}

    def cycle() -> None:
        for out, data in logic.cycle():
            publishers[out].publish(_msg(data))

    def run_deferred() -> None:
        node.destroy_timer(deferred["timer"])
        deferred["timer"] = None
        cycle()

    def on_vote(i: int, source: str) -> Any:
        def cb(m: Any) -> None:
            delay = logic.offer(i, source, bytes(m.data))
            if delay == 0.0:
                cycle()
            elif delay is not None and deferred["timer"] is None:
                deferred["timer"] = node.create_timer(delay, run_deferred)

        return cb

    for i, arb in enumerate(("turn", "speed")):
        for source in logic.sources[i]:
            key = topic("votes", arb, source)
            node.create_subscription(UInt8MultiArray, key, on_vote(i, source), qos)

    def tick() -> None:
        if logic.tick_due():
            cycle()

    node.create_timer(1.0 / ARBITER_RATE_HZ, tick)
    _spin(node)


def ros_bridge(mode: str) -> None:
    """The vehicle bridge's control cycle, as an rclpy node."""
    from std_msgs.msg import UInt8MultiArray

    node = _node("bridge")
    logic = BridgeLogic(mode)
    qos = _qos()
    pub = node.create_publisher(UInt8MultiArray, topic("hw", "vehicle", "cmd"), qos)

    def on_drive(m: Any) -> None:
        now = logic.on_drive(bytes(m.data))
        if now is not None:
            pub.publish(_msg(now))

    node.create_subscription(UInt8MultiArray, topic("cmd", "drive"), on_drive, qos)
    node.create_timer(logic.period, lambda: pub.publish(_msg(logic.cycle())))
    _spin(node)


def ros_recorder() -> None:
    """Stands in for the actuator; prints one line per command / probe vote received."""
    from std_msgs.msg import UInt8MultiArray

    node = _node("recorder")
    logic = RecorderLogic()
    write = sys.stdout.write
    qos = _qos()
    for tag, key in (("a", topic("hw", "vehicle", "cmd")), ("d", topic("cmd", "drive"))):
        node.create_subscription(
            UInt8MultiArray,
            key,
            lambda m, tag=tag: write(logic.command(tag, bytes(m.data))),
            qos,
        )
    node.create_subscription(
        UInt8MultiArray,
        topic("votes", "turn", PROBE),
        lambda m: write(logic.probe(bytes(m.data))),
        qos,
    )
    node.create_timer(0.01, sys.stdout.flush)
    _spin(node)


def child_main(argv: list[str] | None = None) -> None:
    run_role(
        "python -m benchmarks.peer_ros", argv, ros_behavior, ros_arbiter, ros_bridge, ros_recorder
    )


# --------------------------------------------------------------------------- orchestration


class RosChain:
    """The ROS 2 processes of the chain, in a network namespace, and the recorder's feed.

    Behaviors are started once and added as N grows; the arbiter restarts per (N, mode).
    """

    def __init__(self, kids: Children, netns: Any) -> None:
        self.kids = kids
        self.netns = netns
        self.env = peer_env(
            ("ROS_", "RMW_", "FASTDDS_"),
            ROS_DOMAIN_ID=str(10 + os.getpid() % 90),
            RMW_IMPLEMENTATION="rmw_fastrtps_cpp",
        )
        self.python = str(ROS_VENV / "bin" / "python")
        self.feed = Feed()
        self.behaviors: dict[str, subprocess.Popen[bytes]] = {}
        self.fixed: list[subprocess.Popen[bytes]] = []
        self.bridge_mode = "rate"
        self._reader: threading.Thread | None = None

    def _spawn(self, name: str, *args: str) -> subprocess.Popen[bytes]:
        argv = self.netns.argv(self.python, "-m", "benchmarks.peer_ros", *args)
        return self.kids.spawn(f"ros-{name}", argv, program=(), base_env=self.env)

    def _ready(self, procs: list[subprocess.Popen[bytes]], timeout: float = 60.0) -> None:
        for p in procs:
            self.kids.wait_ready(p, timeout=timeout)

    def start_fixed(self) -> None:
        rec = self._spawn("recorder", "recorder")
        self._ready([rec])
        self.fixed.append(rec)
        self._reader = threading.Thread(target=self._read, args=(rec,), daemon=True)
        self._reader.start()
        self.fixed.append(self._spawn("bridge", "bridge"))
        self.fixed.append(
            self._spawn("speed", "behavior", "--name", SPEED_BEHAVIOR, "--kind", "speed")
        )
        self.behaviors[PROBE] = self._spawn(
            "probe", "behavior", "--name", PROBE, "--kind", "probe", "--seed", "1"
        )
        self._ready([*self.fixed[1:], self.behaviors[PROBE]])
        end = time.monotonic() + 60
        while not self.feed.act:
            if time.monotonic() > end:
                raise RuntimeError("no ROS bridge command reached the recorder")
            time.sleep(0.02)

    def _read(self, proc: subprocess.Popen[bytes]) -> None:
        assert proc.stdout is not None
        for raw in proc.stdout:
            self.feed.line(raw)

    def grow(self, n: int) -> None:
        from benchmarks.chain import background_desired

        new = []
        for i, name in enumerate(background_names(n), start=1):
            if name not in self.behaviors:
                self.behaviors[name] = self._spawn(
                    name, "behavior", "--name", name, "--desired", str(background_desired(i))
                )
                new.append(self.behaviors[name])
        self._ready(new, timeout=120)

    def _ensure_bridge(self, mode: str) -> None:
        """Restart the bridge if ``mode`` wants the other bridge setting (as damn's chain)."""
        from benchmarks.chain import bridge_on_arrival, stop_all

        if bridge_on_arrival(self.bridge_mode) == bridge_on_arrival(mode):
            return
        stop_all(self.kids, self.fixed[1:2])
        self.fixed[1] = self._spawn(f"bridge-{mode}", "bridge", "--mode", mode)
        self.bridge_mode = mode
        self._ready(self.fixed[1:2])

    def measure(self, n: int, mode: str, window_s: float) -> dict[str, Any]:
        from benchmarks.chain import stop_all

        self._ensure_bridge(mode)
        arb = self._spawn(f"arbiter-{n}-{mode}", "arbiter", "--n", str(n), "--mode", mode)
        try:
            self._ready([arb])
            return measure_window(
                self.feed,
                n,
                mode,
                window_s,
                procs=lambda: {
                    "arbiter": [arb.pid],
                    "bridge": [self.fixed[1].pid],
                    "behaviors": [p.pid for p in self.behaviors.values()] + [self.fixed[2].pid],
                    "recorder": [self.fixed[0].pid],
                },
                alive=lambda: arb.poll() is None,
                what="ROS chain",
            )
        finally:
            stop_all(self.kids, [arb])

    def close(self) -> None:
        from benchmarks.chain import stop_all

        stop_all(self.kids, [*self.behaviors.values(), *self.fixed[1:]])
        stop_all(self.kids, self.fixed[:1])
        if self._reader is not None:
            self._reader.join(timeout=5)


if __name__ == "__main__":
    child_main()
