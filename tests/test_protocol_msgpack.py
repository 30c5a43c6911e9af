"""docs/protocol.md against the code, with an independent MessagePack implementation.

Messages are built here with the plain ``msgpack`` library (not msgspec), as a
client in another language would build them from docs/protocol.md alone: dicts
with the documented keys, float32 arrays as ``struct.pack('<%df' % n, ...)``
in a ``bin``. The project must decode them to the expected values; and what the
project encodes must read back, with ``msgpack.unpackb``, as the documented
keys, types and values. The document's tables are parsed, so a message type or
field added to the code without documenting it (or the reverse) fails here.
"""

from __future__ import annotations

import ast
import inspect
import re
import struct
import typing
from pathlib import Path
from typing import Any

import msgpack  # type: ignore[import-untyped]
import msgspec
import pytest

from damn.arbiters.store import STORE_REASONS, Status
from damn.messages import (
    ANY_CODEC,
    MESSAGE_TYPES,
    WIRE_REASONS,
    BehaviorStatus,
    Codec,
    Message,
    Pose2D,
    SpaceSpec,
    TurnVotes,
    VoteHeader,
    WireError,
    encode,
)
from damn.topics import Topics

DOC = Path(__file__).resolve().parent.parent / "docs" / "protocol.md"
TEXT = DOC.read_text(encoding="utf-8")

# --------------------------------------------------------------------------- the document


class Row(typing.NamedTuple):
    field: str
    wire: str
    unit: str
    default: str
    check: str


def _h2_sections() -> dict[str, str]:
    parts = re.split(r"^## (.+)$", TEXT, flags=re.M)
    return {parts[i].strip(): parts[i + 1] for i in range(1, len(parts), 2)}


SECTIONS = _h2_sections()


def _tables(section: str) -> dict[str, list[Row]]:
    """``### Name`` headings of one H2 section and the field rows of their tables."""
    parts = re.split(r"^### (.+)$", SECTIONS[section], flags=re.M)
    out: dict[str, list[Row]] = {}
    for i in range(1, len(parts), 2):
        rows = []
        for line in parts[i + 1].splitlines():
            m = re.match(r"^\| `([a-z_0-9]+)` \|(.*)\|\s*$", line)
            if m:
                cells = [c.strip() for c in m.group(2).split(" | ")]
                assert len(cells) == 4, line
                rows.append(Row(m.group(1), *cells))
        out[parts[i].strip()] = rows
    return out


MESSAGE_TABLES = _tables("Messages")
EMBEDDED_TABLES = _tables("Embedded structures")
ALL_TABLES = {**MESSAGE_TABLES, **EMBEDDED_TABLES}


def _embedded_types() -> dict[str, type[msgspec.Struct]]:
    """Every non-message Struct reachable from a message's fields."""
    found: dict[str, type[msgspec.Struct]] = {}

    def visit(tp: Any) -> None:
        if isinstance(tp, type) and issubclass(tp, msgspec.Struct):
            if not issubclass(tp, Message) and tp.__name__ not in found:
                found[tp.__name__] = tp
                for f in msgspec.structs.fields(tp):
                    visit(f.type)
            return
        for arg in typing.get_args(tp):
            visit(arg)

    for t in MESSAGE_TYPES.values():
        for f in msgspec.structs.fields(t):
            visit(f.type)
    return found


EMBEDDED = _embedded_types()
STRUCTS: dict[str, type[msgspec.Struct]] = {**MESSAGE_TYPES, **EMBEDDED}


def wire_type(tp: Any) -> str:
    """The documented MessagePack type of a field annotation."""
    if tp is int:
        return "int"
    if tp is float:
        return "float"
    if tp is str:
        return "str"
    if tp is bool:
        return "bool"
    if tp is bytes:
        return "bin"
    if tp is Any:
        return "any"
    if isinstance(tp, type) and issubclass(tp, msgspec.Struct):
        return f"map ({tp.__name__})"
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is typing.Literal and all(isinstance(a, str) for a in args):
        return "str"
    if origin is list:
        return f"array of {wire_type(args[0])}"
    if origin is dict:
        assert args[0] is str
        return f"map str → {wire_type(args[1])}"
    if type(None) in args:
        (inner,) = [a for a in args if a is not type(None)]
        return f"{wire_type(inner)} or nil"
    raise AssertionError(f"no documented wire type for {tp!r}")


def documented_default(text: str) -> Any:
    """``default 0.5`` -> 0.5, ``default empty bin`` -> b'', ``default `"odom"` `` -> 'odom'."""
    value = re.sub(r"\s*\(.*\)$", "", text.removeprefix("default ")).strip().strip("`")
    value = value.replace("−", "-")
    words: dict[str, Any] = {
        "nil": None,
        "false": False,
        "true": True,
        "empty bin": b"",
        "empty array": [],
    }
    if value in words:
        return words[value]
    if value == "empty map":
        return {}
    return ast.literal_eval(value)


def test_doc_message_headings_are_exactly_MESSAGE_TYPES() -> None:
    assert set(MESSAGE_TABLES) == set(MESSAGE_TYPES)


def test_doc_embedded_headings_are_exactly_the_embedded_structs() -> None:
    assert set(EMBEDDED_TABLES) == set(EMBEDDED)
    assert {"Pose2D", "VoteHeader", "SpaceSpec", "Region", "BehaviorEntry"} <= set(EMBEDDED)


@pytest.mark.parametrize("name", sorted(STRUCTS))
def test_doc_table_matches_struct_fields(name: str) -> None:
    rows = ALL_TABLES[name]
    fields = [f for f in msgspec.structs.fields(STRUCTS[name]) if f.encode_name != "v"]
    assert [r.field for r in rows] == [f.encode_name for f in fields], "fields or their order"
    for row, f in zip(rows, fields, strict=True):
        assert row.wire == wire_type(f.type), f"{name}.{row.field} type"
        if f.required:
            assert row.default.startswith("required"), f"{name}.{row.field} is required"
        else:
            assert row.default.startswith("default "), f"{name}.{row.field} has a default"
            actual = f.default if f.default is not msgspec.NODEFAULT else f.default_factory()
            assert documented_default(row.default) == actual, f"{name}.{row.field} default"


def test_doc_lists_every_refusal_reason() -> None:
    rows = re.findall(r"^\| `([a-z_]+)` \|", SECTIONS["Refusal reasons (WireError)"], flags=re.M)
    assert tuple(rows) == WIRE_REASONS


def _validity(sub: str) -> str:
    parts = re.split(r"^### (.+)$", SECTIONS["Validity rules of an arbiter"], flags=re.M)
    return dict(zip(parts[1::2], parts[2::2], strict=True))[sub]


def test_doc_lists_every_validity_status_in_order() -> None:
    items = re.findall(r"^\d+\. `([a-z_]+)`:", _validity("Every cycle"), re.M)
    assert items == ["unknown", "zero_weight", "future", "stale", "pose", "space", "valid"]
    assert set(items) == set(typing.get_args(BehaviorStatus))
    assert items == list(typing.get_args(Status))


def test_doc_lists_every_receipt_refusal() -> None:
    items = re.findall(r"^\d+\. `([a-z_]+)`:", _validity("On receipt"), re.M)
    assert tuple(items) == STORE_REASONS


def _documented_keys() -> set[str]:
    return set(re.findall(r"`([^`\s]+)`", SECTIONS["Key expressions"]))


def _topic_patterns() -> dict[str, list[str]]:
    """Each public key builder of Topics -> the patterns it makes, in the doc's notation."""
    t = Topics("NS")
    out: dict[str, list[str]] = {}
    for attr in sorted(dir(Topics)):
        if attr.startswith("_") or attr in {"ns", "last_chunk"}:
            continue
        member = getattr(t, attr)
        keys: list[str] = []
        if not callable(member):
            keys.append(member)
        else:
            params = inspect.signature(member).parameters
            keys.append(member(*(p.upper() for p in params)))
            if all(p.default is not inspect.Parameter.empty for p in params.values()):
                keys.append(member())
        patterns = []
        for key in keys:
            assert key.startswith("damn/NS"), (attr, key)
            rel = key.removeprefix("damn/NS").removeprefix("/")
            rel = re.sub(r"\b[A-Z]+\b", lambda m: f"<{m.group(0).lower()}>", rel)
            patterns.append(rel if rel and rel != "**" else f"damn/<ns>{'/' + rel if rel else ''}")
        out[attr] = patterns
    return out


@pytest.mark.parametrize(("attr", "patterns"), sorted(_topic_patterns().items()))
def test_doc_describes_every_topics_key(attr: str, patterns: list[str]) -> None:
    documented = _documented_keys()
    for pattern in patterns:
        variants = {pattern, f"{pattern}/", f"damn/<ns>/{pattern}"}
        assert variants & documented, (attr, pattern)


# --------------------------------------------------------------------------- plain msgpack


def f32(*values: float) -> bytes:
    return struct.pack(f"<{len(values)}f", *values)


def packb(obj: Any, **kw: Any) -> bytes:
    data: bytes = msgpack.packb(obj, use_bin_type=True, **kw)
    return data


def unpackb(data: bytes) -> Any:
    return msgpack.unpackb(data, raw=False)


POSE = {"x": 1.5, "y": -2.25, "theta": 0.5, "frame": "map"}
HEADER = {
    "source": "avoid",
    "seq": 7,
    "stamp_ns": 1_700_000_000_123_456_789,
    "pose": POSE,
    "ttl_s": 0.25,
    "instance": "rover1:4242",
}
CURV5 = {"kind": "curvature", "lo": -0.125, "hi": 0.125, "n": 5}
SPEED3 = {"kind": "speed", "lo": 0.0, "hi": 2.0, "n": 3}


def _m(type_: str, **fields: Any) -> dict[str, Any]:
    return {"type": type_, "v": 1, **fields}


# One message of every type, as a foreign client would build it from the doc; every
# field is given, with non-default values (exactly representable in float32 where
# the value is a float, so that float32 scalars can be tested too).
BUILT: dict[str, dict[str, Any]] = {
    "Votes": _m(
        "Votes",
        header=HEADER,
        axes=[{"kind": "heading", "lo": -3.0, "hi": 3.0, "n": 3}, SPEED3],
        votes=f32(*(i / 9 for i in range(9))),
        veto=b"\x10\x00",
    ),
    "Command": _m(
        "Command",
        source="helm",
        seq=4,
        stamp_ns=1_700_000_000_200_000_000,
        values={"heading": 0.5, "speed": 1.25},
        instance="base:99",
    ),
    "TurnVotes": _m(
        "TurnVotes", header=HEADER, space=CURV5, votes=f32(-1, -0.5, 0, 0.5, 1), veto=b"\x03"
    ),
    "GridVotes": _m(
        "GridVotes",
        header=HEADER,
        x=CURV5,
        y=SPEED3,
        votes=f32(*(i / 15 for i in range(15))),
        veto=b"\x00\x40",
    ),
    "SpeedVotes": _m(
        "SpeedVotes", header=HEADER, max_speed=1.5, space=SPEED3, votes=f32(1, 0.5, -1)
    ),
    "RegionVotes": _m(
        "RegionVotes",
        header=HEADER,
        regions=[
            {"points": f32(0, 0, 2, 0, 2, 2, 0, 2), "value": 0.75},
            {"points": f32(5, 5, 6, 5, 5, 6), "value": -1.0},
        ],
    ),
    "UtilityVotes": _m(
        "UtilityVotes",
        header=HEADER,
        x=f32(10, 20, 30),
        y=f32(-1, -2, -3),
        utility=f32(1, 0, -0.5),
        sigma=f32(0, 0.5, 2),
        radius=1.25,
        kind="path",
    ),
    "TurnCommand": _m(
        "TurnCommand", source="turn", seq=3, stamp_ns=11, curvature=-0.0625, instance="r:1"
    ),
    "SpeedCommand": _m(
        "SpeedCommand", source="speed", seq=3, stamp_ns=11, speed=1.75, instance="r:1"
    ),
    "DriveCommand": _m(
        "DriveCommand",
        source="drive",
        seq=4,
        stamp_ns=12,
        curvature=0.03125,
        speed=0.5,
        instance="rover1:4242",
    ),
    "PanTiltCommand": _m(
        "PanTiltCommand", source="fov", seq=5, stamp_ns=13, pan=0.5, tilt=-0.25, instance="r:2"
    ),
    "WeightTable": _m(
        "WeightTable",
        arbiter="turn",
        mode="road",
        version=9,
        weights={"avoid": 2.0, "road": 1.0, "idle": 0.0},
        default_weight=0.5,
    ),
    "ModeState": _m("ModeState", mode="road", version=9, stamp_ns=14),
    "ModeEvent": _m("ModeEvent", event="goal_reached", source="goal", stamp_ns=15),
    "VehicleState": _m("VehicleState", stamp_ns=16, pose=POSE, speed=1.25, curvature=-0.5),
    "HeadState": _m(
        "HeadState",
        stamp_ns=17,
        pan=-0.75,
        tilt=0.125,
        pan_rate=0.5,
        tilt_rate=-0.25,
        fault="no reply for 1.5 s",
    ),
    "RangeScan": _m(
        "RangeScan",
        stamp_ns=18,
        pose=POSE,
        angle_min=-1.5,
        angle_increment=0.75,
        max_range=8.0,
        ranges=f32(1, 2.5, 8, 3, 4),
    ),
    "SimStatus": _m(
        "SimStatus",
        stamp_ns=19,
        scenario="u_trap",
        pose=POSE,
        speed=0.75,
        distance_to_goal=4.5,
        goal_reached=True,
        collisions=2,
        in_collision=True,
        min_clearance=-0.125,
        clearance=0.25,
        distance_travelled=17.5,
        timed_out=True,
        real_time_factor=3.5,
        held_s=1.25,
        head_pan=0.25,
        head_tilt=0.375,
        route_seen={"head": 0.75, "forward": 0.5},
        obstacles_seen_at_m={"head": 12.5},
        area_seen_m2={"head": 250.5, "sweep": 300.0},
    ),
    "TeleopCommand": _m(
        "TeleopCommand", source="operator", stamp_ns=20, curvature=0.0625, speed=0.25
    ),
    "ClockTick": _m("ClockTick", stamp_ns=21, speedup=8.0),
    "Handover": _m("Handover", role="bridge", name="bridge", instance="rover1:4243", stamp_ns=25),
    "EStop": _m("EStop", engaged=True, source="operator", stamp_ns=22, reason="red button"),
    "ArbiterReport": _m(
        "ArbiterReport",
        arbiter="turn",
        seq=23,
        stamp_ns=24,
        strategy="fusion",
        status="ok",
        mode="road",
        weights_version=9,
        space=CURV5,
        behaviors=[
            {
                "name": "avoid",
                "status": "valid",
                "weight": 2.0,
                "age_s": 0.125,
                "votes": f32(-1, -0.5, 0, 0.5, 1),
                "max_speed": None,
                "instance": "rover1:4242",
                "contribution": 0.25,
                "veto": b"\x03",
            },
            {
                "name": "old",
                "status": "stale",
                "weight": 1.0,
                "age_s": 3.5,
                "votes": b"",
                "max_speed": 1.5,
                "instance": "",
                "contribution": None,
                "veto": b"",
            },
        ],
        weighted=f32(-1, -0.5, 0, 0.5, 1),
        smoothed=f32(-0.75, -0.5, 0, 0.5, 0.75),
        chosen_bin=4,
        command=0.125,
        latency_s={"avoid": 0.125},
        axes=[],
        chosen_index=[4],
        decision={"curvature": 0.125},
        candidates=[
            {
                "name": "avoid",
                "status": "space",
                "weight": 2.0,
                "age_s": 0.0,
                "votes": b"",
                "max_speed": None,
                "instance": "rover1:4243",
                "contribution": None,
                "veto": b"",
            }
        ],
        pose={"x": 1.5, "y": -0.25, "theta": 0.5, "frame": "odom"},
        core="damn.arbiters.steer:TurnCore",
        config={"bins": 5, "max_curvature": 0.125, "weights": {"avoid": 2.0}},
        vetoed=b"\x03",
    ),
    "NodeStatus": _m(
        "NodeStatus",
        name="turn",
        role="arbiter",
        host="rover1",
        pid=4242,
        started_ns=25,
        stats={"msgs_in": 10, "decode_errors": 1, "decode_errors.range": 1},
        info={"kind": "turn", "cycles": "12"},
    ),
}


def assert_decoded(msg: Any, expected: dict[str, Any], path: str = "$") -> None:
    """Every key of ``expected`` (a plain-msgpack map) equals the decoded attribute."""
    for key, value in expected.items():
        if key == "type":
            assert type(msg).__name__ == value, path
            continue
        got = getattr(msg, key)
        where = f"{path}.{key}"
        if isinstance(value, dict) and isinstance(got, msgspec.Struct):
            assert_decoded(got, value, where)
        elif isinstance(value, list) and value and isinstance(value[0], dict):
            assert len(got) == len(value), where
            for i, (g, v) in enumerate(zip(got, value, strict=True)):
                assert_decoded(g, v, f"{where}[{i}]")
        elif isinstance(value, bool) or value is None:
            assert got is value, where
        else:
            assert got == value, where
            assert type(got) is type(value) or (type(value) is int and type(got) is float), where


def test_built_covers_every_message_type() -> None:
    assert set(BUILT) == set(MESSAGE_TYPES)
    for name, obj in BUILT.items():
        documented = [r.field for r in MESSAGE_TABLES[name]]
        assert list(obj) == ["type", "v", *documented], name


@pytest.mark.parametrize("name", sorted(MESSAGE_TYPES))
def test_plain_msgpack_decodes_to_the_expected_values(name: str) -> None:
    raw = packb(BUILT[name])
    for codec in (Codec(MESSAGE_TYPES[name]), ANY_CODEC):
        msg = codec.decode(raw)
        assert type(msg) is MESSAGE_TYPES[name]
        assert msg.v == 1
        assert_decoded(msg, BUILT[name])


@pytest.mark.parametrize("name", sorted(MESSAGE_TYPES))
def test_float32_scalars_are_accepted(name: str) -> None:
    msg = ANY_CODEC.decode(packb(BUILT[name], use_single_float=True))
    assert_decoded(msg, BUILT[name])  # the built values are exact in float32


@pytest.mark.parametrize("name", sorted(MESSAGE_TYPES))
def test_key_order_does_not_matter(name: str) -> None:
    def reverse(obj: Any) -> Any:
        if isinstance(obj, dict):
            return {k: reverse(obj[k]) for k in reversed(list(obj))}
        if isinstance(obj, list):
            return [reverse(v) for v in obj]
        return obj

    shuffled = reverse(BUILT[name])
    assert list(shuffled)[-1] == "type"
    assert ANY_CODEC.decode(packb(shuffled)) == ANY_CODEC.decode(packb(BUILT[name]))


def test_integers_are_accepted_in_float_fields() -> None:
    obj = _m(
        "VehicleState",
        stamp_ns=1,
        pose={"x": 3, "y": -4, "theta": 0},
        speed=2,
        curvature=0,
    )
    msg = ANY_CODEC.decode(packb(obj))
    assert (msg.pose.x, msg.pose.y, msg.speed) == (3.0, -4.0, 2.0)
    assert isinstance(msg.pose.x, float)


def test_every_integer_encoding_is_accepted() -> None:
    stamp = 1_700_000_000_123_456_789
    raw = packb(_m("ClockTick", stamp_ns=stamp))
    uint64 = b"\xcf" + struct.pack(">Q", stamp)
    assert raw.count(uint64) == 1
    int64 = raw.replace(uint64, b"\xd3" + struct.pack(">q", stamp))
    assert ANY_CODEC.decode(int64).stamp_ns == stamp
    for value in (0, 1, 127, 128, 255, 256, 65535, 65536, 2**32, -1, -32, -33, -(2**63), 2**64 - 1):
        assert ANY_CODEC.decode(packb(_m("ClockTick", stamp_ns=value))).stamp_ns == value


def test_float_is_refused_in_an_integer_field() -> None:
    with pytest.raises(WireError) as info:
        ANY_CODEC.decode(packb(_m("ClockTick", stamp_ns=1.0)))
    assert info.value.reason == "schema"


@pytest.mark.parametrize("n", [5, 51, 100, 20_000])
def test_bin8_bin16_bin32_arrays(n: int) -> None:
    votes = [((i % 5) - 2) / 2 for i in range(n)]
    raw = packb(_m("TurnVotes", header=HEADER, space={**CURV5, "n": n}, votes=f32(*votes)))
    msg = ANY_CODEC.decode(raw)
    assert msg.array().tolist() == votes


# (type, field) pairs that have a default, from the doc's tables
DEFAULTED = [
    (name, row.field, row.default)
    for name, rows in sorted(MESSAGE_TABLES.items())
    for row in rows
    if row.default.startswith("default ")
]


@pytest.mark.parametrize(("name", "field", "default"), DEFAULTED)
def test_omitting_a_field_with_a_default(name: str, field: str, default: str) -> None:
    obj = dict(BUILT[name])
    gone = ("space", "votes") if name == "SpeedVotes" and field in ("space", "votes") else (field,)
    for key in gone:  # a SpeedVotes' votes and space go together
        del obj[key]
    msg = ANY_CODEC.decode(packb(obj))
    assert getattr(msg, field) == documented_default(default)


@pytest.mark.parametrize(
    ("path", "field", "value"),
    [(("header", "pose"), "frame", "odom"), (("header",), "ttl_s", 1.0)],
)
def test_omitting_an_embedded_field_with_a_default(
    path: tuple[str, ...], field: str, value: Any
) -> None:
    obj = unpackb(packb(BUILT["TurnVotes"]))
    parent = obj
    for step in path:
        parent = parent[step]
    del parent[field]
    msg = ANY_CODEC.decode(packb(obj))
    holder: Any = msg
    for step in path:
        holder = getattr(holder, step)
    assert getattr(holder, field) == value


def test_minimal_messages_with_only_required_fields() -> None:
    minimal = {
        "type": "SpeedVotes",
        "v": 1,
        "header": {"source": "slow", "seq": 0, "stamp_ns": 0, "pose": {"x": 0, "y": 0, "theta": 0}},
        "max_speed": 0.5,
    }
    msg = ANY_CODEC.decode(packb(minimal))
    assert (msg.space, msg.votes, msg.header.ttl_s, msg.header.pose.frame) == (
        None,
        b"",
        1.0,
        "odom",
    )
    tick = ANY_CODEC.decode(packb({"type": "ClockTick", "v": 1, "stamp_ns": 3}))
    assert tick.speedup == 1.0


def test_missing_v_is_read_as_1() -> None:
    obj = dict(BUILT["TurnCommand"])
    del obj["v"]
    assert ANY_CODEC.decode(packb(obj)).v == 1


def test_nil_for_optional_fields() -> None:
    obj = dict(BUILT["SpeedVotes"], space=None, votes=b"")
    msg = ANY_CODEC.decode(packb(obj))
    assert msg.space is None
    assert msg.max_speed == 1.5
    report = dict(BUILT["ArbiterReport"], space=None, command=None)
    msg = ANY_CODEC.decode(packb(report))
    assert msg.space is None
    assert msg.command is None


def _with_unknown_fields(obj: dict[str, Any], name: str) -> dict[str, Any]:
    """``obj`` (a map documented under ``name``) and its embedded maps, each with a new key."""
    out = dict(obj)
    for row in ALL_TABLES[name]:
        if (m := re.fullmatch(r"map \((\w+)\)( or nil)?", row.wire)) and out[row.field]:
            out[row.field] = _with_unknown_fields(out[row.field], m.group(1))
        elif m := re.fullmatch(r"array of map \((\w+)\)", row.wire):
            out[row.field] = [_with_unknown_fields(v, m.group(1)) for v in out[row.field]]
    out["zz_added_in_a_later_v1"] = {
        "a": [1, 2.5, b"\x00", None, "x"],
        "ext": msgpack.ExtType(7, b"z"),
    }
    return out


@pytest.mark.parametrize("name", sorted(MESSAGE_TYPES))
def test_unknown_fields_are_ignored_everywhere(name: str) -> None:
    extended = _with_unknown_fields(BUILT[name], name)
    assert packb(extended).count(b"zz_added_in_a_later_v1") > (1 if "header" in extended else 0)
    assert ANY_CODEC.decode(packb(extended)) == ANY_CODEC.decode(packb(BUILT[name]))


@pytest.mark.parametrize("name", sorted(MESSAGE_TYPES))
def test_v2_is_refused_with_reason_version(name: str) -> None:
    raw = packb(dict(BUILT[name], v=2))
    for codec in (ANY_CODEC, Codec(MESSAGE_TYPES[name])):
        with pytest.raises(WireError) as info:
            codec.decode(raw)
        assert info.value.reason == "version"


@pytest.mark.parametrize("v", [0, 3, "1", 1.0, None])
def test_other_v_values_are_refused_with_reason_version(v: Any) -> None:
    with pytest.raises(WireError) as info:
        ANY_CODEC.decode(packb(dict(BUILT["ModeState"], v=v)))
    assert info.value.reason == "version"


@pytest.mark.parametrize(
    ("change", "reason"),
    [
        ({"type": "NoSuchType"}, "schema"),
        ({"votes": "\x00\x00\x80\xbf" * 5}, "schema"),  # str, not bin
        ({"votes": [-1.0, -0.5, 0.0, 0.5, 1.0]}, "schema"),  # array, not bin
        ({"votes": f32(0, 0, 0, 0)}, "length"),
        ({"votes": f32(0, 0, float("nan"), 0, 0)}, "nonfinite"),
        ({"votes": f32(0, 0, 1.5, 0, 0)}, "range"),
        ({"space": dict(CURV5, kind="steering")}, "schema"),
        ({"space": dict(CURV5, lo=0.5)}, "range"),
        ({"header": dict(HEADER, source="")}, "schema"),
        ({"header": dict(HEADER, ttl_s=0)}, "range"),
    ],
)
def test_documented_refusals(change: dict[str, Any], reason: str) -> None:
    with pytest.raises(WireError) as info:
        ANY_CODEC.decode(packb(dict(BUILT["TurnVotes"], **change)))
    assert info.value.reason == reason


def test_missing_type_tag_is_refused_by_the_any_decoder() -> None:
    obj = dict(BUILT["HeadState"])
    del obj["type"]
    with pytest.raises(WireError) as info:
        ANY_CODEC.decode(packb(obj))
    assert info.value.reason == "schema"


def test_another_type_on_a_typed_key_is_refused() -> None:
    with pytest.raises(WireError) as info:
        Codec(TurnVotes).decode(packb(BUILT["SpeedVotes"]))
    assert info.value.reason == "schema"


def test_trailing_bytes_and_empty_payload_are_not_msgpack() -> None:
    for raw in (b"", packb(BUILT["ClockTick"]) + b"\x00", packb(BUILT["ClockTick"])[:-1]):
        with pytest.raises(WireError) as info:
            ANY_CODEC.decode(raw)
        assert info.value.reason == "not_msgpack"


# --------------------------------------------------------------------------- project -> msgpack


PY_TYPES = {"int": int, "float": float, "str": str, "bool": bool, "bin": bytes}


def check_documented(obj: Any, wire: str, expected: Any, where: str) -> None:
    """``obj`` (from msgpack.unpackb) has the documented ``wire`` type and ``expected``'s value."""
    if wire.endswith(" or nil"):
        if expected is None:
            assert obj is None, where
            return
        wire = wire.removesuffix(" or nil")
    if m := re.fullmatch(r"map \((\w+)\)", wire):
        assert isinstance(obj, dict), where
        check_struct(obj, m.group(1), expected, where, message=False)
    elif m := re.fullmatch(r"array of (.+)", wire):
        assert isinstance(obj, list), where
        assert len(obj) == len(expected), where
        for i, (o, e) in enumerate(zip(obj, expected, strict=True)):
            check_documented(o, m.group(1), e, f"{where}[{i}]")
    elif m := re.fullmatch(r"map str → (.+)", wire):
        assert isinstance(obj, dict), where
        assert set(obj) == set(expected), where
        for k, v in obj.items():
            assert isinstance(k, str), where
            check_documented(v, m.group(1), expected[k], f"{where}[{k!r}]")
    elif wire == "any":  # JSON-like data (a core's configuration): compared as plain data
        assert obj == msgspec.to_builtins(expected), where
    else:
        py = PY_TYPES[wire]
        assert type(obj) is py, f"{where}: {type(obj).__name__}, documented {wire}"
        assert obj == expected, where


def check_struct(obj: dict[str, Any], name: str, msg: Any, where: str, *, message: bool) -> None:
    rows = ALL_TABLES[name]
    header = ["type", "v"] if message else []
    assert list(obj) == [*header, *(r.field for r in rows)], f"{where}: keys and their order"
    if message:
        assert obj["type"] == name
        assert type(obj["v"]) is int
        assert obj["v"] == 1
    for row in rows:
        check_documented(obj[row.field], row.wire, getattr(msg, row.field), f"{where}.{row.field}")


@pytest.mark.parametrize("name", sorted(MESSAGE_TYPES))
def test_project_encoding_reads_back_as_documented(name: str) -> None:
    msg = ANY_CODEC.decode(packb(BUILT[name]))
    raw = encode(msg)
    obj = unpackb(raw)
    check_struct(obj, name, msg, name, message=True)
    assert obj == unpackb(packb(BUILT[name]))  # and it is what the foreign client built


@pytest.mark.parametrize("name", sorted(MESSAGE_TYPES))
def test_project_sends_every_field_even_defaults(name: str) -> None:
    t = MESSAGE_TYPES[name]
    required = {
        f.encode_name: getattr(ANY_CODEC.decode(packb(BUILT[name])), f.encode_name)
        for f in msgspec.structs.fields(t)
        if f.required
    }
    if name == "SpeedVotes":
        required["max_speed"] = 1.0  # one of max_speed / space is needed to be valid
    obj = unpackb(encode(t(**required)))
    assert list(obj) == ["type", "v", *(r.field for r in MESSAGE_TABLES[name])]


def test_project_floats_are_float64_and_arrays_little_endian_float32() -> None:
    raw = encode(ANY_CODEC.decode(packb(BUILT["HeadState"])))
    assert b"\xcb" + struct.pack(">d", -0.75) in raw
    votes = unpackb(encode(ANY_CODEC.decode(packb(BUILT["TurnVotes"]))))["votes"]
    assert struct.unpack("<5f", votes) == (-1.0, -0.5, 0.0, 0.5, 1.0)


# --------------------------------------------------------------------------- worked example


EXAMPLE = TurnVotes(
    header=VoteHeader(
        source="avoid",
        seq=42,
        stamp_ns=1_700_000_000_123_456_789,
        pose=Pose2D(x=1.5, y=-0.25, theta=0.5),
        ttl_s=0.5,
        instance="rover1:4242",
    ),
    space=SpaceSpec(kind="curvature", lo=-0.125, hi=0.125, n=5),
    votes=f32(-1.0, -0.5, 0.0, 0.5, 1.0),
    veto=b"\x01",
)


def _doc_hex_dump() -> bytes:
    m = re.search(r"<!-- turnvotes-hex -->\s*```text\n(.*?)```", TEXT, flags=re.S)
    assert m, "the worked example's hex block is missing"
    data = bytearray()
    for line in m.group(1).strip().splitlines():
        offset, _, hexes = line.partition("  ")
        assert int(offset, 16) == len(data), line
        data += bytes.fromhex(hexes)
    return bytes(data)


def test_worked_example_hex_dump_is_what_the_project_encodes() -> None:
    raw = _doc_hex_dump()
    assert raw == encode(EXAMPLE)
    assert f"Encoded, {len(raw)} bytes" in TEXT


def test_worked_example_reads_as_annotated() -> None:
    obj = unpackb(_doc_hex_dump())
    assert obj == {
        "type": "TurnVotes",
        "v": 1,
        "header": {
            "source": "avoid",
            "seq": 42,
            "stamp_ns": 1_700_000_000_123_456_789,
            "pose": {"x": 1.5, "y": -0.25, "theta": 0.5, "frame": "odom"},
            "ttl_s": 0.5,
            "instance": "rover1:4242",
        },
        "space": {"kind": "curvature", "lo": -0.125, "hi": 0.125, "n": 5},
        "votes": struct.pack("<5f", -1.0, -0.5, 0.0, 0.5, 1.0),
        "veto": b"\x01",
    }
    assert ANY_CODEC.decode(_doc_hex_dump()) == EXAMPLE
