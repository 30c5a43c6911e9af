"""The wire's machinery: the message base, its registry, codecs and checks (layer 2).

Every damn message is a :class:`Message` subclass (a frozen msgspec Struct with a
``type`` tag and a schema version ``v``); the concrete types are in
:mod:`damn.messages`, and a package may add its own the same way. Defining a
subclass registers its tag (the class name) in :data:`MESSAGE_TYPES`, so
:data:`ANY_CODEC` (``damn echo``, recordings, the live view) decodes it
without a closed list to edit; a tag two different classes claim is refused
when the second one is defined.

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
from typing import Any, ClassVar, Generic, Literal, TypeVar, Union, get_args

import msgspec
import numpy as np
from numpy.typing import NDArray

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


def pack_mask(mask: Any) -> bytes:
    """Pack a boolean mask (one flag per option, row-major) as bits: option ``i`` is bit
    ``i % 8`` of byte ``i // 8`` (least significant first); the last byte's unused high
    bits are 0. An all-False mask packs to ``b""`` (no veto)."""
    m = np.ascontiguousarray(mask, dtype=bool).ravel()
    return np.packbits(m, bitorder="little").tobytes() if m.any() else b""


def unpack_mask(data: bytes, n: int) -> NDArray[np.bool_]:
    """The ``n`` flags of :func:`pack_mask`'s bytes (``b""``: all False)."""
    if not data:
        return np.zeros(n, dtype=bool)
    return np.unpackbits(np.frombuffer(data, dtype=np.uint8), count=n, bitorder="little").astype(
        bool
    )


def check_mask(name: str, data: bytes, n: int) -> None:
    """A veto mask over ``n`` options: empty, or exactly ``ceil(n / 8)`` bytes (``length``)
    whose unused high bits are 0 (``range``)."""
    if not data:
        return
    if len(data) != (n + 7) // 8:
        raise WireError("length", f"{name} has {len(data)} bytes, expected {(n + 7) // 8}")
    spare = n % 8
    if spare and data[-1] >> spare:
        raise WireError("range", f"{name} sets bits past option {n - 1}")


def check_finite(name: str, *values: float) -> None:
    for x in values:
        if not math.isfinite(x):
            raise WireError("nonfinite", f"{name} is {x}")


def check_array(name: str, data: bytes, n: int | None = None) -> NDArray[np.float64]:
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


def check_unit_votes(name: str, data: bytes, n: int) -> None:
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
    check_unit_range(name, check_array(name, data, n))


def check_unit_range(name: str, a: NDArray[np.float64]) -> None:
    if a.size and (a.min() < -1.0 or a.max() > 1.0):
        raise WireError("range", f"{name} outside [-1, +1] (min {a.min():g}, max {a.max():g})")


MESSAGE_TYPES: dict[str, type[Message]] = {}
"""Every message type by its ``type`` tag (its class name), built by subclassing
:class:`Message`: the built-in ones of :mod:`damn.messages` and any a package defines."""


class Message(msgspec.Struct, frozen=True, kw_only=True, tag_field="type", tag=True):
    """Base of every wire type: adds the ``type`` tag and the schema version ``v``.

    Subclassing registers the tag (the class name) in :data:`MESSAGE_TYPES`; a name
    another class has already taken is a TypeError (a tag is a type's identity on the
    wire, so it must be unique across every package a deployment loads)."""

    v: int = SCHEMA_VERSION

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        name = cls.__name__
        old = MESSAGE_TYPES.get(name)
        same = old is not None and (old.__module__, old.__qualname__) == (
            cls.__module__,
            cls.__qualname__,
        )
        if old is not None and not same:
            raise TypeError(
                f"message tag {name!r} is taken by {old.__module__}.{old.__qualname__}: "
                f"{cls.__module__}.{cls.__qualname__} needs another class name"
            )
        MESSAGE_TYPES[name] = cls  # a module imported again replaces its own class

    def check(self) -> None:
        """Raise :class:`WireError` if the decoded values are unusable."""


M = TypeVar("M", bound=Message)


class Codec(Generic[M]):
    """Encoder and decoder for one message type (or a Union of them), made once.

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


def any_message() -> Any:
    """A runtime Union of every registered message type (for a msgspec decoder)."""
    return Union[tuple(MESSAGE_TYPES.values())]  # noqa: UP007 - msgspec needs a runtime Union


class AnyCodec(Codec[Any]):
    """Decodes any registered message by its ``type`` tag; a type registered after
    this codec was made (a plugin imported later) is picked up on the next decode."""

    def __init__(self) -> None:
        self._known = 0  # len(MESSAGE_TYPES) the decoder was built for (0: not yet)

    def decode(self, data: bytes | bytearray | memoryview) -> Any:
        if self._known != len(MESSAGE_TYPES):
            self._known = len(MESSAGE_TYPES)
            super().__init__(any_message())
        return super().decode(data)


ANY_CODEC: Codec[Any] = AnyCodec()
"""Decodes any registered message by its ``type`` tag (``damn echo`` uses it)."""


def _bytes_fields_of(t: Any, names: set[str], seen: set[Any]) -> None:
    """Add the names of ``bytes`` fields of the Struct ``t`` and of every Struct its
    fields hold (``list[Region]``, ``BehaviorEntry | None``...) to ``names``."""
    if t in seen or not (isinstance(t, type) and issubclass(t, msgspec.Struct)):
        return
    seen.add(t)
    for f in msgspec.structs.fields(t):
        if f.type is bytes:
            names.add(f.name)
        stack = [f.type]
        while stack:
            a = stack.pop()
            stack.extend(get_args(a))
            _bytes_fields_of(a, names, seen)


_BYTES_CACHE: tuple[int, frozenset[str]] = (-1, frozenset())


def _bytes_fields() -> frozenset[str]:
    """The names of float32-array (``bytes``) fields of every registered message."""
    global _BYTES_CACHE
    if _BYTES_CACHE[0] != len(MESSAGE_TYPES):
        names: set[str] = set()
        seen: set[Any] = set()
        for t in MESSAGE_TYPES.values():
            _bytes_fields_of(t, names, seen)
        _BYTES_CACHE = (len(MESSAGE_TYPES), frozenset(names))
    return _BYTES_CACHE[1]


def to_builtins(msg: Message) -> Any:
    """A JSON-friendly view of ``msg``: float32 arrays become lists of floats."""
    return _walk(msgspec.to_builtins(msg, builtin_types=(bytes,)), to_json=True)


MASK_FIELDS = frozenset({"veto", "vetoed"})
"""Fields holding option masks (bits, :func:`pack_mask`), not float32 arrays: in JSON a
list of booleans, one per bit (a multiple of 8; the flags past the last option False)."""


def _walk(obj: Any, *, to_json: bool, key: str = "") -> Any:
    if isinstance(obj, dict):
        return {k: _walk(v, to_json=to_json, key=k) for k, v in obj.items()}
    if key in MASK_FIELDS:
        if to_json and isinstance(obj, bytes):
            bits = np.unpackbits(np.frombuffer(obj, dtype=np.uint8), bitorder="little")
            return [bool(b) for b in bits]
        if not to_json and isinstance(obj, list):
            return np.packbits(np.asarray(obj, dtype=bool), bitorder="little").tobytes()
    if to_json and isinstance(obj, bytes):
        if len(obj) % 4 == 0:
            return [round(float(x), 6) for x in np.frombuffer(obj, dtype=_F32)]
        return obj.hex()
    if isinstance(obj, list):
        if not to_json and key in _bytes_fields():
            return pack_f32(obj)
        return [_walk(v, to_json=to_json) for v in obj]
    return obj


def from_builtins(obj: Any, type_: Any = None) -> Any:
    """Build a checked message from JSON-like data (lists become float32 bytes).

    Used by ``damn pub``; raises :class:`WireError` like :meth:`Codec.decode`.
    """

    target = any_message() if type_ is None else type_
    try:
        msg = msgspec.convert(_walk(obj, to_json=False), target, strict=False)
    except (msgspec.ValidationError, ValueError, TypeError) as e:
        raise WireError("schema", str(e)) from None
    if msg.v != SCHEMA_VERSION:
        raise WireError("version", f"schema version {msg.v}")
    msg.check()
    return msg
