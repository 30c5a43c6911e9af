"""The control plane's wire types (layer 2): requests and replies as tagged unions.

Three endpoints take control requests, each one JSON object (docs/protocol.md,
"Control plane"):

- a host's supervisor, queries on ``agent/<host>/ctl``: :data:`SupervisorRequest`
  (``damn ps``, ``stop``, ``start``, ``swap``, ``logs``, ``down``, ``damn doctor``'s
  ``time``); an empty payload is ``ps``;
- the mode manager, queries on ``modes/ctl``: :data:`ModeRequest` (``damn mode``,
  ``damn weights``); an empty payload is ``show``;
- a group process, one request a line on its stdin: :data:`GroupRequest`; it answers
  with :data:`GroupEvent` lines on its stdout.

A request's ``op`` field is its tag, so the JSON objects are the ones clients sent
before these types existed (``{"op": "swap", "name": "avoid", "params": {...}}``).
A reply's tag is its ``reply`` field; every reply has ``ok`` (False only in
:class:`Refused` and :class:`SwapFailed`, which say why in ``error``).

:class:`RequestCodec` decodes one union and raises :class:`ControlError` on bad
input (not JSON, an unknown ``op``, a missing or mistyped field); a
:class:`Dispatch` maps each request type of a union to its handler and refuses to
be built with one missing. Like :mod:`damn.messages`, a new field gets a default
and a field's type never changes.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Annotated, Any, Generic, TypeVar, Union

import msgspec


class ControlError(ValueError):
    """A control request that is not one: not JSON, an unknown ``op``, a bad field."""


class Request(msgspec.Struct, frozen=True, kw_only=True, tag_field="op"):
    """A control request; its class's tag is the ``op`` field on the wire."""


class Reply(msgspec.Struct, frozen=True, kw_only=True, tag_field="reply"):
    """A control reply; its class's tag is the ``reply`` field on the wire."""

    ok: bool = True


class Refused(Reply, frozen=True, kw_only=True, tag="error"):
    """The request was not carried out (and changed nothing); ``error`` says why."""

    ok: bool = False
    error: str
    log: str = ""  # the end of the log of a process that failed, if one did


# ---------------------------------------------------------------------- supervisor


class Ps(Request, frozen=True, kw_only=True, tag="ps"):
    """The host's processes (``damn ps``; an empty payload asks this too)."""


class Time(Request, frozen=True, kw_only=True, tag="time"):
    """The host's clock (``damn doctor`` measures the offsets)."""


class Stop(Request, frozen=True, kw_only=True, tag="stop"):
    """Stop process ``name`` for good (no restart)."""

    name: str


class Start(Request, frozen=True, kw_only=True, tag="start"):
    """(Re)start process ``name`` of the deployment."""

    name: str


class Swap(Request, frozen=True, kw_only=True, tag="swap"):
    """Replace process ``name`` atomically (``damn swap``): ``entry`` (default: the
    same), ``params`` merged into the running ones (``replace_params``: replacing
    them), ready within ``timeout`` seconds or rolled back."""

    name: str
    entry: str | None = None
    params: dict[str, Any] | None = None
    timeout: Annotated[float, msgspec.Meta(gt=0)] = 20.0  # s
    replace_params: bool = False


class Logs(Request, frozen=True, kw_only=True, tag="logs"):
    """The last ``lines`` lines of process ``name``'s log."""

    name: str
    lines: Annotated[int, msgspec.Meta(ge=0)] = 100


class Down(Request, frozen=True, kw_only=True, tag="down"):
    """Stop every process, then the supervisor (``damn down``)."""


SupervisorRequest = Union[Ps, Time, Stop, Start, Swap, Logs, Down]  # noqa: UP007 - msgspec needs a runtime Union


class PsRow(msgspec.Struct, frozen=True, kw_only=True):
    """One process in ``damn ps``."""

    name: str
    role: str
    host: str
    pid: int | None
    state: str  # pending | running | restarting | exited | failed | stopped
    uptime_s: float | None  # s since it started, None when it is not running
    restarts: int  # over the supervisor's life
    exit_code: int | None
    last_vote_age_s: float | None  # s, as the arbiters' latest reports counted it
    health: str  # "ok", "degraded: ...", or "-" when not running or unknown
    log: str | None
    group: str | None


class ProcessTable(Reply, frozen=True, kw_only=True, tag="ps"):
    """Every process of the host, one row each."""

    rows: list[PsRow]


class Clock(Reply, frozen=True, kw_only=True, tag="time"):
    host: str
    time_ns: int  # the host's wall clock (ns since the epoch)


class Stopped(Reply, frozen=True, kw_only=True, tag="stopped"):
    exit_code: int | None  # None: it was not running


class Started(Reply, frozen=True, kw_only=True, tag="started"):
    pid: int | None  # None: it ended at once


class LogTail(Reply, frozen=True, kw_only=True, tag="logs"):
    path: str
    text: str


class Stopping(Reply, frozen=True, kw_only=True, tag="down"):
    """The supervisor stops its processes, then itself."""


class SwapProof(msgspec.Struct, frozen=True, kw_only=True):
    """What the arbiters' reports during a behavior's swap showed, of the arbiters that
    know it: cycles, cycles without a command or without it counted, and the cycle at
    which the new process was first counted (None: never)."""

    cycles: int
    cycles_without_command: int
    cycles_without_behavior: int
    handover_cycle: int | None


class Swapped(Reply, frozen=True, kw_only=True):
    """A swap is done: ``name`` now runs as ``pid``, with ``entry`` and ``params``."""

    name: str
    pid: int | None
    entry: str
    params: dict[str, Any]


class BehaviorSwapped(Swapped, frozen=True, kw_only=True, tag="swapped_behavior"):
    arbiter: str  # the first arbiter that counted the new process
    cycles: int
    cycles_without_command: int
    cycles_without_behavior: int
    handover_cycle: int | None
    # How ``arbiter`` counted it: "valid", or "zero_weight" / "unknown" (its weight is
    # 0 in the current mode wherever it is known: received and classified, unweighted).
    status: str = "valid"


class ArbiterSwapped(Swapped, frozen=True, kw_only=True, tag="swapped_arbiter"):
    arbiter: str
    bridges_following: int  # bridges that followed the old arbiter (and follow the new)
    watchdog_stops: int  # the bridges' watchdog stops during the swap


class BridgeSwapped(Swapped, frozen=True, kw_only=True, tag="swapped_bridge"):
    mode: str | None  # the new bridge's (``driving``)
    watchdog_stops: int  # the new bridge's


class SwapFailed(Reply, frozen=True, kw_only=True, tag="swap_failed"):
    """The replacement exited or was not ready in time: it was ended, the old one
    keeps running. A behavior's failure carries its proof fields (else None)."""

    ok: bool = False
    error: str
    log: str = ""
    cycles: int | None = None
    cycles_without_command: int | None = None
    cycles_without_behavior: int | None = None
    handover_cycle: int | None = None


AnySwapped = Union[BehaviorSwapped, ArbiterSwapped, BridgeSwapped]  # noqa: UP007
SwapReply = Union[BehaviorSwapped, ArbiterSwapped, BridgeSwapped, SwapFailed, Refused]  # noqa: UP007
SupervisorReply = Union[  # noqa: UP007 - msgspec needs a runtime Union
    ProcessTable,
    Clock,
    Stopped,
    Started,
    LogTail,
    Stopping,
    BehaviorSwapped,
    ArbiterSwapped,
    BridgeSwapped,
    SwapFailed,
    Refused,
]

# ---------------------------------------------------------------------- mode manager


class ShowModes(Request, frozen=True, kw_only=True, tag="show"):
    """The current mode and its weight tables (an empty payload asks this too)."""


class SetMode(Request, frozen=True, kw_only=True, tag="set_mode"):
    mode: str


class SetWeight(Request, frozen=True, kw_only=True, tag="set_weight"):
    """Override ``behavior``'s weight on ``arbiter`` in the current mode."""

    arbiter: str
    behavior: str
    value: float  # >= 0; exclusive groups are enforced by the mode manager


ModeRequest = Union[ShowModes, SetMode, SetWeight]  # noqa: UP007 - msgspec needs a runtime Union


class ModeTables(Reply, frozen=True, kw_only=True, tag="modes"):
    mode: str
    version: int
    tables: dict[str, dict[str, float]]  # arbiter -> behavior -> weight


ModeReply = Union[ModeTables, Refused]  # noqa: UP007 - msgspec needs a runtime Union

# ---------------------------------------------------------------------- group process


class StartNode(Request, frozen=True, kw_only=True, tag="start"):
    """Start node ``name`` of class ``entry`` in the group process."""

    name: str
    entry: str
    params: dict[str, Any] | None = None


class StopNode(Request, frozen=True, kw_only=True, tag="stop"):
    """End node ``name`` (its teardown runs; a bridge commands a stop)."""

    name: str


GroupRequest = Union[StartNode, StopNode]  # noqa: UP007 - msgspec needs a runtime Union


class StartAttempt(Request, frozen=True, kw_only=True, tag="start"):
    """Only the name of a start request (which may be malformed otherwise): the
    group answers it with an ``exited`` event, so the supervisor does not wait."""

    name: str


class GroupEvent(msgspec.Struct, frozen=True, kw_only=True, tag_field="event"):
    """A line of a group process's stdout (after ``damn.group.EVENT``)."""

    name: str


class NodeStarted(GroupEvent, frozen=True, kw_only=True, tag="started"):
    role: str = ""


class NodeExited(GroupEvent, frozen=True, kw_only=True, tag="exited"):
    code: int = 1  # 0: stopped or run returned; 1: it failed; 2: it could not reach the bus
    error: str = ""


AnyGroupEvent = Union[NodeStarted, NodeExited]  # noqa: UP007 - msgspec needs a runtime Union

# ---------------------------------------------------------------------- codec, dispatch

R = TypeVar("R")
T = TypeVar("T")

_encoder = msgspec.json.Encoder()


def encode(msg: msgspec.Struct) -> bytes:
    """A request, reply or event as JSON bytes."""
    return _encoder.encode(msg)


class RequestCodec(Generic[R]):
    """Decodes one union of control messages from JSON, made once.

    ``decode`` raises :class:`ControlError` with msgspec's reason (which names the
    field); an empty payload is ``default`` when one is given.
    """

    def __init__(self, union: Any, *, default: R | None = None) -> None:
        self.types: tuple[type, ...] = tuple(getattr(union, "__args__", (union,)))
        self.default = default
        self._decoder: msgspec.json.Decoder[R] = msgspec.json.Decoder(union)

    def decode(self, data: bytes | bytearray | memoryview | str) -> R:
        if self.default is not None and _blank(data):
            return self.default
        try:
            return self._decoder.decode(data)
        except (msgspec.DecodeError, RecursionError) as e:
            raise ControlError(f"bad request: {e}") from None


def _blank(data: bytes | bytearray | memoryview | str) -> bool:
    return not (data.strip() if isinstance(data, str) else bytes(data).strip())


class Dispatch(Generic[R, T]):
    """One handler per request type of a codec's union (checked complete now):
    ``dispatch(payload)`` decodes and calls the request's handler."""

    def __init__(self, codec: RequestCodec[R], handlers: Mapping[type, Callable[[Any], T]]) -> None:
        missing = [t.__name__ for t in codec.types if t not in handlers]
        extra = [t.__name__ for t in handlers if t not in codec.types]
        if missing or extra:
            raise ValueError(f"handlers missing for {missing}, not requests: {extra}")
        self.codec = codec
        self.handlers = dict(handlers)

    def handle(self, request: R) -> T:
        """Call ``request``'s handler."""
        return self.handlers[type(request)](request)

    def __call__(self, payload: bytes | bytearray | memoryview | str) -> T:
        """Decode ``payload`` (:class:`ControlError` if it is no request) and handle it."""
        return self.handle(self.codec.decode(payload))


SUPERVISOR: RequestCodec[SupervisorRequest] = RequestCodec(SupervisorRequest, default=Ps())
MODES: RequestCodec[ModeRequest] = RequestCodec(ModeRequest, default=ShowModes())
GROUP: RequestCodec[GroupRequest] = RequestCodec(GroupRequest)
START_ATTEMPT: RequestCodec[StartAttempt | StopNode] = RequestCodec(Union[StartAttempt, StopNode])  # noqa: UP007
"""What a malformed group request still says: a start's name (a stop needs nothing)."""
GROUP_EVENTS: RequestCodec[AnyGroupEvent] = RequestCodec(AnyGroupEvent)
