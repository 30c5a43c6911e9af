"""ROS 2 over rmw_zenoh (``via="rmw_zenoh"``): keys, type hashes, attachment, tokens, and a
bridge process driving a ROS 2 node written from rmw_zenoh's design document.

Independent references: ROS 2's own type hashes (the ``share/<pkg>/msg/*.json``
type descriptions its Kilted packages install), the design document's examples,
``pamoja-ros2`` (another rmw_zenoh key assembler, from PyPI), Zenoh's own
serializer for the attachment, and ROS 2's own CDR (``rclpy.serialization``) in
the peer ``tests/peers/rmw_zenoh_node.py``. Not checked against ``rmw_zenoh_cpp``,
which does not install here.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import secrets
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from bridges.drivers import rmw_zenoh as rz
from bridges.drivers.ros2 import ODOMETRY, TWIST, TWIST_STAMPED, Ros2Driver, encode_twist, typestore

from damn.messages import VehicleState

from .conftest import free_port, terminate, wait_for
from .harness import Collector, open_cluster
from .test_bridge import bridge_info, drive_forever

pytest.importorskip("rosbags")

ROOT = Path(__file__).resolve().parent.parent
PEER = ROOT / "tests" / "peers" / "rmw_zenoh_node.py"
SHARE = Path(sys.prefix) / "share"

# rmw_zenoh docs/design.md, "Topic and Service name mapping" and "Graph Cache" examples
DOC_STRING_HASH = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
DOC_SRV_HASH = "RIHS01_e118de6bf5eeb66a2491b5bda11202e7b68f198d6f67922cf30364858239c81a"


@pytest.fixture(scope="module")
def store() -> Any:
    return typestore("ros2_kilted")


def ros_hashes() -> dict[str, str]:
    """Every type hash ROS 2 generated for the message packages installed here."""
    out: dict[str, str] = {}
    for path in sorted(SHARE.glob("*/msg/*.json")):
        for entry in json.loads(path.read_text()).get("type_hashes", []):
            out[entry["type_name"]] = entry["hash_string"]
    return out


# =========================================================================== type hashes


def test_type_hashes_are_ros2s_own(store: Any) -> None:
    published = ros_hashes()
    if TWIST not in published:
        pytest.skip("ROS 2's geometry_msgs type descriptions are not installed here")
    for name in (TWIST, TWIST_STAMPED, ODOMETRY):
        assert name in published, f"{name}: no type description installed (nav_msgs?)"
    checked = 0
    for name, expected in published.items():
        if name not in store.fielddefs:
            continue
        assert rz.type_hash(store, name) == expected, name
        checked += 1
    assert checked >= 100  # std_msgs, geometry_msgs, nav_msgs, builtin_interfaces, ...
    # ``char`` in a .msg is an IDL uint8 (ROS 2 hashes it so); rosbags' own hasher differs
    assert rz.type_hash(store, "std_msgs/msg/Char") == published["std_msgs/msg/Char"]
    assert store.hash_rihs01("std_msgs/msg/Char") != published["std_msgs/msg/Char"]


def test_type_description_shape(store: Any) -> None:
    desc = rz.type_description(store, TWIST_STAMPED)
    assert desc["type_description"]["type_name"] == TWIST_STAMPED
    refs = [d["type_name"] for d in desc["referenced_type_descriptions"]]
    assert (
        refs
        == sorted(refs)
        == [
            "builtin_interfaces/msg/Time",
            TWIST,
            "geometry_msgs/msg/Vector3",
            "std_msgs/msg/Header",
        ]
    )
    odom = rz.type_description(store, ODOMETRY)
    cov = next(
        f
        for d in odom["referenced_type_descriptions"]
        if d["type_name"] == "geometry_msgs/msg/PoseWithCovariance"
        for f in d["fields"]
        if f["name"] == "covariance"
    )
    assert cov["type"] == {
        "type_id": 59,  # FIELD_TYPE_DOUBLE_ARRAY
        "capacity": 36,
        "string_capacity": 0,
        "nested_type_name": "",
    }
    with pytest.raises(ValueError, match="unknown message type"):
        rz.type_hash(store, "no_pkg/msg/Nothing")


# =========================================================================== keys and tokens


def test_the_design_documents_examples(store: Any) -> None:
    assert rz.type_hash(store, "std_msgs/msg/String") == DOC_STRING_HASH
    string = "std_msgs/msg/String"
    assert (
        rz.topic_key(0, rz.resolve_topic("chatter"), string, DOC_STRING_HASH)
        == f"0/chatter/std_msgs::msg::dds_::String_/{DOC_STRING_HASH}"
    )
    assert (
        rz.topic_key(0, rz.resolve_topic("chatter", "/robot1"), string, DOC_STRING_HASH)
        == f"0/robot1/chatter/std_msgs::msg::dds_::String_/{DOC_STRING_HASH}"
    )
    assert (
        rz.topic_key(2, "/add_two_ints", "example_interfaces/srv/AddTwoInts", DOC_SRV_HASH)
        == f"2/add_two_ints/example_interfaces::srv::dds_::AddTwoInts_/{DOC_SRV_HASH}"
    )
    listener = "aac3178e146ba6f1fc6e6a4085e77f21"
    assert (
        rz.node_token(2, listener, 0, "/", "listener")
        == f"@ros2_lv/2/{listener}/0/0/NN/%/%/listener"
    )
    common = {"domain_id": 2, "node_id": 0, "entity_id": 10, "namespace": "/", "fqn": "/chatter"}
    assert rz.entity_token(
        **common,
        zid=listener,
        kind="MS",
        node="listener",
        typename=string,
        type_hash_str=DOC_STRING_HASH,
        qos=rz.qos_keyexpr(depth=10),
    ) == (
        f"@ros2_lv/2/{listener}/0/10/MS/%/%/listener/%chatter/std_msgs::msg::dds_::String_/"
        f"{DOC_STRING_HASH}/::,10:,:,:,,"
    )
    talker = "8b20917502ee955ac4476e0266340d5c"
    assert rz.entity_token(
        **common,
        zid=talker,
        kind="MP",
        node="talker",
        typename=string,
        type_hash_str=DOC_STRING_HASH,
        qos=rz.qos_keyexpr(depth=7),
    ) == (
        f"@ros2_lv/2/{talker}/0/10/MP/%/%/talker/%chatter/std_msgs::msg::dds_::String_/"
        f"{DOC_STRING_HASH}/::,7:,:,:,,"
    )
    # the compact QoS: fields at rmw_zenoh's default (reliable, volatile, keep-last 42) empty
    assert rz.qos_keyexpr(depth=42) == "::,:,:,:,,"
    assert rz.qos_keyexpr(reliable=False, depth=5) == "2::,5:,:,:,,"
    assert rz.qos_keyexpr(transient_local=True, keep_all=True) == ":1:2,10:,:,:,,"


def test_names_resolve_as_ros2_does() -> None:
    assert rz.resolve_topic("cmd_vel") == "/cmd_vel"
    assert rz.resolve_topic("cmd_vel", "/robot1") == "/robot1/cmd_vel"
    assert rz.resolve_topic("/abs", "/robot1") == "/abs"
    assert rz.resolve_topic("~/cmd", "/r", "node") == "/r/node/cmd"
    for bad in ("2cmd", "cmd__vel", "cmd//vel", "cmd vel", "cmd_vel/"):
        with pytest.raises(ValueError, match="not a valid ROS 2 name"):
            rz.resolve_topic(bad)


def test_keys_agree_with_pamoja(store: Any) -> None:
    """pamoja-ros2 (PyPI) assembles rmw_zenoh keys independently of this project."""
    pamoja = pytest.importorskip("pamoja.ros2", reason="pip install pamoja-ros2 (dev)")
    for typename in (TWIST, TWIST_STAMPED, ODOMETRY, "std_msgs/msg/String"):
        h = rz.type_hash(store, typename)
        assert pamoja.dds_type_name(typename) == rz.dds_type_name(typename)
        assert bytes(pamoja.type_hash_digest(h)) == bytes.fromhex(h.removeprefix("RIHS01_"))
        for domain, fqn in ((0, "/cmd_vel"), (7, "/robot1/cmd_vel"), (232, "/a/b/odom")):
            assert pamoja.entity_key(domain, fqn, typename, h) == rz.topic_key(
                domain, fqn, typename, h
            )
    for name in ("/", "/robot1", "/robot1/cmd_vel"):
        assert pamoja.percent_mangle(name) == rz.mangle(name)
    # and the CDR of a Twist: pamoja's encoder and rosbags' agree byte for byte
    assert bytes(pamoja.twist_to_cdr((1.0, 0.0, 0.0), (0.0, 0.0, 0.2))) == encode_twist(
        store, 1.0, 0.2
    )


def test_attachment_is_what_zenohs_serializer_writes() -> None:
    import zenoh.ext as zext  # noqa: TID251 - Zenoh's serializer is the reference here

    gid = bytes(range(16))
    att = rz.Attachment(seq=3, stamp_ns=1_700_000_000_123_456_789, gid=gid)
    data = att.encode()
    assert len(data) == rz.ATTACHMENT_SIZE == 33
    ref = zext.z_serialize((zext.Int64(3), zext.Int64(1_700_000_000_123_456_789), gid))
    assert data == ref.to_bytes()
    assert zext.z_deserialize(tuple[zext.Int64, zext.Int64, bytes], ref) == (3, att.stamp_ns, gid)
    assert rz.Attachment.decode(ref.to_bytes()) == att
    with pytest.raises(ValueError, match="33"):
        rz.Attachment.decode(data[:-1])
    with pytest.raises(ValueError, match="GID length"):
        rz.Attachment.decode(data[:16] + b"\x0f" + data[17:])


def test_gid_is_xxh3_128_of_the_token_little_endian() -> None:
    pytest.importorskip("xxhash")
    # XXH3-128 of the empty input is 99aa06d3014798d8 6001c324468d497f (high, low)
    assert rz.entity_gid("").hex() == "7f498d4624c30160" + "d8984701d306aa99"
    assert rz.entity_gid("@ros2_lv/0/a") != rz.entity_gid("@ros2_lv/0/b")


@pytest.mark.parametrize(
    ("params", "match"),
    [
        ({"via": "dds"}, "via must be"),
        ({"message": "Twist2"}, "message must be"),
        ({"via": "rmw_zenoh", "topic": "2cmd"}, "topic '/2cmd' is not a valid"),
        ({"via": "rmw_zenoh", "namespace": "/bad__ns"}, "namespace"),
        ({"via": "rmw_zenoh", "node_name": "my-node"}, "node_name"),
        ({"via": "rmw_zenoh", "odom_topic": "odom/"}, "odom_topic"),
        ({"via": "rmw_zenoh", "odom_key": "odom"}, "odom_key"),
        ({"via": "zenoh", "odom_topic": "odom"}, "odom_topic"),
        ({"via": "zenoh", "zenoh_connect": ["tcp/127.0.0.1:1"]}, "via='rmw_zenoh'"),
        ({"via": "rmw_zenoh", "zenoh_connect": ["nonsense"]}, "zenoh_connect"),
        ({"via": "rmw_zenoh", "domain_id": 300}, "domain_id"),
    ],
)
def test_bad_parameters_name_themselves(params: dict[str, Any], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        Ros2Driver(**params)


# =========================================================================== integration


@contextlib.contextmanager
def ros_node(tmp: Path, listen: str, domain: int, message: str) -> Iterator[Path]:
    """The rmw_zenoh peer as a process; killed by pid and reaped at the end."""
    out = tmp / "ros_node.jsonl"
    with out.open("wb") as fh:
        proc = subprocess.Popen(
            [
                sys.executable,
                str(PEER),
                "--listen",
                listen,
                "--domain",
                str(domain),
                "--message",
                message,
            ],
            cwd=ROOT,
            stdin=subprocess.DEVNULL,
            stdout=fh,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
    try:
        yield out
    finally:
        terminate(proc, 10)


def lines(path: Path) -> list[dict[str, Any]]:
    out = []
    for line in path.read_text(errors="replace").splitlines():
        with contextlib.suppress(json.JSONDecodeError):
            obj = json.loads(line)
            if isinstance(obj, dict):
                out.append(obj)
    return out


def cmds(path: Path) -> list[dict[str, Any]]:
    return [o["cmd"] for o in lines(path) if "cmd" in o]


def tokens(path: Path, alive: bool = True) -> list[dict[str, Any]]:
    return [o for o in lines(path) if "token" in o and o["alive"] is alive]


@pytest.mark.integration
async def test_bridge_drives_an_rmw_zenoh_ros2_node(port: int, tmp_path: Path) -> None:
    pytest.importorskip("rclpy", reason="the ROS 2 peer needs rclpy (the ros2-rclpy extra)")
    pytest.importorskip("nav_msgs", reason="the ROS 2 peer needs nav_msgs (ros-kilted-nav-msgs)")
    pytest.importorskip("xxhash")
    published = ros_hashes()
    ros_port = free_port()
    domain = 1 + secrets.randbelow(200)
    with ros_node(tmp_path, f"tcp/127.0.0.1:{ros_port}", domain, TWIST_STAMPED) as out:
        await wait_for(lambda: any("ready" in o for o in lines(out)), 30, "the ROS 2 node up")
        async with open_cluster(port, tmp_path) as c:
            assert c.bus is not None
            assert c.transport is not None
            states = Collector(c.bus, c.topics.state("vehicle"), VehicleState)
            bridge = c.node(
                "bridges.vehicle:VehicleBridge",
                "bridge",
                driver="ros2",
                via="rmw_zenoh",
                message="TwistStamped",
                frame_id="base_footprint",
                domain_id=domain,
                odom_topic="odom",
                zenoh_connect=[f"tcp/127.0.0.1:{ros_port}"],
                zenoh_listen=["tcp/127.0.0.1:0"],
                max_accel=None,
                max_curvature_rate=None,
                deadline_s=0.3,
            )

            def alive() -> bool:
                if bridge.proc.poll() is not None:
                    raise AssertionError(f"bridge exited:\n{bridge.output()[-3000:]}")
                return True

            # The ROS graph: a node token and a publisher and a subscription token, as
            # rmw_zenoh's graph cache parses them (what `ros2 topic list` would list).
            def ours() -> dict[str, dict[str, Any]]:
                return {
                    o["token"]["kind"]: o
                    for o in tokens(out)
                    if o["token"]["node"] == "damn_bridge"
                }

            await wait_for(lambda: alive() and len(ours()) == 3, 30, "the bridge's three tokens")
            graph = ours()
            nn, mp, ms = (graph[k]["token"] for k in ("NN", "MP", "MS"))
            assert nn["namespace"] == "/"
            assert nn["enclave"] == "/"
            assert nn["domain"] == domain
            assert mp["zid"] == ms["zid"] == nn["zid"]
            assert (mp["topic"], mp["type"], mp["hash"]) == (
                "/cmd_vel",
                "geometry_msgs::msg::dds_::TwistStamped_",
                published[TWIST_STAMPED],
            )
            assert mp["qos"] == "::,10:,:,:,,"  # reliable, volatile, keep-last 10
            assert (ms["topic"], ms["type"], ms["hash"]) == (
                "/odom",
                "nav_msgs::msg::dds_::Odometry_",
                published[ODOMETRY],
            )
            assert ms["qos"] == "2::,10:,:,:,,"  # best effort
            # The idle bridge commands a stop every cycle; each sample carries the attachment.
            await wait_for(lambda: alive() and len(cmds(out)) >= 5, 30, "stop commands")
            first = cmds(out)
            assert all(m["lx"] == 0.0 and m["az"] == 0.0 for m in first)
            seqs = [m["seq"] for m in first]
            assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))  # counts up by one
            assert len({m["gid"] for m in first}) == 1
            assert bytes.fromhex(first[0]["gid"]) == rz.entity_gid(graph["MP"]["key"])
            now = time.time_ns()
            assert all(abs(m["source_ts"] - now) < 60e9 for m in first)  # ns since the epoch
            info = await bridge_info(c.transport)
            assert info["driver.zid"] == nn["zid"]
            assert info["driver.key"] == (
                f"{domain}/cmd_vel/geometry_msgs::msg::dds_::TwistStamped_/"
                f"{published[TWIST_STAMPED]}"
            )
            assert info["driver.key"] == first[0]["key"]
            # Driving: TwistStamped with REP-103 signs, the configured frame and a stamp.
            driver = asyncio.create_task(drive_forever(c.bus, c.topics.cmd("drive"), 0.2, 1.0))
            try:
                await wait_for(
                    lambda: alive() and any(m["lx"] > 0.99 for m in cmds(out)),
                    20,
                    "a moving TwistStamped at the ROS 2 node",
                )
                moving = next(m for m in cmds(out) if m["lx"] > 0.99)
                assert moving["az"] == pytest.approx(0.2)
                assert (moving["ly"], moving["lz"], moving["ax"], moving["ay"]) == (0, 0, 0, 0)
                assert moving["frame_id"] == "base_footprint"
                assert abs(moving["stamp_ns"] - moving["source_ts"]) < 5e9
                # Odometry back: the node's x counts up; the samples without attachment
                # (x = -999) are dropped, the garbage ones counted as bad.
                st = await states.wait(lambda s: s.pose.x > 0.05, timeout=20, what="odometry")
                assert st.speed == pytest.approx(0.5)
                assert st.curvature == pytest.approx(0.2)
                await wait_for(
                    lambda: len(states.messages) >= 20, 20, "twenty states from odometry"
                )
                assert all(s.pose.x >= 0 and math.isfinite(s.pose.x) for s in states.messages)
                info = await bridge_info(c.transport)
                assert int(info["driver.odom_no_attachment"]) >= 1
                assert int(info["driver.odom_bad"]) >= 1
                assert int(info["driver.odom_in"]) >= 20
            finally:
                driver.cancel()
            n = len(cmds(out))
            await wait_for(
                lambda: alive() and sum(1 for m in cmds(out)[n:] if m["lx"] == 0.0) >= 5,
                20,
                "stop commands after the drive commands ended",
            )
            # SIGTERM: a last stop, then the tokens go (the node leaves the ROS graph).
            c.kill(bridge, signal.SIGTERM)
            assert await asyncio.to_thread(c.reap, bridge) == 0, bridge.output()[-3000:]
            await wait_for(
                lambda: (
                    {o["token"]["kind"] for o in tokens(out, alive=False)} >= {"NN", "MP", "MS"}
                ),
                10,
                "the bridge's tokens undeclared",
            )
            assert cmds(out)[-1]["lx"] == 0.0
            assert not [o for o in lines(out) if "bad_token" in o]
            states.close()
