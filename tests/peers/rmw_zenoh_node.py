"""A ROS 2 node as rmw_zenoh puts it on Zenoh, written from rmw_zenoh's design document.

Run it with the Python that has ROS 2 Kilted (rclpy, geometry_msgs, nav_msgs)::

    python tests/peers/rmw_zenoh_node.py --listen tcp/127.0.0.1:PORT --domain 7

It plays the ROS side of the vehicle bridge's ``via="rmw_zenoh"`` path and owes
nothing to damn's code: keys, attachment and tokens follow ros2/rmw_zenoh
``docs/design.md``; type hashes are the ones ROS 2 itself generated (the
``share/<package>/msg/<Type>.json`` files its message packages install); payloads
go through ROS 2's own CDR (``rclpy.serialization``); attachments through
Zenoh's own serializer (``zenoh.ext``, what rmw_zenoh_cpp uses). A Zenoh peer
session (multicast scouting off) listening on ``--listen``:

- subscribes ``<domain>/cmd_vel/geometry_msgs::msg::dds_::<Type>_/<hash>`` and,
  for every sample, prints one JSON line ``{"cmd": ...}`` with the decoded
  command, the attachment (``seq``, ``source_ts``, ``gid``) and the key. A sample
  without an attachment is counted and dropped, as rmw_zenoh does
  (``{"no_attachment": n}``);
- watches liveliness tokens ``@ros2_lv/<domain>/**`` (with history) and prints
  ``{"token": ...}`` parsed as rmw_zenoh's graph cache parses them
  (``{"bad_token": key}`` when it could not);
- publishes ``nav_msgs/msg/Odometry`` on ``<domain>/odom/...`` at ``--odom-hz``
  with its attachment and an ``MP`` token of its own: ``pose.position.x`` counts
  up by 0.01 from 0; every 5th period it also puts a sample with x = -999 and no
  attachment (an rmw_zenoh subscriber must drop it), every 7th a garbage payload
  with a valid attachment.

SIGTERM or SIGINT ends it.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

import zenoh  # noqa: TID251 - a peer of its own, not damn code
import zenoh.ext as zext  # noqa: TID251
from rclpy.serialization import deserialize_message, serialize_message

ADMIN = "@ros2_lv"


def ros_hash(typename: str) -> str:
    """The RIHS01 hash ROS 2 generated for ``typename`` (its installed type description)."""
    pkg, sub, name = typename.split("/")
    path = Path(sys.prefix) / "share" / pkg / sub / f"{name}.json"
    data = json.loads(path.read_text())
    for entry in data["type_hashes"]:
        if entry["type_name"] == typename:
            return str(entry["hash_string"])
    raise LookupError(typename)


def dds_name(typename: str) -> str:
    pkg, sub, name = typename.split("/")
    return f"{pkg}::{sub}::dds_::{name}_"


def topic_key(domain: int, fqn: str, typename: str) -> str:
    """design.md: ``<domain_id>/<fully_qualified_name>/<type_name>/<type_hash>``."""
    return f"{domain}/{fqn.strip('/')}/{dds_name(typename)}/{ros_hash(typename)}"


def parse_token(key: str) -> dict[str, Any] | None:
    """A liveliness token as design.md's "Graph Cache" section lays it out, or None."""
    parts = key.split("/")
    if len(parts) < 9 or parts[0] != ADMIN or any(not p for p in parts):
        return None
    kind = parts[5]
    if kind not in ("NN", "MP", "MS", "SS", "SC"):
        return None

    def demangle(s: str) -> str:
        return s.replace("%", "/")

    out: dict[str, Any] = {
        "domain": int(parts[1]),
        "zid": parts[2],
        "node_id": parts[3],
        "id": parts[4],
        "kind": kind,
        "enclave": demangle(parts[6]),
        "namespace": demangle(parts[7]),
        "node": demangle(parts[8]),
    }
    if kind == "NN":
        return out if len(parts) == 9 and parts[3] == parts[4] else None
    if len(parts) != 13:
        return None
    qos = parts[12].split(":")
    if len(qos) != 6 or len(qos[2].split(",")) != 2:
        return None
    out.update(topic=demangle(parts[9]), type=demangle(parts[10]), hash=parts[11], qos=parts[12])
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--listen", required=True, help="Zenoh endpoint to listen on")
    ap.add_argument("--domain", type=int, default=0)
    ap.add_argument("--message", default="geometry_msgs/msg/TwistStamped")
    ap.add_argument("--odom-hz", type=float, default=20.0)
    args = ap.parse_args(argv)

    from geometry_msgs.msg import Twist, TwistStamped
    from nav_msgs.msg import Odometry

    cmd_type = TwistStamped if args.message.endswith("TwistStamped") else Twist
    lock = threading.Lock()

    def emit(obj: dict[str, Any]) -> None:
        with lock:
            sys.stdout.write(json.dumps(obj) + "\n")
            sys.stdout.flush()

    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"peer"')
    cfg.insert_json5("listen/endpoints", json.dumps([args.listen]))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(cfg)
    zid = str(session.zid())
    domain = args.domain
    no_attachment = 0

    def on_cmd(sample: Any) -> None:
        nonlocal no_attachment
        if sample.attachment is None:  # rmw_zenoh: "Unable to obtain attachment", dropped
            no_attachment += 1
            emit({"no_attachment": no_attachment})
            return
        seq, source_ts, gid = zext.z_deserialize(
            tuple[zext.Int64, zext.Int64, bytes], sample.attachment
        )
        msg = deserialize_message(sample.payload.to_bytes(), cmd_type)
        twist = msg.twist if cmd_type is TwistStamped else msg
        out: dict[str, Any] = {
            "key": str(sample.key_expr),
            "lx": twist.linear.x,
            "ly": twist.linear.y,
            "lz": twist.linear.z,
            "ax": twist.angular.x,
            "ay": twist.angular.y,
            "az": twist.angular.z,
            "seq": int(seq),
            "source_ts": int(source_ts),
            "gid": bytes(gid).hex(),
            "received_ns": time.time_ns(),
        }
        if cmd_type is TwistStamped:
            out["frame_id"] = msg.header.frame_id
            out["stamp_ns"] = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        emit({"cmd": out})

    def on_token(sample: Any) -> None:
        key = str(sample.key_expr)
        parsed = parse_token(key)
        alive = sample.kind == zenoh.SampleKind.PUT
        if parsed is None:
            emit({"bad_token": key})
        else:
            emit({"token": parsed, "key": key, "alive": alive})

    cmd_key = topic_key(domain, "/cmd_vel", args.message)
    odom_key = topic_key(domain, "/odom", "nav_msgs/msg/Odometry")
    sub = session.declare_subscriber(cmd_key, on_cmd)
    watch = session.liveliness().declare_subscriber(f"{ADMIN}/{domain}/**", on_token, history=True)
    node_tok = session.liveliness().declare_token(f"{ADMIN}/{domain}/{zid}/0/0/NN/%/%/odom_source")
    pub_token_key = (
        f"{ADMIN}/{domain}/{zid}/0/1/MP/%/%/odom_source/%odom/"
        f"{dds_name('nav_msgs/msg/Odometry')}/{ros_hash('nav_msgs/msg/Odometry')}/::,10:,:,:,,"
    )
    pub_tok = session.liveliness().declare_token(pub_token_key)
    pub = session.declare_publisher(odom_key)
    gid = os.urandom(16)
    emit({"ready": True, "cmd_key": cmd_key, "odom_key": odom_key, "zid": zid})

    stopping = threading.Event()

    def stop(_sig: int, _frame: Any) -> None:
        stopping.set()

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    odom = Odometry()
    odom.header.frame_id = "odom"
    odom.child_frame_id = "base_link"
    odom.pose.pose.orientation.w = 1.0
    period = 1.0 / args.odom_hz
    seq = 0
    tick = 0
    next_t = time.monotonic()
    while not stopping.is_set():
        tick += 1
        seq += 1
        odom.pose.pose.position.x = round(0.01 * tick, 6)
        odom.twist.twist.linear.x = 0.5
        odom.twist.twist.angular.z = 0.1
        att = zext.z_serialize((zext.Int64(seq), zext.Int64(time.time_ns()), gid))
        pub.put(serialize_message(odom), attachment=att)
        if tick % 5 == 0:
            bad = Odometry()
            bad.pose.pose.position.x = -999.0
            bad.pose.pose.orientation.w = 1.0
            pub.put(serialize_message(bad))  # no attachment
        if tick % 7 == 0:
            seq += 1
            att = zext.z_serialize((zext.Int64(seq), zext.Int64(time.time_ns()), gid))
            pub.put(b"\x00\x01\x00\x00garbage", attachment=att)
        next_t += period
        delay = next_t - time.monotonic()
        if delay > 0:
            stopping.wait(delay)  # the publishing rate (and a prompt exit on SIGTERM)
        else:
            next_t = time.monotonic()
    for entity in (pub, pub_tok, node_tok, watch, sub):
        entity.undeclare()
    session.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
