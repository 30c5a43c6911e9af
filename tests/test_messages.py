"""Unit and property tests of the wire types (damn.messages) and key expressions (damn.topics).

Every message type round-trips through its Codec and through ANY_CODEC; arbitrary
bytes and mutated encodings only ever raise WireError; well-formed but wrong
payloads are refused with the documented reason (docs/protocol.md).
"""

from __future__ import annotations

import json
import re
import string
import struct
from collections.abc import Callable
from typing import Any

import msgpack  # type: ignore[import-untyped]
import msgspec
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from damn.messages import (
    ANY_CODEC,
    MESSAGE_TYPES,
    SCHEMA_VERSION,
    WIRE_REASONS,
    ArbiterReport,
    BehaviorEntry,
    ClockTick,
    Codec,
    Command,
    DriveCommand,
    EStop,
    GridVotes,
    Handover,
    HeadState,
    Message,
    ModeEvent,
    ModeState,
    NodeStatus,
    PanTiltCommand,
    Pose2D,
    RangeScan,
    Region,
    RegionVotes,
    SimStatus,
    SpaceSpec,
    SpeedCommand,
    SpeedVotes,
    TeleopCommand,
    TurnCommand,
    TurnVotes,
    UtilityVotes,
    VehicleState,
    VoteHeader,
    Votes,
    WeightTable,
    WireError,
    encode,
    from_builtins,
    pack_f32,
    to_builtins,
    unpack_f32,
)
from damn.topics import Topics, check_name, keyexpr_matches

FAST = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
FUZZ = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])

TYPE_NAMES = sorted(MESSAGE_TYPES)
ALL_CODECS: list[tuple[str, Codec[Any]]] = [("ANY", ANY_CODEC)] + [
    (name, Codec(MESSAGE_TYPES[name])) for name in TYPE_NAMES
]

# --------------------------------------------------------------------------- strategies

names = st.text(alphabet=string.ascii_letters + string.digits + "_-.", min_size=1, max_size=12)
texts = st.text(max_size=16)
i64 = st.integers(-(2**63), 2**63 - 1)
finite = st.floats(allow_nan=False, allow_infinity=False)
f32 = st.floats(width=32, allow_nan=False, allow_infinity=False)
unit32 = st.floats(-1.0, 1.0, width=32)
nonneg = st.floats(0.0, 1e9)
positive = st.floats(1e-9, 1e9)


def f32_bytes(elements: st.SearchStrategy[float], size: int) -> st.SearchStrategy[bytes]:
    return st.lists(elements, min_size=size, max_size=size).map(pack_f32)


poses = st.builds(Pose2D, x=finite, y=finite, theta=finite, frame=texts)
headers = st.builds(VoteHeader, source=names, seq=i64, stamp_ns=i64, pose=poses, ttl_s=positive)


@st.composite
def spaces(draw: st.DrawFn, kind: str | None = None) -> SpaceSpec:
    lo = draw(st.floats(-1e6, 1e6))
    hi = lo + draw(st.floats(1e-3, 1e6))
    k = kind if kind is not None else draw(st.sampled_from(["curvature", "speed"]))
    return SpaceSpec(kind=k, lo=lo, hi=hi, n=draw(st.integers(2, 48)))  # type: ignore[arg-type]


@st.composite
def turn_votes(draw: st.DrawFn) -> TurnVotes:
    space = draw(spaces("curvature"))
    return TurnVotes(header=draw(headers), space=space, votes=draw(f32_bytes(unit32, space.n)))


@st.composite
def grid_votes(draw: st.DrawFn) -> GridVotes:
    x, y = draw(spaces("curvature")), draw(spaces("speed"))
    votes = draw(f32_bytes(unit32, x.n * y.n))
    return GridVotes(header=draw(headers), x=x, y=y, votes=votes)


kinds = st.from_regex(r"[a-z][a-z0-9_.-]{0,15}", fullmatch=True)


@st.composite
def any_votes(draw: st.DrawFn) -> Votes:
    names = draw(st.lists(kinds, min_size=1, max_size=3, unique=True))
    axes = [draw(spaces(k)) for k in names]
    n = 1
    for a in axes:
        n *= a.n
    if n > 4096:  # keep examples small
        axes = [SpaceSpec(kind=a.kind, lo=a.lo, hi=a.hi, n=2) for a in axes]
        n = 2 ** len(axes)
    return Votes(header=draw(headers), axes=axes, votes=draw(f32_bytes(unit32, n)))


@st.composite
def speed_votes(draw: st.DrawFn) -> SpeedVotes:
    which = draw(st.sampled_from(["max", "bins", "both"]))
    max_speed = draw(nonneg) if which != "bins" else None
    if which == "max":
        return SpeedVotes(header=draw(headers), max_speed=max_speed)
    space = draw(spaces("speed"))
    votes = draw(f32_bytes(unit32, space.n))
    return SpeedVotes(header=draw(headers), max_speed=max_speed, space=space, votes=votes)


@st.composite
def regions(draw: st.DrawFn) -> Region:
    k = draw(st.integers(3, 8))
    return Region(points=draw(f32_bytes(f32, 2 * k)), value=draw(st.floats(-1.0, 1.0)))


@st.composite
def utility_votes(draw: st.DrawFn) -> UtilityVotes:
    n = draw(st.integers(0, 16))
    return UtilityVotes(
        header=draw(headers),
        x=draw(f32_bytes(f32, n)),
        y=draw(f32_bytes(f32, n)),
        utility=draw(f32_bytes(unit32, n)),
        sigma=draw(f32_bytes(st.floats(0.0, 1e6, width=32), n)),
        radius=draw(positive),
    )


@st.composite
def range_scans(draw: st.DrawFn) -> RangeScan:
    n = draw(st.integers(0, 64))
    return RangeScan(
        stamp_ns=draw(i64),
        pose=draw(poses),
        angle_min=draw(finite),
        angle_increment=draw(finite),
        max_range=draw(finite),
        ranges=draw(f32_bytes(f32, n)),
    )


entries = st.builds(
    BehaviorEntry,
    name=names,
    status=st.sampled_from(["valid", "stale", "pose", "future", "unknown", "zero_weight", "space"]),
    weight=finite,
    age_s=finite,
    votes=st.lists(f32, max_size=8).map(pack_f32),
    max_speed=st.none() | finite,
)

reports = st.builds(
    ArbiterReport,
    arbiter=names,
    seq=i64,
    stamp_ns=i64,
    strategy=st.sampled_from(["fusion", "priority", "average"]),
    status=st.sampled_from(["ok", "no_valid_votes"]),
    mode=texts,
    weights_version=i64,
    space=st.none() | spaces(),
    behaviors=st.lists(entries, max_size=4),
    weighted=st.lists(f32, max_size=8).map(pack_f32),
    smoothed=st.lists(f32, max_size=8).map(pack_f32),
    chosen_bin=i64,
    command=st.none() | finite,
    latency_s=st.dictionaries(names, finite, max_size=4),
)

STRATEGIES: dict[str, st.SearchStrategy[Any]] = {
    "Votes": any_votes(),
    "Command": st.builds(
        Command,
        source=texts,
        seq=i64,
        stamp_ns=i64,
        values=st.dictionaries(kinds, finite, min_size=1, max_size=4),
    ),
    "TurnVotes": turn_votes(),
    "SpeedVotes": speed_votes(),
    "GridVotes": grid_votes(),
    "RegionVotes": st.builds(RegionVotes, header=headers, regions=st.lists(regions(), max_size=4)),
    "UtilityVotes": utility_votes(),
    "TurnCommand": st.builds(TurnCommand, source=texts, seq=i64, stamp_ns=i64, curvature=finite),
    "SpeedCommand": st.builds(SpeedCommand, source=texts, seq=i64, stamp_ns=i64, speed=finite),
    "DriveCommand": st.builds(
        DriveCommand, source=texts, seq=i64, stamp_ns=i64, curvature=finite, speed=finite
    ),
    "PanTiltCommand": st.builds(
        PanTiltCommand, source=texts, seq=i64, stamp_ns=i64, pan=finite, tilt=finite
    ),
    "WeightTable": st.builds(
        WeightTable,
        arbiter=names,
        mode=texts,
        version=i64,
        weights=st.dictionaries(texts, nonneg, max_size=6),
        default_weight=nonneg,
    ),
    "ModeState": st.builds(ModeState, mode=texts, version=i64, stamp_ns=i64),
    "ModeEvent": st.builds(ModeEvent, event=texts, source=texts, stamp_ns=i64),
    "VehicleState": st.builds(
        VehicleState, stamp_ns=i64, pose=poses, speed=finite, curvature=finite
    ),
    "HeadState": st.builds(HeadState, stamp_ns=i64, pan=finite, tilt=finite),
    "RangeScan": range_scans(),
    "SimStatus": st.builds(
        SimStatus,
        stamp_ns=i64,
        scenario=texts,
        pose=poses,
        speed=finite,
        distance_to_goal=finite,
        goal_reached=st.booleans(),
        collisions=i64,
        in_collision=st.booleans(),
        min_clearance=finite,
        clearance=finite,
        distance_travelled=finite,
        timed_out=st.booleans(),
    ),
    "TeleopCommand": st.builds(
        TeleopCommand, source=texts, stamp_ns=i64, curvature=finite, speed=finite
    ),
    "ClockTick": st.builds(ClockTick, stamp_ns=i64, speedup=finite),
    "Handover": st.builds(Handover, role=texts, name=texts, instance=texts, stamp_ns=i64),
    "EStop": st.builds(EStop, engaged=st.booleans(), source=texts, stamp_ns=i64, reason=texts),
    "ArbiterReport": reports,
    "NodeStatus": st.builds(
        NodeStatus,
        name=names,
        role=names,
        host=texts,
        pid=i64,
        started_ns=i64,
        stats=st.dictionaries(texts, i64, max_size=6),
        info=st.dictionaries(texts, texts, max_size=6),
    ),
}

# --------------------------------------------------------------------------- fixed samples

POSE = Pose2D(x=1.0, y=-2.0, theta=0.25)
HEADER = VoteHeader(source="avoid", seq=3, stamp_ns=1_700_000_000_000_000_000, pose=POSE)
CURV = SpaceSpec(kind="curvature", lo=-0.125, hi=0.125, n=5)
VOTES5 = pack_f32([-1.0, -0.5, 0.0, 0.5, 1.0])
SQUARE = pack_f32([0, 0, 1, 0, 1, 1, 0, 1])

SAMPLES: dict[str, Message] = {
    "Votes": Votes(
        header=HEADER,
        axes=[
            SpaceSpec(kind="heading", lo=-3.0, hi=3.0, n=5),
            SpaceSpec(kind="speed", lo=0.0, hi=2.0, n=2),
        ],
        votes=pack_f32([-1.0, -0.5, 0.0, 0.25, 0.5, 1.0, 0.0, 0.0, 0.0, 0.0]),
    ),
    "Command": Command(source="helm", seq=1, stamp_ns=5, values={"heading": 0.5, "speed": 1.0}),
    "TurnVotes": TurnVotes(header=HEADER, space=CURV, votes=VOTES5),
    "GridVotes": GridVotes(
        header=HEADER,
        x=CURV,
        y=SpaceSpec(kind="speed", lo=0.0, hi=2.0, n=2),
        votes=pack_f32([-1.0, -0.5, 0.0, 0.25, 0.5, 1.0, 0.0, 0.0, 0.0, 0.0]),
    ),
    "SpeedVotes": SpeedVotes(
        header=HEADER,
        max_speed=1.5,
        space=SpaceSpec(kind="speed", lo=0.0, hi=2.0, n=5),
        votes=VOTES5,
    ),
    "RegionVotes": RegionVotes(header=HEADER, regions=[Region(points=SQUARE, value=0.5)]),
    "UtilityVotes": UtilityVotes(
        header=HEADER,
        x=pack_f32([1, 2]),
        y=pack_f32([3, 4]),
        utility=pack_f32([0.5, -0.5]),
        sigma=pack_f32([0.1, 0.2]),
        radius=0.75,
    ),
    "TurnCommand": TurnCommand(source="turn", seq=1, stamp_ns=5, curvature=0.01),
    "SpeedCommand": SpeedCommand(source="speed", seq=1, stamp_ns=5, speed=1.25),
    "DriveCommand": DriveCommand(source="drive", seq=1, stamp_ns=5, curvature=0.01, speed=1.0),
    "PanTiltCommand": PanTiltCommand(source="fov", seq=1, stamp_ns=5, pan=0.5, tilt=-0.25),
    "WeightTable": WeightTable(
        arbiter="turn", mode="explore", version=4, weights={"avoid": 2.0, "goal": 1.0}
    ),
    "ModeState": ModeState(mode="explore", version=4, stamp_ns=5),
    "ModeEvent": ModeEvent(event="goal_reached", source="goal", stamp_ns=5),
    "VehicleState": VehicleState(stamp_ns=5, pose=POSE, speed=1.0, curvature=-0.05),
    "HeadState": HeadState(stamp_ns=5, pan=0.1, tilt=0.2),
    "RangeScan": RangeScan(
        stamp_ns=5,
        pose=POSE,
        angle_min=-1.5,
        angle_increment=0.5,
        max_range=10.0,
        ranges=pack_f32([1, 2, 10, 3, 4, 5, 6]),
    ),
    "SimStatus": SimStatus(
        stamp_ns=5,
        scenario="corridor",
        pose=POSE,
        speed=1.0,
        distance_to_goal=12.5,
        goal_reached=False,
        collisions=1,
        in_collision=False,
        min_clearance=-0.25,
        clearance=0.5,
        distance_travelled=3.0,
        timed_out=True,
    ),
    "TeleopCommand": TeleopCommand(source="operator", stamp_ns=5, curvature=0.05, speed=0.5),
    "ClockTick": ClockTick(stamp_ns=5, speedup=4.0),
    "Handover": Handover(role="bridge", name="bridge", instance="rover1:4243", stamp_ns=6),
    "EStop": EStop(engaged=True, source="operator", stamp_ns=5, reason="test"),
    "ArbiterReport": ArbiterReport(
        arbiter="turn",
        seq=9,
        stamp_ns=5,
        strategy="fusion",
        status="ok",
        mode="explore",
        weights_version=4,
        space=CURV,
        behaviors=[
            BehaviorEntry(name="avoid", status="valid", weight=1.0, age_s=0.1, votes=VOTES5)
        ],
        weighted=VOTES5,
        smoothed=VOTES5,
        chosen_bin=4,
        command=0.125,
        latency_s={"avoid": 0.1},
    ),
    "NodeStatus": NodeStatus(
        name="turn",
        role="arbiter",
        host="h",
        pid=42,
        started_ns=5,
        stats={"msgs_in": 3},
        info={"kind": "turn"},
    ),
}


def builtins_of(name: str) -> dict[str, Any]:
    """The sample as plain MessagePack-level data (a fresh, mutable copy)."""
    out: dict[str, Any] = msgpack.unpackb(encode(SAMPLES[name]), raw=False)
    return out


def pack(obj: Any) -> bytes:
    data: bytes = msgpack.packb(obj, use_bin_type=True)
    return data


def reason_of(codec: Codec[Any], data: bytes) -> str:
    with pytest.raises(WireError) as info:
        codec.decode(data)
    assert info.value.reason in WIRE_REASONS
    return info.value.reason


# --------------------------------------------------------------------------- coverage guards


def test_strategies_and_samples_cover_every_message_type() -> None:
    assert set(STRATEGIES) == set(MESSAGE_TYPES)
    assert set(SAMPLES) == set(MESSAGE_TYPES)
    for name, msg in SAMPLES.items():
        assert type(msg).__name__ == name
        msg.check()


def test_wire_reasons_are_the_documented_six() -> None:
    assert WIRE_REASONS == ("not_msgpack", "schema", "version", "length", "nonfinite", "range")
    assert SCHEMA_VERSION == 1


# --------------------------------------------------------------------------- round trips


@pytest.mark.parametrize("name", TYPE_NAMES)
@FAST
@given(data=st.data())
def test_every_type_round_trips(name: str, data: st.DataObject) -> None:
    msg = data.draw(STRATEGIES[name])
    msg.check()  # the strategy builds valid instances
    raw = encode(msg)
    codec: Codec[Any] = Codec(MESSAGE_TYPES[name])
    assert codec.encode(msg) == raw
    back = codec.decode(raw)
    assert back == msg
    assert type(back) is type(msg)
    assert ANY_CODEC.decode(raw) == msg


@pytest.mark.parametrize("name", TYPE_NAMES)
def test_fixed_samples_round_trip(name: str) -> None:
    msg = SAMPLES[name]
    assert ANY_CODEC.decode(encode(msg)) == msg
    assert Codec(type(msg)).decode(bytearray(encode(msg))) == msg
    assert Codec(type(msg)).decode(memoryview(encode(msg))) == msg


def test_pack_unpack_f32() -> None:
    values = [-1.0, 0.0, 0.5, 3.25]
    raw = pack_f32(values)
    assert raw == struct.pack("<4f", *values)
    assert list(unpack_f32(raw)) == values
    assert unpack_f32(b"").size == 0
    with pytest.raises(WireError) as info:
        unpack_f32(b"\x00" * 5)
    assert info.value.reason == "length"


def test_turn_votes_array() -> None:
    assert list(SAMPLES["TurnVotes"].array()) == [-1.0, -0.5, 0.0, 0.5, 1.0]  # type: ignore[attr-defined]


# --------------------------------------------------------------------------- robustness


def _decode_all(data: bytes) -> None:
    """Decode with ANY_CODEC and every per-type Codec: only WireError may come out."""
    for _label, codec in ALL_CODECS:
        try:
            msg = codec.decode(data)
        except WireError as e:
            assert e.reason in WIRE_REASONS  # noqa: PT017  random bytes may decode or not; only a raise is checked here
        else:
            msg.check()


@FUZZ
@given(data=st.binary(max_size=300))
def test_random_bytes_only_raise_wire_error(data: bytes) -> None:
    _decode_all(data)


@FUZZ
@given(name=st.sampled_from(TYPE_NAMES), tail=st.binary(max_size=64))
def test_random_bytes_after_a_valid_prefix_only_raise_wire_error(name: str, tail: bytes) -> None:
    raw = encode(SAMPLES[name])
    _decode_all(raw[: len(raw) // 2] + tail)


def _containers(inner: st.SearchStrategy[Any]) -> st.SearchStrategy[Any]:
    # A named function, not a lambda: hypothesis reads the source of ``extend`` to check
    # that it uses its argument; its reading of a lambda's source is heuristic and once
    # failed in a full run (HypothesisDeprecationWarning, an error under our filters).
    return st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4)


msgpack_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64 - 1)
    | st.floats()
    | st.floats(width=32)
    | st.text(max_size=8)
    | st.binary(max_size=24),
    _containers,
    max_leaves=8,
)


def _paths(obj: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    out = [prefix] if prefix else []
    if isinstance(obj, dict):
        for k, v in obj.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            out += _paths(v, (*prefix, i))
    return out


@FUZZ
@given(name=st.sampled_from(TYPE_NAMES), data=st.data())
def test_mutated_fields_only_raise_wire_error(name: str, data: st.DataObject) -> None:
    obj = builtins_of(name)
    for _ in range(data.draw(st.integers(1, 3))):
        paths = _paths(obj)
        if not paths:
            break
        path = data.draw(st.sampled_from(paths))
        parent = obj
        for step in path[:-1]:
            parent = parent[step]
        if isinstance(parent, dict) and data.draw(st.booleans()):
            del parent[path[-1]]
        else:
            parent[path[-1]] = data.draw(msgpack_values)
    _decode_all(pack(obj))


@FUZZ
@given(name=st.sampled_from(TYPE_NAMES), data=st.data())
def test_corrupted_bytes_only_raise_wire_error(name: str, data: st.DataObject) -> None:
    raw = bytearray(encode(SAMPLES[name]))
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(0, len(raw) - 1))
        op = data.draw(st.sampled_from(["set", "insert", "delete"]))
        if op == "set":
            raw[i] = data.draw(st.integers(0, 255))
        elif op == "insert":
            raw.insert(i, data.draw(st.integers(0, 255)))
        elif len(raw) > 1:
            del raw[i]
    _decode_all(bytes(raw))


def _deeply_nested_unknown_field(depth: int) -> bytes:
    # {"type": "ClockTick", "stamp_ns": 1, "junk": [[[...nil...]]]}: valid but for the junk
    return (
        b"\x83"
        + pack("type")
        + pack("ClockTick")
        + pack("stamp_ns")
        + pack(1)
        + pack("junk")
        + b"\x91" * depth
        + b"\xc0"
    )


def test_moderately_nested_unknown_field_is_skipped() -> None:
    assert ANY_CODEC.decode(_deeply_nested_unknown_field(100)) == ClockTick(stamp_ns=1)


@pytest.mark.parametrize(("label", "codec"), [ALL_CODECS[0], ("ClockTick", Codec(ClockTick))])
def test_deeply_nested_unknown_field_is_refused(label: str, codec: Codec[Any]) -> None:
    with pytest.raises(WireError):
        codec.decode(_deeply_nested_unknown_field(100_000))


# --------------------------------------------------------------------------- refusals by reason


@pytest.mark.parametrize("name", TYPE_NAMES)
def test_every_truncation_is_not_msgpack(name: str) -> None:
    raw = encode(SAMPLES[name])
    codec: Codec[Any] = Codec(MESSAGE_TYPES[name])
    for cut in range(len(raw)):
        assert reason_of(codec, raw[:cut]) == "not_msgpack", cut
        assert reason_of(ANY_CODEC, raw[:cut]) == "not_msgpack", cut


@pytest.mark.parametrize("name", TYPE_NAMES)
def test_trailing_bytes_are_not_msgpack(name: str) -> None:
    assert reason_of(ANY_CODEC, encode(SAMPLES[name]) + b"\xc0") == "not_msgpack"


@pytest.mark.parametrize("name", TYPE_NAMES)
def test_version_2_is_refused(name: str) -> None:
    obj = builtins_of(name)
    obj["v"] = 2
    assert reason_of(ANY_CODEC, pack(obj)) == "version"
    assert reason_of(Codec(MESSAGE_TYPES[name]), pack(obj)) == "version"


@pytest.mark.parametrize("bad_v", [0, 2, -1, 2**40, "1", 1.0, None, True, [1]])
def test_any_other_v_is_refused_as_version(bad_v: Any) -> None:
    obj = builtins_of("TurnCommand")
    obj["v"] = bad_v
    assert reason_of(ANY_CODEC, pack(obj)) == "version"


def test_version_2_with_a_changed_field_is_refused_as_version() -> None:
    obj = builtins_of("TurnVotes")
    obj["v"] = 2
    obj["votes"] = [-1.0, -0.5, 0.0, 0.5, 1.0]  # say v2 sent votes as an array of floats
    assert reason_of(ANY_CODEC, pack(obj)) == "version"


@pytest.mark.parametrize("name", TYPE_NAMES)
def test_wrong_type_tag_is_schema(name: str) -> None:
    obj = builtins_of(name)
    other = "ModeState" if name != "ModeState" else "ModeEvent"
    obj["type"] = other
    assert reason_of(Codec(MESSAGE_TYPES[name]), pack(obj)) == "schema"
    obj["type"] = "NoSuchMessage"
    assert reason_of(ANY_CODEC, pack(obj)) == "schema"
    del obj["type"]
    assert reason_of(ANY_CODEC, pack(obj)) == "schema"


REQUIRED_FIELDS = [
    (name, f.encode_name)
    for name in TYPE_NAMES
    for f in msgspec.structs.fields(MESSAGE_TYPES[name])
    if f.required
]


@pytest.mark.parametrize(("name", "field"), REQUIRED_FIELDS)
def test_missing_required_field_is_schema(name: str, field: str) -> None:
    obj = builtins_of(name)
    del obj[field]
    assert reason_of(ANY_CODEC, pack(obj)) == "schema"
    assert reason_of(Codec(MESSAGE_TYPES[name]), pack(obj)) == "schema"


@pytest.mark.parametrize(
    ("what", "path"),
    [
        ("pose.x", ("header", "pose", "x")),
        ("pose.frame", ("header", "pose", "frame")),
        ("header.source", ("header", "source")),
        ("header.seq", ("header", "seq")),
        ("space.n", ("space", "n")),
    ],
)
def test_missing_required_nested_field_is_schema(what: str, path: tuple[str, ...]) -> None:
    obj = builtins_of("TurnVotes")
    parent = obj
    for step in path[:-1]:
        parent = parent[step]
    del parent[path[-1]]
    expected = "ok" if what == "pose.frame" else "schema"  # frame has a default
    try:
        ANY_CODEC.decode(pack(obj))
        got = "ok"
    except WireError as e:
        got = e.reason
    assert got == expected


def _set(obj: dict[str, Any], path: tuple[Any, ...], value: Any) -> dict[str, Any]:
    parent: Any = obj
    for step in path[:-1]:
        parent = parent[step]
    parent[path[-1]] = value
    return obj


NAN = float("nan")
INF = float("inf")

# (message, path to change, new value, expected reason)
BAD_VALUES: list[tuple[str, tuple[Any, ...], Any, str]] = [
    # wrong MessagePack types
    ("TurnVotes", ("votes",), "abcd", "schema"),
    ("TurnVotes", ("votes",), [0.0, 0.0, 0.0, 0.0, 0.0], "schema"),
    ("TurnVotes", ("header", "stamp_ns"), 1.5, "schema"),
    ("TurnVotes", ("header", "seq"), "3", "schema"),
    ("TurnVotes", ("header", "pose", "x"), None, "schema"),
    ("TurnVotes", ("header", "source"), "", "schema"),
    ("TurnVotes", ("space", "kind"), "steering", "schema"),
    ("EStop", ("engaged",), 1, "schema"),
    ("WeightTable", ("weights",), {"avoid": "heavy"}, "schema"),
    ("NodeStatus", ("stats",), {"msgs_in": 1.5}, "schema"),
    ("RegionVotes", ("regions",), {"points": SQUARE, "value": 0.0}, "schema"),
    ("SpeedVotes", ("space",), None, "schema"),  # votes without a space
    # array lengths
    ("TurnVotes", ("votes",), pack_f32([0.0] * 4), "length"),
    ("TurnVotes", ("votes",), pack_f32([0.0] * 6), "length"),
    ("TurnVotes", ("votes",), b"\x00" * 5, "length"),
    ("TurnVotes", ("votes",), b"", "length"),
    ("SpeedVotes", ("votes",), pack_f32([0.0] * 3), "length"),
    ("UtilityVotes", ("y",), pack_f32([1.0]), "length"),
    ("UtilityVotes", ("sigma",), pack_f32([1.0, 1.0, 1.0]), "length"),
    ("UtilityVotes", ("x",), b"\x00" * 7, "length"),
    ("RegionVotes", ("regions", 0, "points"), pack_f32([0, 0, 1, 1]), "length"),
    ("RegionVotes", ("regions", 0, "points"), pack_f32([0, 0, 1, 1, 2, 2, 3]), "length"),
    ("RangeScan", ("ranges",), b"\x00" * 6, "length"),
    # non-finite numbers, in arrays and in scalars
    ("TurnVotes", ("votes",), pack_f32([0, 0, NAN, 0, 0]), "nonfinite"),
    ("TurnVotes", ("votes",), pack_f32([0, 0, INF, 0, 0]), "nonfinite"),
    ("TurnVotes", ("votes",), pack_f32([0, 0, -INF, 0, 0]), "nonfinite"),
    ("TurnVotes", ("header", "pose", "theta"), NAN, "nonfinite"),
    ("TurnVotes", ("header", "ttl_s"), INF, "nonfinite"),
    ("TurnVotes", ("space", "lo"), -INF, "nonfinite"),
    ("SpeedVotes", ("max_speed",), NAN, "nonfinite"),
    ("RegionVotes", ("regions", 0, "points"), pack_f32([0, 0, 1, NAN, 0, 1]), "nonfinite"),
    ("RegionVotes", ("regions", 0, "value"), NAN, "nonfinite"),
    ("UtilityVotes", ("utility",), pack_f32([NAN, 0]), "nonfinite"),
    ("UtilityVotes", ("radius",), INF, "nonfinite"),
    ("TurnCommand", ("curvature",), NAN, "nonfinite"),
    ("SpeedCommand", ("speed",), INF, "nonfinite"),
    ("DriveCommand", ("speed",), NAN, "nonfinite"),
    ("Command", ("values", "heading"), INF, "nonfinite"),
    ("Votes", ("axes", 0, "kind"), "Heading!", "schema"),
    ("Votes", ("axes", 1, "kind"), "heading", "schema"),
    ("Votes", ("axes", 0, "n"), 6, "length"),
    ("PanTiltCommand", ("tilt",), -INF, "nonfinite"),
    ("WeightTable", ("weights", "avoid"), INF, "nonfinite"),
    ("WeightTable", ("default_weight",), NAN, "nonfinite"),
    ("VehicleState", ("pose", "y"), NAN, "nonfinite"),
    ("VehicleState", ("curvature",), INF, "nonfinite"),
    ("HeadState", ("pan",), NAN, "nonfinite"),
    ("TeleopCommand", ("curvature",), INF, "nonfinite"),
    ("TeleopCommand", ("speed",), NAN, "nonfinite"),
    ("RangeScan", ("ranges",), pack_f32([1, NAN, 2]), "nonfinite"),
    ("RangeScan", ("max_range",), INF, "nonfinite"),
    # ranges
    ("TurnVotes", ("votes",), pack_f32([0, 0, 1.5, 0, 0]), "range"),
    ("TurnVotes", ("votes",), pack_f32([0, 0, -1.0001, 0, 0]), "range"),
    ("SpeedVotes", ("votes",), pack_f32([0, 0, 2, 0, 0]), "range"),
    ("TurnVotes", ("header", "ttl_s"), 0.0, "range"),
    ("TurnVotes", ("header", "ttl_s"), -1.0, "range"),
    ("TurnVotes", ("space", "lo"), 0.125, "range"),
    ("TurnVotes", ("space", "n"), 1, "range"),
    ("TurnVotes", ("space", "n"), 100_001, "range"),
    ("RegionVotes", ("regions", 0, "value"), 1.01, "range"),
    ("UtilityVotes", ("utility",), pack_f32([0.5, -1.5]), "range"),
    ("UtilityVotes", ("sigma",), pack_f32([0.5, -0.1]), "range"),
    ("UtilityVotes", ("radius",), 0.0, "range"),
    ("WeightTable", ("weights", "avoid"), -1.0, "range"),
    ("WeightTable", ("default_weight",), -0.1, "range"),
]


@pytest.mark.parametrize(
    ("name", "path", "value", "reason"),
    BAD_VALUES,
    ids=[f"{n}.{'.'.join(map(str, p))}-{r}" for n, p, _, r in BAD_VALUES],
)
def test_bad_values_are_refused_with_the_right_reason(
    name: str, path: tuple[Any, ...], value: Any, reason: str
) -> None:
    raw = pack(_set(builtins_of(name), path, value))
    assert reason_of(ANY_CODEC, raw) == reason
    assert reason_of(Codec(MESSAGE_TYPES[name]), raw) == reason


def test_speed_votes_needs_max_speed_or_space() -> None:
    obj = builtins_of("SpeedVotes")
    del obj["max_speed"], obj["space"], obj["votes"]
    assert reason_of(ANY_CODEC, pack(obj)) == "schema"
    obj["max_speed"] = None
    assert reason_of(ANY_CODEC, pack(obj)) == "schema"
    obj["max_speed"] = 0.0
    assert ANY_CODEC.decode(pack(obj)).max_speed == 0.0
    obj["max_speed"] = -0.5  # asks to reverse; the arbiter decides how far it may
    assert ANY_CODEC.decode(pack(obj)).max_speed == -0.5


def test_not_a_map_is_schema() -> None:
    for value in ([1, 2], 3, "TurnVotes", None, b"\x00", {1: 2}):
        assert reason_of(ANY_CODEC, pack(value)) == "schema"
        assert reason_of(Codec(TurnVotes), pack(value)) == "schema"


def test_boundary_values_are_accepted() -> None:
    obj = _set(builtins_of("TurnVotes"), ("votes",), pack_f32([-1.0, 1.0, -1.0, 1.0, 0.0]))
    assert ANY_CODEC.decode(pack(obj)).array().tolist() == [-1.0, 1.0, -1.0, 1.0, 0.0]
    obj = _set(builtins_of("SpeedVotes"), ("max_speed",), 0.0)
    assert ANY_CODEC.decode(pack(obj)).max_speed == 0.0
    obj = builtins_of("UtilityVotes")
    obj.update(x=b"", y=b"", utility=b"", sigma=b"")
    assert ANY_CODEC.decode(pack(obj)).x == b""
    obj = _set(builtins_of("TurnVotes"), ("space", "n"), 100_000)
    obj["votes"] = pack_f32([0.0] * 100_000)
    assert ANY_CODEC.decode(pack(obj)).space.n == 100_000


# --------------------------------------------------------------------------- builtins


grid = st.integers(-64, 64).map(lambda k: k / 64)  # exact through to_builtins' rounding


@st.composite
def grid_turn_votes(draw: st.DrawFn) -> TurnVotes:
    n = draw(st.integers(2, 32))
    return TurnVotes(
        header=draw(headers),
        space=msgspec.structs.replace(draw(spaces("curvature")), n=n),
        votes=pack_f32(draw(st.lists(grid, min_size=n, max_size=n))),
    )


@FAST
@given(msg=grid_turn_votes())
def test_builtins_round_trip_turn_votes(msg: TurnVotes) -> None:
    data = to_builtins(msg)
    assert isinstance(data["votes"], list)
    assert all(isinstance(x, float) for x in data["votes"])
    assert data["type"] == "TurnVotes"
    assert data["v"] == 1
    assert from_builtins(data) == msg
    assert from_builtins(json.loads(json.dumps(data))) == msg
    assert from_builtins(data, TurnVotes) == msg


@pytest.mark.parametrize("name", TYPE_NAMES)
def test_builtins_round_trip_samples(name: str) -> None:
    msg = SAMPLES[name]
    data = to_builtins(msg)
    text = json.dumps(data)  # JSON-friendly: no bytes left
    assert "b'" not in text
    assert from_builtins(json.loads(text)) == msg
    assert from_builtins(json.loads(text), MESSAGE_TYPES[name]) == msg


@FAST
@given(values=st.lists(unit32, min_size=5, max_size=5))
def test_builtins_float32_arrays_are_rounded_to_1e6(values: list[float]) -> None:
    # to_builtins is a display view: floats are rounded to 6 decimals, so an arbitrary
    # float32 array comes back within 5e-7, not bit-exact
    msg = TurnVotes(header=HEADER, space=CURV, votes=pack_f32(values))
    back = from_builtins(to_builtins(msg))
    for a, b in zip(back.array(), values, strict=True):
        assert abs(a - b) <= 5e-7 + 1e-7


def test_from_builtins_lists_become_float32_bytes() -> None:
    data = {
        "type": "TurnVotes",
        "header": {"source": "a", "seq": 1, "stamp_ns": 5, "pose": {"x": 0, "y": 0, "theta": 0}},
        "space": {"kind": "curvature", "lo": -0.125, "hi": 0.125, "n": 3},
        "votes": [-1, 0.5, 1],
    }
    msg = from_builtins(data)
    assert isinstance(msg, TurnVotes)
    assert msg.votes == struct.pack("<3f", -1.0, 0.5, 1.0)
    assert msg.v == 1
    assert msg.header.ttl_s == 1.0
    assert msg.header.pose.frame == "odom"
    region = from_builtins(
        {
            "type": "RegionVotes",
            "header": data["header"],
            "regions": [{"points": [0, 0, 1, 0, 0, 1], "value": 1}],
        }
    )
    assert region.regions[0].points == pack_f32([0, 0, 1, 0, 0, 1])


@pytest.mark.parametrize(
    ("change", "reason"),
    [
        ({"v": 2}, "version"),
        ({"votes": ["a", "b", "c"]}, "schema"),
        ({"votes": [0, 0]}, "length"),
        ({"votes": [0, float("nan"), 0]}, "nonfinite"),
        ({"votes": [0, 3, 0]}, "range"),
        ({"type": "Nope"}, "schema"),
        ({"space": "wide"}, "schema"),
    ],
)
def test_from_builtins_refuses_with_reasons(change: dict[str, Any], reason: str) -> None:
    data: dict[str, Any] = {
        "type": "TurnVotes",
        "header": {"source": "a", "seq": 1, "stamp_ns": 5, "pose": {"x": 0, "y": 0, "theta": 0}},
        "space": {"kind": "curvature", "lo": -0.125, "hi": 0.125, "n": 3},
        "votes": [-1, 0.5, 1],
    }
    data.update(change)
    with pytest.raises(WireError) as info:
        from_builtins(data)
    assert info.value.reason == reason


def test_to_builtins_nested_arrays_are_lists() -> None:
    data = to_builtins(SAMPLES["ArbiterReport"])
    assert data["behaviors"][0]["votes"] == [-1.0, -0.5, 0.0, 0.5, 1.0]
    assert data["weighted"] == [-1.0, -0.5, 0.0, 0.5, 1.0]
    assert data["space"] == {"kind": "curvature", "lo": -0.125, "hi": 0.125, "n": 5}
    data = to_builtins(SAMPLES["RegionVotes"])
    assert data["regions"][0]["points"] == [0.0, 0.0, 1.0, 0.0, 1.0, 1.0, 0.0, 1.0]


# --------------------------------------------------------------------------- topics


T = Topics("rover1")

BUILDERS: dict[str, Callable[[str], str]] = {
    "namespace": lambda n: Topics(n).prefix,
    "votes.arbiter": lambda n: T.votes(n, "avoid"),
    "votes.behavior": lambda n: T.votes("turn", n),
    "votes_all": lambda n: T.votes_all(n),
    "cmd": lambda n: T.cmd(n),
    "report": lambda n: T.report(n),
    "weights": lambda n: T.weights(n),
    "state": lambda n: T.state(n),
    "sensor": lambda n: T.sensor(n),
    "teleop": lambda n: T.teleop(n),
    "hw.device": lambda n: T.hw(n, "cmd"),
    "hw.what": lambda n: T.hw("vehicle", n),
    "alive.role": lambda n: T.alive(n, "x"),
    "alive.name": lambda n: T.alive("behavior", n),
    "node.role": lambda n: T.node(n, "x"),
    "node.name": lambda n: T.node("arbiter", n),
}

BAD_NAMES = [
    "",
    "a/b",
    "/",
    "*",
    "**",
    "a*",
    "a$b",
    "$*",
    "a?b",
    "a#b",
    "a b",
    " ",
    "a\tb",
    "é",
    "\n",
]


def test_topics_keys() -> None:
    assert Topics().prefix == "damn/default"
    assert T.prefix == "damn/rover1"
    assert T.votes("turn", "avoid") == "damn/rover1/votes/turn/avoid"
    assert T.votes_all("turn") == "damn/rover1/votes/turn/*"
    assert T.cmd("turn") == "damn/rover1/cmd/turn"
    assert T.cmd("drive") == "damn/rover1/cmd/drive"
    assert T.report("speed") == "damn/rover1/report/speed"
    assert T.weights("turn") == "damn/rover1/weights/turn"
    assert T.mode == "damn/rover1/mode"
    assert T.events == "damn/rover1/event"
    assert T.state("vehicle") == "damn/rover1/state/vehicle"
    assert T.sensor("lidar") == "damn/rover1/sensor/lidar"
    assert T.estop == "damn/rover1/estop"
    assert T.clock == "damn/rover1/clock"
    assert T.teleop() == "damn/rover1/teleop/operator"
    assert T.hw("vehicle", "cmd") == "damn/rover1/hw/vehicle/cmd"
    assert T.hw("vehicle", "state") == "damn/rover1/hw/vehicle/state"
    assert T.sim_status == "damn/rover1/sim/status"
    assert T.alive("behavior", "avoid") == "damn/rover1/alive/behavior/avoid"
    assert T.alive_all("behavior") == "damn/rover1/alive/behavior/*"
    assert T.alive_all() == "damn/rover1/alive/*/*"
    assert T.node("arbiter", "turn") == "damn/rover1/node/arbiter/turn"
    assert T.node_all() == "damn/rover1/node/*/*"
    assert T.all() == "damn/rover1/**"
    assert T.last_chunk(T.votes("turn", "avoid")) == "avoid"
    assert T.last_chunk(T.alive("behavior", "goal")) == "goal"


@pytest.mark.parametrize("builder", sorted(BUILDERS))
@pytest.mark.parametrize("bad", BAD_NAMES, ids=repr)
def test_topics_reject_bad_names(builder: str, bad: str) -> None:
    with pytest.raises(ValueError, match=r"^invalid \w+ " + re.escape(f"{bad!r}: use letters")):
        BUILDERS[builder](bad)


@pytest.mark.parametrize("good", ["a", "turn", "A-1_b.c", "x+y", "u@host", "k:v=w", "0"])
def test_topics_accept_good_names(good: str) -> None:
    assert check_name(good) == good
    for builder in BUILDERS.values():
        assert good in builder(good)


def test_check_name_names_what_is_wrong() -> None:
    with pytest.raises(ValueError, match="arbiter"):
        T.votes("a/b", "avoid")
    with pytest.raises(ValueError, match="namespace"):
        Topics("bad ns")


def test_check_name_rejects_trailing_newline() -> None:
    with pytest.raises(ValueError, match=r"invalid name 'turn\\n'"):
        check_name("turn\n")


def test_check_name_rejects_leading_at() -> None:
    with pytest.raises(ValueError, match="invalid name '@x'"):
        check_name("@x")


def test_keyexpr_wildcards_do_not_match_verbatim_chunks() -> None:
    assert not keyexpr_matches("a/*", "a/@b")
    assert not keyexpr_matches("a/**", "a/@b")


@pytest.mark.parametrize(
    ("pattern", "key", "expected"),
    [
        ("damn/x/votes/turn/*", "damn/x/votes/turn/avoid", True),
        ("damn/x/votes/turn/*", "damn/x/votes/turn", False),
        ("damn/x/votes/turn/*", "damn/x/votes/turn/a/b", False),
        ("damn/x/votes/turn/*", "damn/x/votes/speed/avoid", False),
        ("damn/x/*/turn", "damn/x/cmd/turn", True),
        ("damn/x/*/*", "damn/x/node/arbiter", True),
        ("damn/x/*/*", "damn/x/node", False),
        ("damn/x/**", "damn/x", True),
        ("damn/x/**", "damn/x/a", True),
        ("damn/x/**", "damn/x/a/b/c", True),
        ("damn/x/**", "damn/y/a", False),
        ("damn/x/**", "damn", False),
        ("**", "damn", True),
        ("**", "damn/x/a/b", True),
        ("a/**/c", "a/c", True),
        ("a/**/c", "a/b/c", True),
        ("a/**/c", "a/b/d/c", True),
        ("a/**/c", "a/b/d", False),
        ("a/**/c", "a/c/d", False),
        ("**/c", "a/b/c", True),
        ("**/c", "c", True),
        ("a/b", "a/b", True),
        ("a/b", "a/bc", False),
        ("a/b", "a/b/c", False),
        ("a/b/c", "a/b", False),
        ("a/*/c/**", "a/b/c", True),
        ("a/b$*", "a/bcd", True),
        ("a/b$*", "a/b", True),
        ("a/b$*", "a/cb", False),
    ],
)
def test_keyexpr_matches_cases(pattern: str, key: str, expected: bool) -> None:
    assert keyexpr_matches(pattern, key) is expected


def test_topics_wildcards_match_their_concrete_keys() -> None:
    assert keyexpr_matches(T.votes_all("turn"), T.votes("turn", "avoid"))
    assert not keyexpr_matches(T.votes_all("turn"), T.votes("speed", "avoid"))
    assert keyexpr_matches(f"{T.prefix}/weights/*", T.weights("turn"))
    assert keyexpr_matches(T.alive_all("behavior"), T.alive("behavior", "avoid"))
    assert not keyexpr_matches(T.alive_all("behavior"), T.alive("arbiter", "turn"))
    assert keyexpr_matches(T.alive_all(), T.alive("arbiter", "turn"))
    assert keyexpr_matches(T.node_all(), T.node("arbiter", "turn"))
    for key in (T.votes("turn", "a"), T.cmd("turn"), T.mode, T.estop, T.clock, T.state("v")):
        assert keyexpr_matches(T.all(), key)
        assert not keyexpr_matches(Topics("other").all(), key)


chunks = st.text(alphabet=string.ascii_letters + string.digits + "_.-+:=", min_size=1, max_size=6)
keys = st.lists(chunks, min_size=1, max_size=6)


@FUZZ
@given(parts=keys, data=st.data())
def test_concrete_key_matches_itself_and_its_prefixes(
    parts: list[str], data: st.DataObject
) -> None:
    key = "/".join(parts)
    assert keyexpr_matches(key, key)
    assert keyexpr_matches("**", key)
    j = data.draw(st.integers(0, len(parts)))
    prefix = "/".join([*parts[:j], "**"])
    assert keyexpr_matches(prefix, key)
    i = data.draw(st.integers(0, len(parts) - 1))
    star = "/".join([*parts[:i], "*", *parts[i + 1 :]])
    assert keyexpr_matches(star, key)
    assert not keyexpr_matches(key + "/x", key)
    assert not keyexpr_matches(key, key + "/x")
    assert not keyexpr_matches(key + "/*", key)
    assert keyexpr_matches(key + "/**", key)


@FUZZ
@given(
    words=st.lists(st.integers(0, 2**32 - 1), min_size=1, max_size=40),
    edges=st.lists(
        st.sampled_from(
            [
                0x00000000,
                0x80000000,
                0x3F800000,
                0xBF800000,
                0x3F800001,
                0xBF800001,
                0x7F800000,
                0xFF800000,
                0x7FC00000,
                0xFFC00000,
                0x3F7FFFFF,
                0x00000001,
            ]
        ),
        max_size=5,
    ),
)
def test_unit_vote_fast_path_agrees_with_numpy(words: list[int], edges: list[int]) -> None:
    """The bit-pattern check of votes in [-1, +1] accepts exactly what max(|v|) <= 1 does."""
    import numpy as np

    from damn.messages import WireError
    from damn.messages import check_unit_votes as _unit_votes

    data = struct.pack(f"<{len(words) + len(edges)}I", *words, *edges)
    values = np.frombuffer(data, "<f4")
    with np.errstate(invalid="ignore"):
        expected = bool(np.abs(values).max() <= 1.0)
    try:
        _unit_votes("votes", data, values.size)
        accepted = True
    except WireError:
        accepted = False
    assert accepted == expected


@FUZZ
@given(
    words=st.lists(st.integers(0, 2**64 - 1), min_size=0, max_size=40),
    edges=st.lists(
        st.sampled_from(
            [
                0,
                1 << 63,
                0x3FF0000000000000,
                0xBFF0000000000000,
                0x3FF0000000000001,
                0xBFF0000000000001,
                0x7FF0000000000000,
                0xFFF0000000000000,
                0x7FF8000000000000,
                0x3FEFFFFFFFFFFFFF,
                1,
            ]
        ),
        max_size=5,
    ),
)
def test_in_unit_range_agrees_with_numpy(words: list[int], edges: list[int]) -> None:
    """The float64 bit-pattern check (a behavior's votes before packing) agrees with numpy."""
    import numpy as np

    from damn.messages import in_unit_range

    values = np.frombuffer(struct.pack(f"<{len(words) + len(edges)}Q", *words, *edges), "<f8")
    values = values.astype(np.float64)
    with np.errstate(invalid="ignore"):
        expected = bool(values.size == 0 or np.abs(values).max() <= 1.0)
    assert in_unit_range(values) == expected


@pytest.mark.parametrize("n", [1, 511, 512, 513, 2000])
@pytest.mark.parametrize("bad", [None, 1.5, -1.0000001, float("nan"), float("inf"), -float("inf")])
def test_unit_vote_check_on_both_paths(n: int, bad: float | None) -> None:
    """Below and above the size where the check switches from bit patterns to numpy."""
    import numpy as np

    from damn.messages import WireError, in_unit_range
    from damn.messages import check_unit_votes as _unit_votes

    a = np.linspace(-1.0, 1.0, n)
    if bad is not None:
        a[n // 2] = bad
    assert in_unit_range(a) == (bad is None)
    data = a.astype("<f4").tobytes()
    if bad is None:
        _unit_votes("votes", data, n)
    else:
        with pytest.raises(WireError):
            _unit_votes("votes", data, n)
