"""ROS 2 over Zenoh as ``rmw_zenoh`` does it: key layout, RIHS01 type hashes, attachment, tokens.

Written from rmw_zenoh's design document (``docs/design.md`` of ros2/rmw_zenoh:
"Topic and Service name mapping to Zenoh key expressions", "Graph Cache",
"Publishers", "Subscriptions", "Quality of Service") and REP-2011 (type
description hashes). Nothing here needs a ROS install; ``rosbags`` supplies the
message definitions, ``xxhash`` the entity GIDs. It was checked against ROS 2's
own published type hashes, against ``pamoja-ros2`` (an independent rmw_zenoh key
assembler) and against Zenoh's own serializer, never against ``rmw_zenoh_cpp``
itself, which does not install here (``docs/architecture.md``).

- **Data keys**: ``<domain_id>/<fully qualified name without the leading
  slash>/<DDS type name>/<type hash>``, e.g.
  ``0/cmd_vel/geometry_msgs::msg::dds_::Twist_/RIHS01_9c45...``.
- **Type hash** (REP-2011, RIHS01): SHA-256 of the JSON of the type's
  ``TypeDescription`` (the type and every type it references, sorted by name,
  default values left out), written with ``", "`` and ``": "`` separators.
  :func:`type_hash` builds it from rosbags' field definitions, mapping ``.msg``
  primitives as ``rosidl`` does (``char`` is ``uint8``, ``byte`` is ``octet``).
- **Attachment** of every sample (33 bytes, little-endian): sequence number
  (int64, from 1), source timestamp (int64, ns since the UNIX epoch), GID length
  (1 byte, 16), GID (16 bytes). rmw_zenoh drops a sample without one; so does
  :class:`RmwSubscription`.
- **Liveliness tokens** (the ROS graph; ``ros2 topic list`` reads them):
  ``@ros2_lv/<domain>/<zid>/<node id>/<node id>/NN/<enclave>/<namespace>/<node>``
  for a node and ``@ros2_lv/<domain>/<zid>/<node id>/<entity id>/MP|MS/<enclave>/
  <namespace>/<node>/<topic>/<DDS type>/<type hash>/<qos>`` for a publisher or a
  subscription; names are mangled (every ``/`` becomes ``%``, an empty one is
  ``%``) and the QoS is rmw_zenoh's compact form, a field left empty where it is
  rmw_zenoh's default (reliable, volatile, keep-last 42, infinite durations):
  ``::,10:,:,:,,`` is reliable, keep-last 10.
- **GID** of an entity: XXH3-128 of its token key, low 64 bits then high 64 bits,
  each little-endian (what rmw_zenoh puts in the attachment).

Threads: Zenoh delivers samples on its own threads; :class:`RmwSubscription`
only stores the newest sample there (a lock, no Zenoh call), the event loop
takes it. This module is the one outside ``damn.transport`` that imports
``zenoh``: damn's transport has no attachments, and the ROS side is a session of
its own (rmw_zenoh maps a ROS context to one Zenoh session).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import struct
import threading
import time
from dataclasses import dataclass
from typing import Any

RIHS01_PREFIX = "RIHS01_"
ADMIN_SPACE = "@ros2_lv"
ATTACHMENT_SIZE = 33
GID_SIZE = 16
DEFAULT_CONNECT = ("tcp/localhost:7447",)
"""Where rmw_zenoh's default session configuration connects (the ``rmw_zenohd`` router)."""
DEFAULT_LISTEN = ("tcp/localhost:0",)
RMW_DEFAULT_DEPTH = 42
"""rmw_zenoh's default history depth (a field at its default is left empty in a token)."""

# REP-2011 / type_description_interfaces FieldType ids
FIELD_NESTED = 1
_FIELD_IDS = {
    "int8": 2,
    "uint8": 3,
    "char": 3,  # a .msg char is an IDL uint8 (rosidl_adapter)
    "int16": 4,
    "uint16": 5,
    "int32": 6,
    "uint32": 7,
    "int64": 8,
    "uint64": 9,
    "float32": 10,
    "float": 10,
    "float64": 11,
    "double": 11,
    "float128": 12,
    "long double": 12,
    "wchar": 14,
    "bool": 15,
    "boolean": 15,
    "byte": 16,  # a .msg byte is an IDL octet
    "octet": 16,
    "string": 17,
    "wstring": 18,
}
_BOUNDED = {"string": 21, "wstring": 22}
ARRAY_OFFSET, BOUNDED_SEQUENCE_OFFSET, SEQUENCE_OFFSET = 48, 96, 144

_TOKEN = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


# =========================================================================== names and keys


def resolve_topic(topic: str, namespace: str = "/", node: str = "", what: str = "topic") -> str:
    """The fully qualified name of ``topic`` for a node in ``namespace`` (ROS 2 name rules:
    absolute as is, relative under the namespace, ``~`` under the node)."""
    ns = namespace if namespace.startswith("/") else "/" + namespace
    ns = ns.rstrip("/") or "/"
    if topic.startswith("~"):
        rest = topic[1:].lstrip("/")
        base = (ns.rstrip("/") + "/" + node) if node else ns
        fqn = base + ("/" + rest if rest else "")
    elif topic.startswith("/"):
        fqn = topic
    else:
        fqn = ns.rstrip("/") + "/" + topic
    check_name(fqn, what)
    return fqn


def check_node_name(name: str) -> str:
    """``name`` if it is a valid ROS 2 node name, else ValueError naming ``node_name``."""
    if not _TOKEN.match(name) or "__" in name:
        raise ValueError(
            f"node_name {name!r} is not a valid ROS 2 node name (letters, digits and _, "
            "not starting with a digit, no '__')"
        )
    return name


def check_name(fqn: str, what: str) -> str:
    """``fqn`` if it is a valid fully qualified ROS 2 name, else ValueError naming ``what``."""
    parts = fqn.split("/")
    ok = (
        fqn.startswith("/")
        and (fqn == "/" or not fqn.endswith("/"))
        and all(_TOKEN.match(p) and "__" not in p for p in parts[1:] if fqn != "/")
    )
    if not ok:
        raise ValueError(
            f"{what} {fqn!r} is not a valid ROS 2 name (tokens of letters, digits and _, "
            "not starting with a digit, no '__', no empty token)"
        )
    return fqn


def dds_type_name(typename: str) -> str:
    """``pkg/msg/Type`` -> ``pkg::msg::dds_::Type_`` (the DDS name rmw_zenoh puts in keys)."""
    parts = typename.split("/")
    if len(parts) != 3 or not all(parts):
        raise ValueError(f"type {typename!r} is not 'package/msg/Type'")
    pkg, sub, name = parts
    return f"{pkg}::{sub}::dds_::{name}_"


def topic_key(domain_id: int, fqn: str, typename: str, type_hash_str: str) -> str:
    """The Zenoh key rmw_zenoh publishes and subscribes a topic on."""
    return f"{int(domain_id)}/{fqn.strip('/')}/{dds_type_name(typename)}/{type_hash_str}"


def mangle(name: str) -> str:
    """A name in a liveliness token: every ``/`` becomes ``%`` (so ``/`` is ``%``)."""
    return name.replace("/", "%")


def qos_keyexpr(
    *, reliable: bool = True, transient_local: bool = False, keep_all: bool = False, depth: int = 10
) -> str:
    """rmw_zenoh's compact QoS: reliability:durability:history,depth:deadline:lifespan:liveliness,
    each left empty at rmw_zenoh's default (RMW enums: RELIABLE 1, BEST_EFFORT 2;
    TRANSIENT_LOCAL 1, VOLATILE 2; KEEP_LAST 1, KEEP_ALL 2). Durations are the defaults."""
    rel = "" if reliable else "2"
    dur = "1" if transient_local else ""
    hist = "2" if keep_all else ""
    dep = "" if depth == RMW_DEFAULT_DEPTH else str(int(depth))
    return f"{rel}:{dur}:{hist},{dep}:,:,:,,"


def node_token(
    domain_id: int, zid: str, node_id: int, namespace: str, node: str, enclave: str = "/"
) -> str:
    """The liveliness token of a node (entity kind ``NN``)."""
    return "/".join(
        [
            ADMIN_SPACE,
            str(int(domain_id)),
            zid,
            str(node_id),
            str(node_id),
            "NN",
            mangle(enclave),
            mangle(namespace),
            mangle(node),
        ]
    )


def entity_token(
    *,
    domain_id: int,
    zid: str,
    node_id: int,
    entity_id: int,
    kind: str,
    namespace: str,
    node: str,
    fqn: str,
    typename: str,
    type_hash_str: str,
    qos: str,
    enclave: str = "/",
) -> str:
    """The liveliness token of a publisher (``MP``) or subscription (``MS``) of ``fqn``."""
    if kind not in ("MP", "MS", "SS", "SC"):
        raise ValueError(f"entity kind must be MP, MS, SS or SC, got {kind!r}")
    return "/".join(
        [
            ADMIN_SPACE,
            str(int(domain_id)),
            zid,
            str(node_id),
            str(entity_id),
            kind,
            mangle(enclave),
            mangle(namespace),
            mangle(node),
            mangle(fqn),
            dds_type_name(typename),
            type_hash_str,
            qos,
        ]
    )


def entity_gid(token: str) -> bytes:
    """The 16-byte GID rmw_zenoh derives from a token: XXH3-128 of the key, low then high
    64 bits, little-endian."""
    import xxhash

    h = xxhash.xxh3_128_intdigest(token.encode())
    return (h & 0xFFFF_FFFF_FFFF_FFFF).to_bytes(8, "little") + (h >> 64).to_bytes(8, "little")


# =========================================================================== type hashes


def _field_type(desc: Any) -> dict[str, Any]:
    """A REP-2011 FieldType from a rosbags field description."""
    from rosbags.interfaces import Nodetype

    offset, capacity = 0, 0
    kind, rest = desc
    if kind == Nodetype.ARRAY:
        (kind, rest), capacity = rest
        offset = ARRAY_OFFSET
    elif kind == Nodetype.SEQUENCE:
        (kind, rest), bound = rest
        offset, capacity = (BOUNDED_SEQUENCE_OFFSET, bound) if bound else (SEQUENCE_OFFSET, 0)
    if kind == Nodetype.NAME:
        return {
            "type_id": offset + FIELD_NESTED,
            "capacity": int(capacity),
            "string_capacity": 0,
            "nested_type_name": str(rest),
        }
    base, bound = rest
    if base in _BOUNDED and bound:
        type_id, string_capacity = _BOUNDED[base], int(bound)
    elif base in _FIELD_IDS:
        type_id, string_capacity = _FIELD_IDS[base], 0
    else:
        raise ValueError(f"no REP-2011 field type for {base!r}")
    return {
        "type_id": offset + type_id,
        "capacity": int(capacity),
        "string_capacity": string_capacity,
        "nested_type_name": "",
    }


def type_description(store: Any, typename: str) -> dict[str, Any]:
    """The hashable REP-2011 ``TypeDescription`` of ``typename`` (default values left out)."""
    described: dict[str, dict[str, Any]] = {}

    def describe(name: str) -> None:
        if name in described:
            return
        try:
            _consts, fields = store.fielddefs[name]
        except KeyError:
            raise ValueError(f"unknown message type {name!r}") from None
        entry: dict[str, Any] = {"type_name": name, "fields": []}
        described[name] = entry
        for fname, desc in fields:
            ftype = _field_type(desc)
            entry["fields"].append({"name": fname, "type": ftype})
            if ftype["nested_type_name"]:
                describe(ftype["nested_type_name"])

    describe(typename)
    main = described.pop(typename)
    return {
        "type_description": main,
        "referenced_type_descriptions": [described[k] for k in sorted(described)],
    }


def type_hash(store: Any, typename: str) -> str:
    """The RIHS01 type hash of ``typename`` (REP-2011), from rosbags' definitions."""
    text = json.dumps(
        type_description(store, typename),
        ensure_ascii=True,
        allow_nan=False,
        separators=(", ", ": "),
    )
    return RIHS01_PREFIX + hashlib.sha256(text.encode("utf-8")).hexdigest()


# =========================================================================== attachment


@dataclass(frozen=True, slots=True)
class Attachment:
    """What rmw_zenoh attaches to every sample."""

    seq: int
    stamp_ns: int
    gid: bytes

    def encode(self) -> bytes:
        if len(self.gid) != GID_SIZE:
            raise ValueError(f"a GID is {GID_SIZE} bytes, got {len(self.gid)}")
        return struct.pack("<qqB", self.seq, self.stamp_ns, GID_SIZE) + self.gid

    @staticmethod
    def decode(data: bytes) -> Attachment:
        """Parse an attachment; ValueError when it is not rmw_zenoh's 33 bytes."""
        if len(data) != ATTACHMENT_SIZE:
            raise ValueError(f"attachment of {len(data)} bytes, expected {ATTACHMENT_SIZE}")
        seq, stamp, n = struct.unpack_from("<qqB", data)
        if n != GID_SIZE:
            raise ValueError(f"GID length {n}, expected {GID_SIZE}")
        return Attachment(seq, stamp, bytes(data[17:]))


# =========================================================================== the session


def session_config(
    connect: list[str] | tuple[str, ...] = DEFAULT_CONNECT,
    listen: list[str] | tuple[str, ...] = DEFAULT_LISTEN,
    config_file: str | None = None,
) -> Any:
    """A Zenoh config as rmw_zenoh's default session one (peer, multicast scouting off,
    gossip on), or the file ``config_file`` (rmw_zenoh's ``ZENOH_SESSION_CONFIG_URI``)."""
    import zenoh  # noqa: TID251 - the ROS side of the driver, see the module doc

    if config_file:
        return zenoh.Config.from_file(config_file)
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"peer"')
    cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
    cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("scouting/gossip/enabled", "true")
    return cfg


class RmwPublisher:
    """One topic publisher: a Zenoh publisher on the topic key and its ``MP`` token."""

    def __init__(self, node: RmwNode, fqn: str, typename: str, type_hash_str: str, qos: str):
        import zenoh  # noqa: TID251

        self.key = topic_key(node.domain_id, fqn, typename, type_hash_str)
        self.token_key = node.entity_token("MP", fqn, typename, type_hash_str, qos)
        self.gid = entity_gid(self.token_key)
        reliable = not qos.startswith("2")
        self._pub = node.session.declare_publisher(
            self.key,
            congestion_control=zenoh.CongestionControl.DROP,
            reliability=zenoh.Reliability.RELIABLE if reliable else zenoh.Reliability.BEST_EFFORT,
        )
        self._token = node.session.liveliness().declare_token(self.token_key)
        self.seq = 0
        self.sent = 0

    def put(self, payload: bytes) -> None:
        """Publish one serialized message with its attachment (never blocks: congestion DROP)."""
        self.seq += 1
        att = Attachment(self.seq, time.time_ns(), self.gid).encode()
        self._pub.put(payload, attachment=att)
        self.sent += 1

    def close(self) -> None:
        for entity in (self._token, self._pub):
            with contextlib.suppress(Exception):  # already gone with the session
                entity.undeclare()


class RmwSubscription:
    """One topic subscription: a Zenoh subscriber on the topic key and its ``MS`` token.

    The Zenoh callback keeps the newest sample that has a valid attachment;
    samples without one are dropped and counted (``no_attachment``), as rmw_zenoh
    drops them, and so are malformed ones (``bad_attachment``).
    """

    def __init__(self, node: RmwNode, fqn: str, typename: str, type_hash_str: str, qos: str):
        self.key = topic_key(node.domain_id, fqn, typename, type_hash_str)
        self.token_key = node.entity_token("MS", fqn, typename, type_hash_str, qos)
        self._lock = threading.Lock()
        self._latest: tuple[bytes, Attachment] | None = None
        self.received = 0
        self.no_attachment = 0
        self.bad_attachment = 0
        self._sub = node.session.declare_subscriber(self.key, self._on_sample)
        self._token = node.session.liveliness().declare_token(self.token_key)

    def _on_sample(self, sample: Any) -> None:  # a Zenoh thread: no Zenoh calls here
        att = sample.attachment
        if att is None:
            self.no_attachment += 1
            return
        try:
            parsed = Attachment.decode(att.to_bytes())
        except ValueError:
            self.bad_attachment += 1
            return
        payload = sample.payload.to_bytes()
        with self._lock:
            self._latest = (payload, parsed)
            self.received += 1

    def take(self) -> tuple[bytes, Attachment] | None:
        """The newest sample not taken yet (payload, attachment), or None."""
        with self._lock:
            item, self._latest = self._latest, None
        return item

    def close(self) -> None:
        for entity in (self._token, self._sub):
            with contextlib.suppress(Exception):
                entity.undeclare()


class RmwNode:
    """A ROS 2 node as rmw_zenoh represents it: one Zenoh session (the context), an ``NN``
    token, and entity ids counted from 1 (the node is 0)."""

    def __init__(
        self,
        *,
        name: str,
        namespace: str = "/",
        domain_id: int = 0,
        connect: list[str] | tuple[str, ...] = DEFAULT_CONNECT,
        listen: list[str] | tuple[str, ...] = DEFAULT_LISTEN,
        config_file: str | None = None,
        enclave: str = "/",
    ) -> None:
        import zenoh  # noqa: TID251

        self.name = name
        self.namespace = namespace
        self.domain_id = int(domain_id)
        self.enclave = enclave
        self.session = zenoh.open(session_config(connect, listen, config_file))
        self.zid = str(self.session.zid())
        self.node_id = 0
        self._next_id = 1
        self.token_key = node_token(
            self.domain_id, self.zid, self.node_id, namespace, name, enclave
        )
        self._token = self.session.liveliness().declare_token(self.token_key)
        self._entities: list[RmwPublisher | RmwSubscription] = []

    def entity_token(self, kind: str, fqn: str, typename: str, type_hash_str: str, qos: str) -> str:
        eid, self._next_id = self._next_id, self._next_id + 1
        return entity_token(
            domain_id=self.domain_id,
            zid=self.zid,
            node_id=self.node_id,
            entity_id=eid,
            kind=kind,
            namespace=self.namespace,
            node=self.name,
            fqn=fqn,
            typename=typename,
            type_hash_str=type_hash_str,
            qos=qos,
            enclave=self.enclave,
        )

    def publisher(self, fqn: str, typename: str, type_hash_str: str, qos: str) -> RmwPublisher:
        pub = RmwPublisher(self, fqn, typename, type_hash_str, qos)
        self._entities.append(pub)
        return pub

    def subscription(
        self, fqn: str, typename: str, type_hash_str: str, qos: str
    ) -> RmwSubscription:
        sub = RmwSubscription(self, fqn, typename, type_hash_str, qos)
        self._entities.append(sub)
        return sub

    def close(self) -> None:
        """Undeclare every entity and token, then close the session (idempotent)."""
        for e in reversed(self._entities):
            e.close()
        self._entities.clear()
        with contextlib.suppress(Exception):
            self._token.undeclare()
        if not self.session.is_closed():
            self.session.close()


def domain_from_env(domain_id: int | None) -> int:
    """``domain_id``, else ``ROS_DOMAIN_ID``, else 0 (as ROS 2)."""
    if domain_id is not None:
        return int(domain_id)
    raw = os.environ.get("ROS_DOMAIN_ID", "").strip()
    return int(raw) if raw.isdigit() else 0
