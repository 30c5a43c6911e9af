"""Wire types: every message that crosses the bus, as msgspec Structs.

Layer 2 (imports only the standard library, msgspec and numpy at the edges).

Rules (the written schema-evolution policy is in ``docs/protocol.md``):

- Every message is a MessagePack map with a ``type`` tag (the class name) and a
  schema version ``v``. A decoder refuses a ``v`` it does not know.
- New fields are only ever *added*, always with a default, so old senders stay
  valid; a field's type and meaning never change; unknown fields are ignored.
- Arrays travel as little-endian float32 ``bytes`` (never as lists of floats);
  use :func:`pack_f32` / :func:`unpack_f32` at the edge.
- Units are SI: meters, radians, seconds, m/s, 1/m for curvature. Timestamps are
  integers in nanoseconds since the Unix epoch (the sender's clock, or the
  simulated clock when the deployment runs on simulated time).

Decoding is two steps, both inside :class:`Codec`: msgspec checks the schema,
then :meth:`Message.check` checks what a schema cannot (finite numbers, array
lengths, votes inside [-1, +1]). Any failure raises :class:`WireError` with a
short machine-readable ``reason``, so callers can count and drop bad input.
"""

from __future__ import annotations

import functools
import math
import sys
from typing import Any, ClassVar, Generic, Literal, TypeVar, Union

import msgspec
import numpy as np
from numpy.typing import NDArray

import damn.geometry as geometry

SCHEMA_VERSION = 1
"""Major version of the wire schema. Bumped only by an incompatible change."""

#: Reasons a payload is refused, as counted in node statistics.
WireReason = Literal["not_msgpack", "schema", "version", "length", "nonfinite", "range"]
WIRE_REASONS: tuple[WireReason, ...] = (
    "not_msgpack",
    "schema",
    "version",
    "length",
    "nonfinite",
    "range",
)


class WireError(ValueError):
    """A payload that must be dropped; ``reason`` is one of :data:`WIRE_REASONS`."""

    def __init__(self, reason: WireReason, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason: WireReason = reason
        self.detail = detail


_F32 = np.dtype("<f4")


def pack_f32(values: Any) -> bytes:
    """Pack a 1-D sequence of numbers as little-endian float32 bytes."""
    return np.ascontiguousarray(values, dtype=_F32).tobytes()


def unpack_f32(data: bytes) -> NDArray[np.float64]:
    """Unpack little-endian float32 bytes into a float64 array (a copy)."""
    if len(data) % 4:
        raise WireError("length", f"float32 array of {len(data)} bytes is not a multiple of 4")
    return np.frombuffer(data, dtype=_F32).astype(np.float64)


def _finite(name: str, *values: float) -> None:
    for x in values:
        if not math.isfinite(x):
            raise WireError("nonfinite", f"{name} is {x}")


def _array(name: str, data: bytes, n: int | None = None) -> NDArray[np.float64]:
    a = unpack_f32(data)
    if n is not None and a.size != n:
        raise WireError("length", f"{name} has {a.size} values, expected {n}")
    if not np.all(np.isfinite(a)):
        raise WireError("nonfinite", f"{name} holds NaN or infinity")
    return a


_SWAR_MAX = 512
"""Up to this many values, the range check reads bit patterns in one Python integer
(:func:`_unit_masks`); above, numpy's vectorized max is cheaper (its cost per value is
lower, its fixed cost higher: ~1 µs at 51 values against ~3, ~8 µs at 1001 against ~3)."""


@functools.lru_cache(maxsize=64)
def _unit_masks(n: int, width: int = 4) -> tuple[int, int, int]:
    """``n`` little-endian lanes of ``width`` bytes (4: float32, 8: float64) holding
    the magnitude mask (``0x7fff...``), the sign bit (``0x8000...``) and the sign bit
    plus the bits of 1.0 (``0xbf80_0000``, ``0xbff0_0000_0000_0000``)."""
    one = b"\x00\x00\x80\x3f" if width == 4 else b"\x00" * 6 + b"\xf0\x3f"
    magnitude = b"\xff" * (width - 1) + b"\x7f"
    sign = b"\x00" * (width - 1) + b"\x80"
    limit = one[:-1] + bytes([one[-1] | 0x80])
    a, h, lh = (int.from_bytes(lane * n, "little") for lane in (magnitude, sign, limit))
    return a, h, lh


def _lanes_in_unit_range(
    data: bytes, n: int, width: int, byteorder: Literal["little", "big"]
) -> bool:
    """True when all ``n`` IEEE floats of ``width`` bytes in ``data`` are in [-1, +1]
    (NaN and infinities excluded): ``bits & magnitude <= bits(1.0)`` for every lane,
    which holds exactly when ``(sign | bits(1.0)) - (bits & magnitude)`` keeps its top
    bit; no lane borrows from the next, so one integer subtraction checks them all."""
    magnitude, sign, limit = _unit_masks(n, width)
    return (limit - (int.from_bytes(data, byteorder) & magnitude)) & sign == sign


def in_unit_range(a: NDArray[np.float64]) -> bool:
    """True when every value of the float64 array ``a`` is finite and in [-1, +1]
    (cheap for small arrays: no numpy call below :data:`_SWAR_MAX` values)."""
    n = a.size
    if n <= _SWAR_MAX and a.dtype == np.float64:
        return n == 0 or _lanes_in_unit_range(a.tobytes(), n, 8, sys.byteorder)
    with np.errstate(invalid="ignore"):
        return bool(np.abs(a).max() <= 1.0) if n else True


def _unit_votes(name: str, data: bytes, n: int) -> None:
    """Check ``n`` float32 votes in [-1, +1].

    The fast path: up to :data:`_SWAR_MAX` votes, the bit patterns, all lanes at once
    in one Python integer (:func:`_lanes_in_unit_range`): ~1.4 µs for 201 votes and,
    unlike three numpy calls (~3 µs hot), cheap when the caches are cold, as they are
    on a bus hop (~4 µs against ~17 µs measured in a round trip); above, one
    max(|v|) (a NaN propagates through the max and fails the comparison, as does an
    infinity). The detailed checks run only when it fails, so the refusal reason
    stays precise."""
    if len(data) == 4 * n and n:
        if n <= _SWAR_MAX:
            if _lanes_in_unit_range(data, n, 4, "little"):
                return
        elif float(np.abs(np.frombuffer(data, _F32)).max()) <= 1.0:
            return
    _in_unit_range(name, _array(name, data, n))


def _in_unit_range(name: str, a: NDArray[np.float64]) -> None:
    if a.size and (a.min() < -1.0 or a.max() > 1.0):
        raise WireError("range", f"{name} outside [-1, +1] (min {a.min():g}, max {a.max():g})")


class Message(msgspec.Struct, frozen=True, kw_only=True, tag_field="type", tag=True):
    """Base of every wire type: adds the ``type`` tag and the schema version ``v``."""

    v: int = SCHEMA_VERSION

    def check(self) -> None:
        """Raise :class:`WireError` if the decoded values are unusable."""


# --------------------------------------------------------------------------- parts


class Pose2D(msgspec.Struct, frozen=True, kw_only=True):
    """A planar pose: position (m) and heading (rad, CCW from +x) in ``frame``."""

    x: float
    y: float
    theta: float
    frame: str = "odom"

    def check(self) -> None:
        _finite("pose", self.x, self.y, self.theta)


class VoteHeader(msgspec.Struct, frozen=True, kw_only=True):
    """Carried by every vote: who, which, when, for which pose, and for how long.

    ``stamp_ns`` is when the vote was computed; ``pose`` is the vehicle pose it
    was computed for; the vote is obsolete ``ttl_s`` seconds after ``stamp_ns``.
    """

    source: str
    seq: int
    stamp_ns: int
    pose: Pose2D
    ttl_s: float = 1.0
    instance: str = ""  # which process sent it ("host:pid"); tells two same-name senders apart

    def check(self) -> None:
        if not self.source:
            raise WireError("schema", "header.source is empty")
        if not math.isfinite(self.ttl_s):
            raise WireError("nonfinite", f"header.ttl_s is {self.ttl_s}")
        if self.ttl_s <= 0:
            raise WireError("range", f"header.ttl_s must be > 0, got {self.ttl_s}")
        p = self.pose
        if not (math.isfinite(p.x) and math.isfinite(p.y) and math.isfinite(p.theta)):
            raise WireError("nonfinite", f"pose is ({p.x}, {p.y}, {p.theta})")


class SpaceSpec(msgspec.Struct, frozen=True, kw_only=True):
    """A discretized command space: ``n`` options evenly spaced from ``lo`` to ``hi``.

    ``kind`` is ``"curvature"`` (1/m, positive turns left), ``"speed"`` (m/s), or
    ``"pan"`` / ``"tilt"`` (rad, as in :class:`PanTiltCommand`).
    """

    kind: Literal["curvature", "speed", "pan", "tilt"]
    lo: float
    hi: float
    n: int

    def check(self) -> None:
        _finite("space", self.lo, self.hi)
        if not self.lo < self.hi:
            raise WireError("range", f"space.lo {self.lo} must be < space.hi {self.hi}")
        if not 2 <= self.n <= 100_000:
            raise WireError("range", f"space.n must be in [2, 100000], got {self.n}")


def space_spec(space: Any) -> SpaceSpec:
    """The wire description of a 1-D command space (a :class:`damn.spaces.CommandSpace`)."""
    return SpaceSpec(kind=space.kind, lo=space.lo, hi=space.hi, n=space.n)


# --------------------------------------------------------------------------- votes


class TurnVotes(Message, frozen=True, kw_only=True):
    """Votes in [-1, +1] for each curvature option of ``space`` (float32 bytes)."""

    header: VoteHeader
    space: SpaceSpec
    votes: bytes

    def check(self) -> None:
        self.header.check()
        self.space.check()
        _unit_votes("votes", self.votes, self.space.n)

    def array(self) -> NDArray[np.float64]:
        """The votes as a float64 array of length ``space.n``."""
        return unpack_f32(self.votes)


class SpeedVotes(Message, frozen=True, kw_only=True):
    """A speed behavior's vote: the highest speed it accepts, and/or votes over bins.

    ``max_speed`` (m/s) feeds the min-of-max rule; ``votes`` over ``space``
    feed the vote-over-bins mode. At least one of the two must be present. A
    negative ``max_speed`` asks to reverse at least that fast; an arbiter clips
    the minimum to its own ``[min_speed, max_speed]``, so one without reverse
    (``min_speed`` 0, the default) stops instead.
    """

    header: VoteHeader
    max_speed: float | None = None
    space: SpaceSpec | None = None
    votes: bytes = b""

    def check(self) -> None:
        self.header.check()
        if self.max_speed is None and self.space is None:
            raise WireError("schema", "SpeedVotes needs max_speed or space+votes")
        if self.max_speed is not None:
            _finite("max_speed", self.max_speed)
        if self.space is not None:
            self.space.check()
            _unit_votes("votes", self.votes, self.space.n)
        elif self.votes:
            raise WireError("schema", "votes given without a space")


MAX_GRID_OPTIONS = 1_000_000
"""The most options (``x.n * y.n``) a GridVotes may have."""


class GridVotes(Message, frozen=True, kw_only=True):
    """Votes in [-1, +1] for every option of a 2-D command space ``x`` by ``y``.

    ``votes`` holds ``x.n * y.n`` float32 values, row-major: the vote for the
    option (``x`` value ``ix``, ``y`` value ``iy``) is at index ``ix * y.n + iy``
    (e.g. curvature by speed, for an arbiter that chooses both jointly).
    """

    header: VoteHeader
    x: SpaceSpec
    y: SpaceSpec
    votes: bytes

    def check(self) -> None:
        self.header.check()
        self.x.check()
        self.y.check()
        n = self.x.n * self.y.n
        if n > MAX_GRID_OPTIONS:
            raise WireError("range", f"x.n * y.n must be <= {MAX_GRID_OPTIONS}, got {n}")
        _unit_votes("votes", self.votes, n)

    def array(self) -> NDArray[np.float64]:
        """The votes as a float64 array of shape ``(x.n, y.n)``."""
        return unpack_f32(self.votes).reshape(self.x.n, self.y.n)


class Region(msgspec.Struct, frozen=True, kw_only=True):
    """A world-frame ground polygon (float32 x,y pairs, m) with a vote in [-1, +1]."""

    points: bytes
    value: float


MAX_REGIONS = 1024
"""Most regions in one RegionVotes (more: refused, ``length``)."""
MAX_REGION_POINTS = 4096
"""Most vertices in one RegionVotes, all regions together (more: refused, ``length``)."""


class RegionVotes(Message, frozen=True, kw_only=True):
    """Field-of-regard votes: where on the ground a camera should (not) look.

    A behavior's new RegionVotes replaces all its previous regions; at most
    :data:`MAX_REGIONS` regions and :data:`MAX_REGION_POINTS` vertices in all.
    """

    header: VoteHeader
    regions: list[Region]

    def check(self) -> None:
        self.header.check()
        if len(self.regions) > MAX_REGIONS:
            raise WireError("length", f"{len(self.regions)} regions, at most {MAX_REGIONS}")
        total = sum(len(r.points) for r in self.regions) // 8
        if total > MAX_REGION_POINTS:
            raise WireError("length", f"{total} vertices in all, at most {MAX_REGION_POINTS}")
        for i, r in enumerate(self.regions):
            pts = _array(f"regions[{i}].points", r.points)
            if pts.size < 6 or pts.size % 2:
                raise WireError("length", f"regions[{i}] needs >= 3 (x, y) points")
            _finite(f"regions[{i}].value", r.value)
            if not -1.0 <= r.value <= 1.0:
                raise WireError("range", f"regions[{i}].value {r.value} outside [-1, +1]")


MAX_UTILITY_ELEMENTS = 20_000
"""Most elements in one UtilityVotes (more: refused, ``length``)."""


class UtilityVotes(Message, frozen=True, kw_only=True):
    """Path-arbiter votes: utility of world locations, with position uncertainty.

    Element ``i`` is at (``x[i]``, ``y[i]``) (world frame, m), of extent
    ``radius`` (m), utility ``utility[i]`` in [-1, +1], and a Gaussian position
    uncertainty of standard deviation ``sigma[i]`` (m): its utility field is a
    Gaussian of variance ``radius**2 + sigma[i]**2``. All four arrays are
    float32 bytes of equal length, at most :data:`MAX_UTILITY_ELEMENTS`.
    ``kind`` says how an element counts along a trajectory: ``"event"`` once,
    at the trajectory's closest approach (an obstacle hit, the goal reached),
    ``"path"`` per metre driven near it (a road). A new vote replaces all of
    the behavior's previous elements.
    """

    header: VoteHeader
    x: bytes
    y: bytes
    utility: bytes
    sigma: bytes
    radius: float = 0.5
    kind: Literal["event", "path"] = "event"

    def check(self) -> None:
        self.header.check()
        n = len(self.x) // 4
        if n > MAX_UTILITY_ELEMENTS:
            raise WireError("length", f"{n} elements, at most {MAX_UTILITY_ELEMENTS}")
        _array("x", self.x, n)
        _array("y", self.y, n)
        _in_unit_range("utility", _array("utility", self.utility, n))
        s = _array("sigma", self.sigma, n)
        if s.size and s.min() < 0:
            raise WireError("range", "sigma must be >= 0")
        _finite("radius", self.radius)
        if self.radius <= 0:
            raise WireError("range", f"radius must be > 0, got {self.radius}")


# --------------------------------------------------------------------------- commands


class TurnCommand(Message, frozen=True, kw_only=True):
    """The turn arbiter's decision: curvature (1/m, positive turns left)."""

    source: str
    seq: int
    stamp_ns: int
    curvature: float
    instance: str = ""  # the sending process ("host:pid"): a bridge follows the newest

    def check(self) -> None:
        _finite("curvature", self.curvature)


class SpeedCommand(Message, frozen=True, kw_only=True):
    """The speed arbiter's decision: forward speed (m/s)."""

    source: str
    seq: int
    stamp_ns: int
    speed: float
    instance: str = ""  # the sending process ("host:pid"): a bridge follows the newest

    def check(self) -> None:
        _finite("speed", self.speed)


class DriveCommand(Message, frozen=True, kw_only=True):
    """A complete steering command for a vehicle bridge: curvature and speed."""

    source: str
    seq: int
    stamp_ns: int
    curvature: float
    speed: float
    instance: str = ""  # the sending process ("host:pid"): a bridge follows the newest

    def check(self) -> None:
        _finite("drive", self.curvature, self.speed)


class PanTiltCommand(Message, frozen=True, kw_only=True):
    """Where the camera head should point: pan (positive left) and tilt (positive
    down), rad, vehicle frame."""

    source: str
    seq: int
    stamp_ns: int
    pan: float
    tilt: float
    instance: str = ""  # the sending process ("host:pid"); a bridge follows the newest

    def check(self) -> None:
        _finite("pan/tilt", self.pan, self.tilt)


# --------------------------------------------------------------------------- modes


class WeightTable(Message, frozen=True, kw_only=True):
    """Per-behavior weights for one arbiter, from the mode manager.

    ``version`` increases with every new table; an arbiter keeps the table with
    the highest version. Behaviors not in ``weights`` get ``default_weight``.
    """

    arbiter: str
    mode: str
    version: int
    weights: dict[str, float]
    default_weight: float = 0.0

    def check(self) -> None:
        for name, w in self.weights.items():
            _finite(f"weights[{name}]", w)
            if w < 0:
                raise WireError("range", f"weights[{name}] must be >= 0, got {w}")
        _finite("default_weight", self.default_weight)
        if self.default_weight < 0:
            raise WireError("range", "default_weight must be >= 0")


class ModeState(Message, frozen=True, kw_only=True):
    """The mode manager's current mode."""

    mode: str
    version: int
    stamp_ns: int


class ModeEvent(Message, frozen=True, kw_only=True):
    """An event that may trigger a mode transition (e.g. ``goal_reached``)."""

    event: str
    source: str
    stamp_ns: int


# --------------------------------------------------------------------------- state


class VehicleState(Message, frozen=True, kw_only=True):
    """The vehicle as its bridge (or the simulator) measures it."""

    stamp_ns: int
    pose: Pose2D
    speed: float
    curvature: float

    def check(self) -> None:
        self.pose.check()
        _finite("vehicle", self.speed, self.curvature)


class HeadState(Message, frozen=True, kw_only=True):
    """A pan-tilt head's measured angles (rad, as in PanTiltCommand) and rates
    (rad/s); ``fault`` is empty while the head answers as expected, else why not."""

    stamp_ns: int
    pan: float
    tilt: float
    pan_rate: float = 0.0
    tilt_rate: float = 0.0
    fault: str = ""

    def check(self) -> None:
        _finite("head", self.pan, self.tilt, self.pan_rate, self.tilt_rate)


class RangeScan(Message, frozen=True, kw_only=True):
    """A planar range scan: beam ``i`` at ``angle_min + i * angle_increment`` (rad,
    vehicle frame), range in m (float32 bytes); ``max_range`` means no return."""

    stamp_ns: int
    pose: Pose2D
    angle_min: float
    angle_increment: float
    max_range: float
    ranges: bytes

    def check(self) -> None:
        self.pose.check()
        _finite("scan", self.angle_min, self.angle_increment, self.max_range)
        _array("ranges", self.ranges)

    def points(self, at: Pose2D | None = None) -> NDArray[np.float64]:
        """Obstacle points (N, 2, m) of the beams with a return, in the vehicle frame:
        the scan's own, or -- when ``at`` (a vehicle pose) is given in the scan pose's
        frame -- the frame of a vehicle at ``at``."""
        origin = None
        if at is not None and at.frame == self.pose.frame:
            p = self.pose
            origin = geometry.relative_pose((p.x, p.y, p.theta), (at.x, at.y, at.theta))
        return geometry.scan_points(
            unpack_f32(self.ranges),
            self.angle_min,
            self.angle_increment,
            self.max_range,
            origin=origin,
        )


class SimStatus(Message, frozen=True, kw_only=True):
    """The simulator's view of the mission (ground truth, for progress and scoring)."""

    stamp_ns: int
    scenario: str
    pose: Pose2D
    speed: float
    distance_to_goal: float
    goal_reached: bool
    collisions: int
    in_collision: bool
    min_clearance: float
    clearance: float
    distance_travelled: float
    timed_out: bool = False
    real_time_factor: float = 0.0  # simulated s per wall s so far (0: not paced on a wall clock)
    held_s: float = 0.0  # wall s the simulator waited for the other processes to catch up
    head_pan: float | None = None  # the simulated camera head (rad; None: no head)
    head_tilt: float | None = None
    route_seen: dict[str, float] = {}  # camera -> fraction of the route seen ahead in time
    obstacles_seen_at_m: dict[str, float] = {}  # camera -> mean distance obstacles were first seen
    area_seen_m2: dict[str, float] = {}  # camera -> ground area it has seen so far


class TeleopCommand(Message, frozen=True, kw_only=True):
    """An operator's request: desired curvature (1/m) and speed (m/s).

    A teleoperation behavior turns it into votes, so obstacle avoidance still
    has its say while an operator drives.
    """

    source: str
    stamp_ns: int
    curvature: float
    speed: float

    def check(self) -> None:
        _finite("teleop", self.curvature, self.speed)


class Handover(Message, frozen=True, kw_only=True):
    """A hot swap of a process that drives hardware (a bridge): from now on the process
    ``instance`` of ``role``/``name`` drives; the other one under that name stops sending
    (without a final stop command), the named one starts from the measured state."""

    role: str
    name: str
    instance: str
    stamp_ns: int


class ClockTick(Message, frozen=True, kw_only=True):
    """The simulated clock (ns); nodes on simulated time follow it."""

    stamp_ns: int
    speedup: float = 1.0


class EStop(Message, frozen=True, kw_only=True):
    """Emergency stop. ``engaged=True`` latches in every bridge until a release."""

    engaged: bool
    source: str
    stamp_ns: int
    reason: str = ""


# --------------------------------------------------------------------------- introspection


BehaviorStatus = Literal["valid", "stale", "pose", "future", "unknown", "zero_weight", "space"]


class BehaviorEntry(msgspec.Struct, frozen=True, kw_only=True):
    """One behavior's line in an arbiter report."""

    name: str
    status: str
    weight: float
    age_s: float
    votes: bytes = b""
    max_speed: float | None = None
    instance: str = ""  # the header.instance of the counted vote
    contribution: float | None = None  # its weighted share of the chosen option's fused score


class ArbiterReport(Message, frozen=True, kw_only=True):
    """Published every arbiter cycle: what came in, what was counted, what won.

    ``status`` is ``"ok"`` when a command was sent and ``"no_valid_votes"``
    when none was. Curves are float32 bytes over ``space`` (over ``axes``,
    row-major, for an n-D space); ``chosen_bin`` is -1 and ``command`` is None
    when no command was sent, and for an n-D space, where ``chosen_index`` and
    ``decision`` carry the choice. ``latency_s`` maps
    each counted behavior to the time from its vote's stamp to the command.
    """

    arbiter: str
    seq: int
    stamp_ns: int
    strategy: str
    status: str
    mode: str = ""
    weights_version: int = -1
    space: SpaceSpec | None = None
    behaviors: list[BehaviorEntry] = []
    weighted: bytes = b""
    smoothed: bytes = b""
    chosen_bin: int = -1
    command: float | None = None
    latency_s: dict[str, float] = {}
    # Any space (added in v1 with defaults; the 1-D fields above stay for 1-D cores):
    axes: list[SpaceSpec] = []  # the axes of an n-D command space (empty: ``space``)
    chosen_index: list[int] = []  # index of the winning option along each axis
    decision: dict[str, float] = {}  # the command sent, by value name (e.g. curvature, speed)
    candidates: list[BehaviorEntry] = []  # processes waiting to take a name over (hot swap)
    pose: Pose2D | None = None  # the vehicle pose this cycle decided for (None: none yet)


class NodeStatus(Message, frozen=True, kw_only=True):
    """A process describing itself (answered on its status queryable)."""

    name: str
    role: str
    host: str
    pid: int
    started_ns: int
    stats: dict[str, int] = {}
    info: dict[str, str] = {}


AnyMessage = Union[  # noqa: UP007 - msgspec needs a runtime Union of the tagged types
    TurnVotes,
    SpeedVotes,
    GridVotes,
    RegionVotes,
    UtilityVotes,
    TurnCommand,
    SpeedCommand,
    DriveCommand,
    PanTiltCommand,
    WeightTable,
    ModeState,
    ModeEvent,
    VehicleState,
    HeadState,
    RangeScan,
    SimStatus,
    TeleopCommand,
    Handover,
    ClockTick,
    EStop,
    ArbiterReport,
    NodeStatus,
]

MESSAGE_TYPES: dict[str, type[Message]] = {
    t.__name__: t
    for t in AnyMessage.__args__  # type: ignore[attr-defined]
}

M = TypeVar("M", bound=Message)


class Codec(Generic[M]):
    """Encoder and decoder for one message type (or :data:`AnyMessage`), made once.

    ``decode`` raises :class:`WireError`; it never returns an unchecked message.
    """

    _encoder: ClassVar[msgspec.msgpack.Encoder] = msgspec.msgpack.Encoder()

    def __init__(self, type_: Any) -> None:
        self.type = type_
        self._decoder: msgspec.msgpack.Decoder[M] = msgspec.msgpack.Decoder(type_)

    def encode(self, msg: M) -> bytes:
        """Serialize ``msg`` to MessagePack bytes."""
        return self._encoder.encode(msg)

    def decode(self, data: bytes | bytearray | memoryview) -> M:
        """Parse and check ``data``; raise :class:`WireError` with a reason."""
        try:
            msg = self._decoder.decode(data)
        except msgspec.ValidationError as e:
            text = str(e)
            version = _peek_version(data)
            if "`$.v`" in text or (version is not None and version != SCHEMA_VERSION):
                raise WireError("version", f"schema version {version}: {text}") from None
            raise WireError("schema", text) from None
        except msgspec.DecodeError as e:
            raise WireError("not_msgpack", str(e)) from None
        except RecursionError:
            raise WireError("schema", "nesting too deep") from None
        if msg.v != SCHEMA_VERSION:
            raise WireError("version", f"schema version {msg.v}, this side speaks {SCHEMA_VERSION}")
        msg.check()
        return msg


class _TypeOnly(msgspec.Struct):
    type: Any = None


_TYPE_DECODER = msgspec.msgpack.Decoder(_TypeOnly)


def peek_type(data: bytes | bytearray | memoryview) -> str | None:
    """The ``type`` tag of a payload, if it is a map with a string one (else None)."""
    try:
        t = _TYPE_DECODER.decode(data).type
    except (msgspec.DecodeError, msgspec.ValidationError, RecursionError):
        return None
    return t if isinstance(t, str) else None


class _VersionOnly(msgspec.Struct):
    v: Any = None


_VERSION_DECODER = msgspec.msgpack.Decoder(_VersionOnly)


def _peek_version(data: bytes | bytearray | memoryview) -> Any:
    """The ``v`` of a payload that failed the schema, if it is a map with one."""
    try:
        return _VERSION_DECODER.decode(data).v
    except (msgspec.DecodeError, msgspec.ValidationError, RecursionError):
        return None


def encode(msg: Message) -> bytes:
    """Serialize any message (convenience; hot paths keep a :class:`Codec`)."""
    return Codec._encoder.encode(msg)


ANY_CODEC: Codec[Any] = Codec(AnyMessage)
"""Decodes any damn message by its ``type`` tag (``damn echo`` uses it)."""


def _bytes_fields() -> frozenset[str]:
    names: set[str] = set()
    types: list[type[msgspec.Struct]] = [*MESSAGE_TYPES.values(), Region, BehaviorEntry]
    for t in types:
        names.update(f.name for f in msgspec.structs.fields(t) if f.type is bytes)
    return frozenset(names)


_BYTES_FIELDS = _bytes_fields()


def to_builtins(msg: Message) -> Any:
    """A JSON-friendly view of ``msg``: float32 arrays become lists of floats."""
    return _walk(msgspec.to_builtins(msg, builtin_types=(bytes,)), to_json=True)


def _walk(obj: Any, *, to_json: bool, key: str = "") -> Any:
    if isinstance(obj, dict):
        return {k: _walk(v, to_json=to_json, key=k) for k, v in obj.items()}
    if to_json and isinstance(obj, bytes):
        if len(obj) % 4 == 0:
            return [round(float(x), 6) for x in np.frombuffer(obj, dtype=_F32)]
        return obj.hex()
    if isinstance(obj, list):
        if not to_json and key in _BYTES_FIELDS:
            return pack_f32(obj)
        return [_walk(v, to_json=to_json) for v in obj]
    return obj


def from_builtins(obj: Any, type_: Any = AnyMessage) -> Any:
    """Build a checked message from JSON-like data (lists become float32 bytes).

    Used by ``damn pub``; raises :class:`WireError` like :meth:`Codec.decode`.
    """

    try:
        msg = msgspec.convert(_walk(obj, to_json=False), type_, strict=False)
    except (msgspec.ValidationError, ValueError, TypeError) as e:
        raise WireError("schema", str(e)) from None
    if msg.v != SCHEMA_VERSION:
        raise WireError("version", f"schema version {msg.v}")
    msg.check()
    return msg
