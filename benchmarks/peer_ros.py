"""The chain on ROS 2 (rclpy, Fast DDS): nodes and their orchestration.

What a ROS developer would write for the same system, with the application logic of
:mod:`benchmarks.peer_common` (so only the runtime and the middleware differ from damn's
chain), in two configurations: one process per node (:class:`RosChain`), and every node
of the chain in one process on one executor (:class:`RosContainer`, :func:`ros_container`:
what stands in for a component container with intra-process communication in Python):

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
arbiter,bridge,recorder,container} ...``.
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
    """A node on the default context (:func:`_spin` initialises it)."""
    import rclpy

    if not rclpy.ok():
        rclpy.init()
    return rclpy.create_node(name)


EXECUTORS = ("events", "single", "multi")


def _executor(kind: str) -> Any:
    """``events``: the EventsExecutor (C++, rclpy.experimental); ``single``: the
    SingleThreadedExecutor; ``multi``: the MultiThreadedExecutor (2 threads, one per core)."""
    from rclpy.executors import MultiThreadedExecutor, SingleThreadedExecutor
    from rclpy.experimental.events_executor import EventsExecutor

    if kind == "events":
        return EventsExecutor()
    if kind == "single":
        return SingleThreadedExecutor()
    return MultiThreadedExecutor(num_threads=2)


def _spin(nodes: list[Any], executor: str = "events") -> None:
    """Run ``nodes`` on one executor until SIGTERM/SIGINT (rclpy handles both)."""
    import rclpy
    from rclpy.executors import ExternalShutdownException

    ex = _executor(executor)
    for node in nodes:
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
        for node in nodes:
            with contextlib.suppress(Exception):
                node.destroy_node()
        rclpy.try_shutdown()


def ros_behavior(name: str, kind: str, desired: float, seed: int) -> None:
    _spin([behavior_node(name, kind, desired, seed)])


def behavior_node(name: str, kind: str, desired: float, seed: int = 1) -> Any:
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
    return node


def ros_arbiter(n: int, mode: str) -> None:
    _spin([arbiter_node(n, mode)])


def arbiter_node(n: int, mode: str) -> Any:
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
    return node


def ros_bridge(mode: str) -> None:
    _spin([bridge_node(mode)])


def bridge_node(mode: str) -> Any:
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
    return node


def ros_recorder() -> None:
    _spin([recorder_node()])


def recorder_node() -> Any:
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
    return node


def ros_container(n: int, mode: str, executor: str, recorder: bool) -> None:
    """The whole chain in one process, on one executor: what a ROS developer does in
    Python for "one component container with intra-process communication".

    rclpy has no intra-process manager (``use_intra_process_comms`` is rclcpp's; rclpy
    9.1.2 has no such option): messages are still serialised. The nodes share the
    process's context, hence one Fast DDS participant, whose intra-process delivery
    (``INTRAPROCESS_FULL``, Fast DDS's default) hands each sample from the writer to the
    readers in the same process without a transport.
    """
    from benchmarks.chain import background_desired

    nodes = [recorder_node()] if recorder else []
    nodes += [
        bridge_node(mode),
        behavior_node(SPEED_BEHAVIOR, "speed", 0.0),
        behavior_node(PROBE, "probe", 0.0, seed=1),
    ]
    for i, name in enumerate(background_names(n), start=1):
        nodes.append(behavior_node(name, "bump", background_desired(i)))
    nodes.append(arbiter_node(n, mode))
    _spin(nodes, executor)


def child_main(argv: list[str] | None = None) -> None:
    prog = "python -m benchmarks.peer_ros"
    args = sys.argv[1:] if argv is None else argv
    if args[:1] == ["container"]:
        import argparse

        from benchmarks.chain import MODES

        ap = argparse.ArgumentParser(prog=f"{prog} container")
        ap.add_argument("--n", type=int, default=1)
        ap.add_argument("--mode", choices=MODES, default="rate")
        ap.add_argument("--executor", choices=EXECUTORS, default="events")
        ap.add_argument("--no-recorder", dest="recorder", action="store_false")
        a = ap.parse_args(args[1:])
        ros_container(a.n, a.mode, a.executor, a.recorder)
        return
    run_role(prog, args, ros_behavior, ros_arbiter, ros_bridge, ros_recorder)


# --------------------------------------------------------------------------- orchestration


def ros_env(domain_offset: int = 0) -> dict[str, str]:
    """The children's environment: Fast DDS, a domain id of this run's own."""
    return peer_env(
        ("ROS_", "RMW_", "FASTDDS_"),
        ROS_DOMAIN_ID=str(10 + (os.getpid() + domain_offset) % 90),
        RMW_IMPLEMENTATION="rmw_fastrtps_cpp",
    )


class RosChain:
    """The ROS 2 processes of the chain, in a network namespace, and the recorder's feed.

    Behaviors are started once and added as N grows; the arbiter restarts per (N, mode).
    """

    def __init__(self, kids: Children, netns: Any) -> None:
        self.kids = kids
        self.netns = netns
        self.env = ros_env()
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


class RosContainer:
    """The ROS 2 chain as one process per (N, mode): every node in it, on one executor.

    With ``recorder_inside`` (the default) the recorder is one more node of the process;
    otherwise it is a process of its own, as in :class:`RosChain` (and as damn's bench
    recorder is), started once. CPU is counted for the whole process (group
    ``container``): one executor thread runs every node, so it cannot be split.
    """

    def __init__(
        self, kids: Children, netns: Any, executor: str = "events", recorder_inside: bool = True
    ) -> None:
        self.kids = kids
        self.netns = netns
        self.executor = executor
        self.recorder_inside = recorder_inside
        self.env = ros_env(domain_offset=1)  # apart from RosChain's, should one linger
        self.python = str(ROS_VENV / "bin" / "python")
        self.recorder: subprocess.Popen[bytes] | None = None
        self.feed = Feed()  # the separate recorder's
        self._readers: list[threading.Thread] = []

    def _spawn(self, name: str, *args: str) -> subprocess.Popen[bytes]:
        argv = self.netns.argv(self.python, "-m", "benchmarks.peer_ros", *args)
        proc = self.kids.spawn(f"ros-{name}", argv, program=(), base_env=self.env)
        self.kids.wait_ready(proc, timeout=120)
        return proc

    def _read(self, proc: subprocess.Popen[bytes], feed: Feed) -> threading.Thread:
        def read() -> None:
            assert proc.stdout is not None
            for raw in proc.stdout:
                feed.line(raw)

        t = threading.Thread(target=read, daemon=True)
        t.start()
        self._readers.append(t)
        return t

    def measure(self, n: int, mode: str, window_s: float) -> dict[str, Any]:
        from benchmarks.chain import stop_all

        args = ["container", "--n", str(n), "--mode", mode, "--executor", self.executor]
        if not self.recorder_inside:
            args.append("--no-recorder")
            if self.recorder is None:
                self.recorder = self._spawn("container-recorder", "recorder")
                self._read(self.recorder, self.feed)
        proc = self._spawn(f"container-{n}-{mode}", *args)
        feed = self.feed
        reader = None
        groups = {"container": [proc.pid]}
        if self.recorder_inside:
            feed = Feed()
            reader = self._read(proc, feed)
        else:
            assert self.recorder is not None
            groups["recorder"] = [self.recorder.pid]
        try:
            return measure_window(
                feed,
                n,
                mode,
                window_s,
                procs=lambda: groups,
                alive=lambda: proc.poll() is None,
                what="ROS container",
            )
        finally:
            stop_all(self.kids, [proc])
            if reader is not None:
                reader.join(timeout=5)

    def close(self) -> None:
        from benchmarks.chain import stop_all

        if self.recorder is not None:
            stop_all(self.kids, [self.recorder])
            self.recorder = None
        for t in self._readers:
            t.join(timeout=5)


if __name__ == "__main__":
    child_main()
