"""The behavior API (layer 5): write ``vote()``, the runtime does the rest.

A behavior author subclasses :class:`Behavior` with the command space it votes over
(``space=``: any :class:`~damn.spaces.Space`, of any registered kinds; it sends
:class:`~damn.messages.Votes`), or one of the built-in spaces' bases --
:class:`TurnBehavior` (votes over curvature), :class:`SpeedBehavior` (highest
acceptable speed, or votes over speed bins), :class:`GridBehavior` (curvature by
speed), :class:`RegionBehavior`, :class:`UtilityBehavior` -- and writes ``vote(inputs)``: synchronous, pure and fast — inputs in, votes out.
The runtime owns everything async: it subscribes to the declared inputs
(latest value per input, None again once silent for ``input_timeout_s``),
calls ``vote`` at ``rate_hz`` on the node's clock,
stamps the result with a header (sequence number, time, the vehicle pose the
vote was computed for, time-to-live) and publishes it on
``damn/<ns>/votes/<arbiter>/<name>``. Unit-test a behavior by calling
``vote()`` directly with an :class:`Inputs`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar, Generic, Literal, TypeVar

import numpy as np
from numpy.typing import NDArray

from damn.bus import Publisher, Subscription
from damn.messages import (
    MAX_REGION_POINTS,
    MAX_REGIONS,
    MAX_UTILITY_ELEMENTS,
    GridVotes,
    Message,
    Pose2D,
    Region,
    RegionVotes,
    SpeedVotes,
    TurnVotes,
    UtilityVotes,
    VehicleState,
    VoteHeader,
    Votes,
    axes_of,
    in_unit_range,
    pack_f32,
    pack_mask,
    space_spec,
)
from damn.node import Node
from damn.spaces import CommandSpace, GridSpace, Space, curvature_space, speed_space
from damn.wiring import Port, Wiring

ORIGIN = Pose2D(x=0.0, y=0.0, theta=0.0)


@dataclass(frozen=True)
class Ballot:
    """What a turn behavior's ``vote()`` may return instead of the bare votes: the votes and
    the options it forbids (``veto``: a bool mask over the space; True: never choose it).

    A veto is not weighted: the arbiter never chooses a vetoed option while the vote
    counts (it expires with the vote's ttl_s); at weight 0 it counts only for the behaviors
    the arbiter's ``veto_at_zero_weight`` lists. ``docs/protocol.md`` has the wire form.
    """

    votes: Any
    veto: Any = None


T = TypeVar("T")
R = TypeVar("R")


class Input(Generic[T]):
    """A declared input of a behavior: a message type on a key, as a class attribute.

    ``key`` is relative to ``damn/<ns>/`` and may name the behavior's
    attributes in braces (``"teleop/{operator}"``). The runtime subscribes to
    it (latest value) and ``inputs[self.scan]`` reads it, typed ``T | None``::

        class Avoid(TurnBehavior):
            scan = Input(RangeScan, "sensor/scan")

            def vote(self, inputs):
                scan = inputs[self.scan]  # RangeScan | None
    """

    def __init__(self, type_: type[T], key: str) -> None:
        self.type = type_
        self.key = key
        self.name = ""

    def __set_name__(self, owner: type, name: str) -> None:
        self.name = name

    def resolve(self, node: Node) -> str:
        """The concrete key for ``node`` (its namespace and attributes)."""
        return f"{node.topics.prefix}/{self.key.format_map(vars(node))}"

    def __repr__(self) -> str:
        return f"Input({self.type.__name__}, {self.key!r})"


class Inputs:
    """The latest message of each declared input (``None`` until one arrives).

    ``inputs[an_input]`` reads a declared :class:`Input` with its type;
    ``inputs.state`` is the vehicle state; ``inputs.get(name)`` (and attribute
    access, untyped) read any input by name.
    """

    def __init__(self, **values: Any) -> None:
        self._values: dict[str, Any] = dict(values)

    def __getitem__(self, inp: Input[T]) -> T | None:
        value = self._values.get(inp.name)
        return value if isinstance(value, inp.type) else None

    @property
    def state(self) -> VehicleState | None:
        """The latest vehicle state (input ``state``)."""
        value = self._values.get("state")
        return value if isinstance(value, VehicleState) else None

    def __getattr__(self, name: str) -> Any:
        try:
            return self._values[name]
        except KeyError:
            raise AttributeError(f"no input named {name!r}") from None

    def get(self, name: str, default: Any = None) -> Any:
        return self._values.get(name, default)

    def set(self, name: str, value: Any) -> None:
        self._values[name] = value

    def ready(self, *names: str) -> bool:
        """Whether every named input has a value."""
        return all(self._values.get(n) is not None for n in names)


class Behavior(Node, Generic[R]):
    """Base of every behavior, generic over what :meth:`vote` returns (``R``).

    Over any command space: give ``space`` (a :class:`~damn.spaces.Space`, a
    :class:`~damn.spaces.CommandSpace`, or a list of axes ``{kind, lo, hi, n}`` as a
    deployment writes it) and write :meth:`vote` returning an array of
    ``self.space.shape`` (``self.space.mesh`` gives every option's command); the
    runtime sends it as :class:`~damn.messages.Votes` to ``arbiter`` (default
    :attr:`default_arbiter`), e.g. a :class:`~damn.arbiters.space.SpaceCore`.

    A subclass for another kind of vote sets :attr:`vote_type` (the wire
    message), :attr:`default_arbiter`, and implements :meth:`build` (stamped
    header + ``vote()``'s result -> message): :class:`TurnBehavior`,
    :class:`SpeedBehavior`, :class:`GridBehavior`, :class:`RegionBehavior` and
    :class:`UtilityBehavior` are the built-in cases. Inputs are declared as
    :class:`Input` class attributes (or by overriding :meth:`inputs`).
    """

    role: ClassVar[str] = "behavior"
    default_arbiter: ClassVar[str] = "turn"
    vote_type: ClassVar[type[Message]] = Votes
    space: Any  # the command space this behavior votes over, or None (regions, utilities)

    def __init__(
        self,
        name: str,
        *,
        ns: str | None = None,
        arbiter: str | None = None,
        rate_hz: float = 10.0,
        ttl_s: float = 1.0,
        vehicle: str = "vehicle",
        input_timeout_s: float | None = 2.0,
        space: Any = None,
    ) -> None:
        super().__init__(name, ns=ns)
        if space is not None:
            self.space = Space.of(space)  # ValueError naming what is wrong with it
            self._vote_axes = axes_of(self.space)
        if input_timeout_s is not None and not input_timeout_s > 0:
            raise ValueError(f"input_timeout_s must be > 0 or None, got {input_timeout_s}")
        self.input_timeout_s = input_timeout_s
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        if not ttl_s > 0:
            raise ValueError(f"ttl_s must be > 0, got {ttl_s}")
        self.arbiter = arbiter or self.default_arbiter
        self.rate_hz = rate_hz
        self.ttl_s = ttl_s
        self.vehicle = vehicle
        self.seq = 0
        self.current = Inputs()
        self._subs: dict[str, Subscription[Any]] = {}
        self._received: dict[str, int] = {}  # input -> when it last arrived (node clock, ns)
        self.votes_clipped = 0

    def inputs(self) -> dict[str, tuple[str, Any]]:
        """Every input: ``{name: (key expression, message type)}``.

        Called once in ``setup``: the vehicle state as ``state``, and every
        :class:`Input` class attribute. Override and extend for inputs whose
        key is computed (``{**super().inputs(), "scan": (...)}``).
        """
        out: dict[str, tuple[str, Any]] = {"state": (self.topics.state(self.vehicle), VehicleState)}
        for klass in reversed(type(self).__mro__):
            for name, value in vars(klass).items():
                if isinstance(value, Input):
                    out[name] = (value.resolve(self), value.type)
        return out

    def info(self) -> dict[str, str]:
        return {"arbiter": self.arbiter, "rate_hz": f"{self.rate_hz:g}", "seq": str(self.seq)}

    def wiring(self) -> Wiring:
        w = Wiring()
        w.publishes.append(
            Port(
                self.topics.votes(self.arbiter, self.name),
                self.vote_type,
                space=getattr(self, "space", None),
            )
        )
        for key, type_ in self.inputs().values():
            w.subscribes.append(Port(key, type_))
        return w

    async def setup(self) -> None:
        for input_name, (key, type_) in self.inputs().items():
            self._subs[input_name] = self.bus.subscribe(key, type_, delivery="latest")
            self.current.set(input_name, None)
        self._pub: Publisher[Any] = self.bus.publisher(
            self.topics.votes(self.arbiter, self.name), self.vote_type
        )

    async def run(self) -> None:
        await self.every(self.rate_hz, self.step)

    def step(self) -> None:
        """One tick: refresh inputs, call ``vote``, publish the stamped result.

        An input that has not arrived for ``input_timeout_s`` reads as None again,
        so a behavior whose sensor died stops voting (and the arbiter's
        time-to-live check retires its last votes) instead of voting on old data.
        """
        now = self.clock.now_ns()
        for input_name, sub in self._subs.items():
            fresh = sub.drain()
            if fresh:
                self.current.set(input_name, fresh[-1][1])
                self._received[input_name] = now
            elif (
                self.input_timeout_s is not None
                and self.current.get(input_name) is not None
                and now - self._received.get(input_name, now) > self.input_timeout_s * 1e9
            ):
                self.log.warning(
                    "input %r silent for %.1f s: ignoring it", input_name, self.input_timeout_s
                )
                self.current.set(input_name, None)
        result = self.vote(self.current)
        if result is None:
            return
        self.seq += 1
        header = VoteHeader(
            source=self.name,
            seq=self.seq,
            stamp_ns=self.stamp_ns(),
            pose=self.vote_pose(),
            ttl_s=self.ttl_s,
            instance=self.instance,
        )
        self._pub.publish(self.build(header, result))

    def stamp_ns(self) -> int:
        """The timestamp put on a vote: now, on the node's clock."""
        return self.clock.now_ns()

    def vote_pose(self) -> Pose2D:
        """The pose a vote was computed for: the latest vehicle state, else the origin."""
        state = self.current.get("state")
        return state.pose if isinstance(state, VehicleState) else ORIGIN

    def _clip(self, votes: Any, space: CommandSpace | GridSpace | Space) -> bytes:
        a = np.asarray(votes, dtype=np.float64)
        shape = space.shape if isinstance(space, GridSpace | Space) else (space.n,)
        if a.shape != shape:
            raise ValueError(
                f"{self.name}.vote() returned shape {a.shape}, the space has shape {shape}"
            )
        if in_unit_range(a):  # the common case, without numpy calls for small spaces
            return pack_f32(a)
        bad = ~np.isfinite(a) | (a < -1.0) | (a > 1.0)
        if bad.any():
            self.votes_clipped += int(bad.sum())
            a = np.clip(np.nan_to_num(a, nan=-1.0, posinf=1.0, neginf=-1.0), -1.0, 1.0)
        return pack_f32(a)

    def build(self, header: VoteHeader, result: R) -> Message:
        """The message to publish for ``vote()``'s ``result`` under ``header``
        (called on every tick that voted; raise ValueError for a bad result).

        Here: :class:`~damn.messages.Votes` over ``self.space`` (out-of-range values
        clipped and counted in ``votes_clipped``); other vote types override it."""
        if not isinstance(getattr(self, "space", None), Space):
            raise NotImplementedError(
                f"{type(self).__name__} must implement build() or be given a space"
            )
        return Votes(header=header, axes=self._vote_axes, votes=self._clip(result, self.space))

    def vote(self, inputs: Inputs) -> R | None:
        """Override: compute this behavior's votes from ``inputs`` (or None to skip).

        Called at ``rate_hz`` on the node's clock; synchronous, pure and fast."""
        raise NotImplementedError(f"{type(self).__name__} must implement vote()")


_BehaviorBase = Behavior  # the former private name (navbench, older code)


class TurnBehavior(Behavior[NDArray[np.float64] | Ballot]):
    """A behavior that votes in [-1, +1] for each curvature of the turn space.

    ``vote`` returns an array of ``space.n`` values (``self.space.values`` are
    the curvatures, 1/m, positive left), a :class:`Ballot` (the votes and the
    curvatures it vetoes), or None to send nothing this tick. Out-of-range
    values are clipped and counted in ``votes_clipped``.
    """

    default_arbiter = "turn"
    vote_type = TurnVotes

    def __init__(
        self,
        name: str,
        *,
        bins: int = 51,
        max_curvature: float = 0.125,
        **kwargs: Any,
    ) -> None:
        super().__init__(name, **kwargs)
        self.space = curvature_space(bins, max_curvature)
        self._spec = space_spec(self.space)

    def build(self, header: VoteHeader, result: NDArray[np.float64] | Ballot) -> Message:
        if isinstance(result, Ballot):
            veto = b""
            if result.veto is not None:
                mask = np.asarray(result.veto, dtype=bool)
                if mask.shape != (self.space.n,):
                    raise ValueError(
                        f"{self.name}.vote() vetoed a mask of shape {mask.shape}, the space "
                        f"has shape ({self.space.n},)"
                    )
                veto = pack_mask(mask)
            votes = self._clip(result.votes, self.space)
            return TurnVotes(header=header, space=self._spec, votes=votes, veto=veto)
        return TurnVotes(header=header, space=self._spec, votes=self._clip(result, self.space))


class SpeedBehavior(Behavior[float | NDArray[np.float64]]):
    """A behavior that limits speed.

    ``vote`` returns a float (the highest speed it accepts, m/s: the arbiter
    takes the minimum of these maxima; negative asks to reverse, down to
    ``min_speed``) or an array over ``self.space`` (speed bins from ``min_speed``
    to ``max_speed``, for the vote-over-bins mode), or None.
    """

    default_arbiter = "speed"
    vote_type = SpeedVotes

    def __init__(
        self,
        name: str,
        *,
        bins: int = 51,
        max_speed: float = 2.0,
        min_speed: float = 0.0,
        **kwargs: Any,
    ) -> None:
        super().__init__(name, **kwargs)
        if not (math.isfinite(min_speed) and min_speed <= 0.0):
            raise ValueError(f"min_speed must be <= 0 m/s (reverse), got {min_speed!r}")
        self.space = speed_space(bins, max_speed, min_speed)
        self._spec = space_spec(self.space)

    def build(self, header: VoteHeader, result: float | NDArray[np.float64]) -> Message:
        if isinstance(result, int | float | np.floating):
            value = float(result)
            if not np.isfinite(value) or value < self.space.lo:
                raise ValueError(f"{self.name}.vote() returned max speed {value}")
            return SpeedVotes(header=header, max_speed=value)
        return SpeedVotes(header=header, space=self._spec, votes=self._clip(result, self.space))


class GridBehavior(Behavior[NDArray[np.float64]]):
    """A behavior that votes in [-1, +1] for every (curvature, speed) pair at once.

    ``vote`` returns an array of shape ``self.space.shape`` = (curvature bins,
    speed bins): ``votes[i, j]`` is for curvature ``self.space.x.values[i]``
    (1/m) at speed ``self.space.y.values[j]`` (m/s). It goes out as GridVotes
    to a joint arbiter (:mod:`damn.arbiters.joint`, default name ``drive``),
    so a behavior can couple the two ("turn sharply only when slow").
    """

    default_arbiter = "drive"
    vote_type = GridVotes

    def __init__(
        self,
        name: str,
        *,
        curvature_bins: int = 51,
        max_curvature: float = 0.125,
        speed_bins: int = 16,
        max_speed: float = 1.5,
        **kwargs: Any,
    ) -> None:
        super().__init__(name, **kwargs)
        self.space = GridSpace(
            curvature_space(curvature_bins, max_curvature), speed_space(speed_bins, max_speed)
        )
        self._axes = (space_spec(self.space.x), space_spec(self.space.y))

    def build(self, header: VoteHeader, result: NDArray[np.float64]) -> Message:
        x, y = self._axes
        return GridVotes(header=header, x=x, y=y, votes=self._clip(result, self.space))


Polygon = Any
"""A ground polygon: an (N >= 3, 2) array-like of world-frame (x, y) vertices, m."""


class RegionBehavior(Behavior[list[tuple[Polygon, float]]]):
    """A behavior that votes where on the ground a camera should (not) look.

    ``vote`` returns a list of ``(polygon, value)``: world-frame polygons (an
    (N >= 3, 2) array of (x, y), m) with a value in [-1, +1], or None. Each
    vote replaces all of this behavior's previous regions at the
    field-of-regard arbiter (:mod:`damn.arbiters.regard`, default name
    ``regard``). Values out of range are clipped and counted; polygons that are
    not finite or have fewer than 3 vertices are dropped and counted
    (``regions_dropped``); beyond :data:`~damn.messages.MAX_REGIONS` regions or
    :data:`~damn.messages.MAX_REGION_POINTS` vertices the rest is dropped.
    """

    default_arbiter = "regard"
    vote_type = RegionVotes
    space = None

    def __init__(self, name: str, **kwargs: Any) -> None:
        kwargs.setdefault("rate_hz", 2.0)
        kwargs.setdefault("ttl_s", 2.0)
        super().__init__(name, **kwargs)
        self.regions_dropped = 0

    def build(self, header: VoteHeader, result: list[tuple[Polygon, float]]) -> Message:
        regions: list[Region] = []
        points = 0
        for polygon, value in result:
            p = np.asarray(polygon, dtype=np.float64)
            ok = p.ndim == 2 and p.shape[1] == 2 and len(p) >= 3 and bool(np.isfinite(p).all())
            if not ok or not np.isfinite(value) or len(regions) >= MAX_REGIONS:
                self.regions_dropped += 1
                continue
            if points + len(p) > MAX_REGION_POINTS:
                self.regions_dropped += 1
                continue
            v = float(value)
            if not -1.0 <= v <= 1.0:
                self.votes_clipped += 1
                v = min(max(v, -1.0), 1.0)
            points += len(p)
            regions.append(Region(points=pack_f32(p.ravel()), value=v))
        return RegionVotes(header=header, regions=regions)


Elements = tuple[Any, Any, Any, Any]
"""Utility elements: arrays ``(x, y, utility, sigma)`` (world frame, m; [-1, +1]; m)."""


class UtilityBehavior(Behavior[Elements]):
    """A behavior that votes the utility of world locations, for the path arbiter.

    ``vote`` returns ``(x, y, utility, sigma)``: equal-length arrays of element
    positions (world frame, m), utilities in [-1, +1] and position uncertainties
    (m, >= 0), or None. ``radius`` is the elements' extent (m) and ``kind`` how
    they count along a trajectory: ``"event"`` once (an obstacle, the goal) or
    ``"path"`` per metre (a road, a route); see :mod:`damn.arbiters.path`. Each
    vote replaces all of this behavior's previous elements at the arbiter
    (default name ``path``). Non-finite elements are dropped and counted
    (``elements_dropped``), utilities clipped (``votes_clipped``), and beyond
    :data:`~damn.messages.MAX_UTILITY_ELEMENTS` the rest is dropped.
    """

    default_arbiter = "path"
    vote_type = UtilityVotes
    space = None
    kind: ClassVar[Literal["event", "path"]] = "event"

    def __init__(self, name: str, *, radius: float = 0.5, **kwargs: Any) -> None:
        super().__init__(name, **kwargs)
        if not (np.isfinite(radius) and radius > 0):
            raise ValueError(f"radius must be > 0 m, got {radius!r}")
        self.radius = float(radius)
        self.elements_dropped = 0

    def build(self, header: VoteHeader, result: Elements) -> Message:
        x, y, u, s = (np.atleast_1d(np.asarray(a, dtype=np.float64)) for a in result)
        if not x.shape == y.shape == u.shape == s.shape or x.ndim != 1:
            raise ValueError(
                f"{self.name}.vote() returned arrays of shapes "
                f"{x.shape}, {y.shape}, {u.shape}, {s.shape}"
            )
        ok = np.isfinite(x) & np.isfinite(y) & np.isfinite(u) & np.isfinite(s) & (s >= 0)
        if len(ok) - int(ok.sum()):
            self.elements_dropped += len(ok) - int(ok.sum())
        x, y, u, s = x[ok], y[ok], u[ok], s[ok]
        if len(x) > MAX_UTILITY_ELEMENTS:
            self.elements_dropped += len(x) - MAX_UTILITY_ELEMENTS
            x, y, u, s = (a[:MAX_UTILITY_ELEMENTS] for a in (x, y, u, s))
        out = (u < -1.0) | (u > 1.0)
        if out.any():
            self.votes_clipped += int(out.sum())
            u = np.clip(u, -1.0, 1.0)
        return UtilityVotes(
            header=header,
            x=pack_f32(x),
            y=pack_f32(y),
            utility=pack_f32(u),
            sigma=pack_f32(s),
            radius=self.radius,
            kind=self.kind,
        )
