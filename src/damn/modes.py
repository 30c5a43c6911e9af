"""The mode manager (layer 5): modes are data, transitions are pure.

The paper's meta-level control: sequential activity and discrete mode changes
are handled by a mode manager that changes the behaviors' weights, and makes
sure behaviors with mutually exclusive goals never act at once.

- :func:`next_mode` and :func:`weight_tables` are pure functions of a
  :class:`~damn.deploy.ModesSpec`, the current mode and operator overrides;
  :func:`exclusive_violations` checks the invariant.
- :class:`Watch` turns what the vehicle does into events, also pure: entering a
  zone (a mission phase, e.g. ``near_goal``), and lack of progress -- no
  approach to the goal for ``stall_s`` while the speed arbiter holds the speed
  at zero -- which switches to the recovery mode; once the vehicle has moved
  ``back_m`` (or after ``timeout_s``) it hands back to the mode it came from.
- :class:`ModeManager` is the process: it publishes a versioned
  :class:`~damn.messages.WeightTable` per arbiter on ``weights/<arbiter>`` at
  every change and once a second, answers queries on the same keys (an arbiter
  asks when it starts, so a restarted arbiter uses the current mode), follows
  :class:`~damn.messages.ModeEvent` on ``event``, and takes operator requests
  on ``damn/<ns>/modes/ctl`` (:data:`damn.control.ModeRequest`, JSON:
  ``{"op": "set_mode", "mode": M}``, ``{"op": "set_weight", "arbiter": A,
  "behavior": B, "value": W}``, ``{"op": "show"}``).
"""

from __future__ import annotations

import math
import time
from collections import deque
from typing import Any, ClassVar

from pydantic import BaseModel, ConfigDict, Field, model_validator

from damn.bus import Publisher
from damn.control import (
    MODES,
    Dispatch,
    ModeRequest,
    ModeTables,
    Refused,
    SetMode,
    SetWeight,
    ShowModes,
)
from damn.control import encode as encode_control
from damn.messages import (
    ModeEvent,
    ModeState,
    SpeedCommand,
    VehicleState,
    WeightTable,
    encode,
)
from damn.node import Node


class Transition(BaseModel):
    """On ``event`` in mode ``source`` (``*``: any), switch to ``target``."""

    model_config = ConfigDict(extra="forbid", frozen=True, populate_by_name=True)

    source: str = Field("*", alias="from")
    event: str
    target: str = Field(alias="to")


class Zone(BaseModel):
    """Fires ``event`` each time the vehicle enters the disc (a mission phase begins)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    event: str
    center: tuple[float, float]
    radius_m: float = Field(gt=0, allow_inf_nan=False)


class Recovery(BaseModel):
    """Lack of progress switches to ``mode``; moving ``back_m`` hands back.

    Stuck: in any other mode, the distance to ``goal`` shrank by less than
    ``progress_m`` over the last ``stall_s`` while the speed arbiter's command
    stayed at or below ``stopped_speed`` for the last ``stopped_s``, farther than
    ``arrived_m`` from the goal (stopped within it, the vehicle has arrived). Recovered:
    the vehicle moved ``back_m`` from where recovery began, or ``timeout_s``
    passed; the manager returns to the mode it left.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    mode: str
    goal: tuple[float, float]
    stall_s: float = Field(6.0, gt=0, allow_inf_nan=False)
    progress_m: float = Field(0.5, gt=0, allow_inf_nan=False)
    stopped_s: float = Field(2.0, gt=0, allow_inf_nan=False)
    stopped_speed: float = Field(0.05, ge=0, allow_inf_nan=False)
    back_m: float = Field(1.2, gt=0, allow_inf_nan=False)
    arrived_m: float = Field(1.0, ge=0, allow_inf_nan=False)
    timeout_s: float = Field(10.0, gt=0, allow_inf_nan=False)
    speed_arbiter: str = "speed"


class ModesSpec(BaseModel):
    """Modes as data: a weight table per arbiter per mode, transitions, exclusive groups,
    the zones that mark mission phases and the recovery from lack of progress."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    initial: str
    table: dict[str, dict[str, dict[str, float]]]
    default_weight: float = Field(0.0, ge=0, allow_inf_nan=False)
    transitions: list[Transition] = Field(default_factory=list)
    exclusive: list[list[str]] = Field(default_factory=list)
    zones: list[Zone] = Field(default_factory=list)
    recovery: Recovery | None = None
    vehicle: str = "vehicle"  # zones and recovery follow ``state/<vehicle>``

    @model_validator(mode="after")
    def _consistent(self) -> ModesSpec:
        if self.initial not in self.table:
            raise ValueError(
                f"initial mode {self.initial!r} has no table (modes: {sorted(self.table)})"
            )
        for i, t in enumerate(self.transitions):
            for what, mode in (("from", t.source), ("to", t.target)):
                if mode != "*" and mode not in self.table:
                    raise ValueError(f"transitions[{i}].{what}: unknown mode {mode!r}")
        if self.recovery is not None and self.recovery.mode not in self.table:
            raise ValueError(
                f"recovery.mode: unknown mode {self.recovery.mode!r} (modes: {sorted(self.table)})"
            )
        if self.recovery is not None and self.recovery.mode == self.initial:
            raise ValueError("recovery.mode must not be the initial mode")
        for mode, arbiters in self.table.items():
            for arbiter, weights in arbiters.items():
                for behavior, w in weights.items():
                    if not math.isfinite(w) or w < 0:
                        raise ValueError(
                            f"table.{mode}.{arbiter}.{behavior}: weight must be finite "
                            f"and >= 0, got {w}"
                        )
        return self


Overrides = dict[str, dict[str, float]]  # arbiter -> behavior -> weight (operator's)


def next_mode(spec: ModesSpec, mode: str, event: str) -> str:
    """The mode after ``event`` in ``mode`` (the first matching transition wins)."""
    for t in spec.transitions:
        if t.event == event and t.source in (mode, "*"):
            return t.target
    return mode


def weight_tables(
    spec: ModesSpec, mode: str, overrides: Overrides | None = None
) -> dict[str, dict[str, float]]:
    """Per-arbiter weights in ``mode``, operator overrides applied on top."""
    tables = {arb: dict(w) for arb, w in spec.table[mode].items()}
    for arb, ws in (overrides or {}).items():
        tables.setdefault(arb, {}).update(ws)
    return tables


def exclusive_violations(
    spec: ModesSpec, tables: dict[str, dict[str, float]]
) -> list[tuple[str, list[str]]]:
    """``(arbiter, behaviors)`` for each exclusive group with more than one nonzero weight."""
    out = []
    for arb, weights in tables.items():
        for group in spec.exclusive:
            active = [b for b in group if weights.get(b, spec.default_weight) > 0]
            if len(active) > 1:
                out.append((arb, active))
    return out


class Watch:
    """Events from what the vehicle does: zones entered, stuck and recovered (pure).

    Feed it :meth:`pose` and :meth:`speed_command` samples with their times (s,
    the node's clock), then call :meth:`check` with the current mode; it returns
    ``(event, why)`` pairs. ``stuck`` and ``recovered`` come only with a
    :class:`Recovery` spec; :attr:`left` is the mode recovery began in.
    """

    def __init__(self, spec: ModesSpec) -> None:
        self.spec = spec
        self.rec = spec.recovery
        self._dist: deque[tuple[float, float]] = deque()  # (t, distance to goal)
        self._stopped_since: float | None = None
        self._inside = [False] * len(spec.zones)
        self._xy: tuple[float, float] | None = None
        self._t = -math.inf
        self.entered: tuple[float, float, float] | None = None  # recovery began: t, x, y
        self.left: str | None = None
        self.recoveries = 0

    def pose(self, t: float, x: float, y: float) -> None:
        self._t = max(self._t, t)
        self._xy = (x, y)
        if self.rec is not None:
            gx, gy = self.rec.goal
            self._dist.append((t, math.hypot(gx - x, gy - y)))
            while len(self._dist) > 2 and self._dist[1][0] <= t - self.rec.stall_s:
                self._dist.popleft()

    def speed_command(self, t: float, speed: float) -> None:
        self._t = max(self._t, t)
        if self.rec is None or abs(speed) > self.rec.stopped_speed:
            self._stopped_since = None
        elif self._stopped_since is None:
            self._stopped_since = t

    def stalled(self) -> str | None:
        """Why the vehicle counts as stuck now, or None."""
        rec = self.rec
        if rec is None or self._stopped_since is None or len(self._dist) < 2:
            return None
        (t0, d0), (t1, d1) = self._dist[0], self._dist[-1]
        if t1 - t0 < rec.stall_s or self._t - self._stopped_since < rec.stopped_s:
            return None
        if d0 - d1 >= rec.progress_m or d1 <= rec.arrived_m:
            return None
        return (
            f"{d0 - d1:+.2f} m toward the goal in {t1 - t0:.1f} s, speed held at zero "
            f"for {self._t - self._stopped_since:.1f} s"
        )

    def check(self, mode: str) -> list[tuple[str, str]]:
        out: list[tuple[str, str]] = []
        if self._xy is not None:
            x, y = self._xy
            for i, z in enumerate(self.spec.zones):
                inside = math.hypot(x - z.center[0], y - z.center[1]) <= z.radius_m
                if inside and not self._inside[i]:
                    out.append((z.event, f"entered the {z.radius_m:g} m zone at {z.center}"))
                self._inside[i] = inside
        rec = self.rec
        if rec is None or self._xy is None:
            return out
        if mode != rec.mode:
            self.entered = None
            why = self.stalled()
            if why is not None:
                self.entered = (self._t, *self._xy)
                self.left = mode
                self.recoveries += 1
                self._dist.clear()
                self._stopped_since = None
                out.append(("stuck", why))
        elif self.entered is not None:
            t0, x0, y0 = self.entered
            moved = math.hypot(self._xy[0] - x0, self._xy[1] - y0)
            if moved >= rec.back_m or self._t - t0 >= rec.timeout_s:
                self.entered = None
                self._dist.clear()
                out.append(("recovered", f"moved {moved:.2f} m in {self._t - t0:.1f} s"))
        return out


class ModeManager(Node):
    """Holds the current mode and publishes the weight tables for it."""

    role: ClassVar[str] = "modes"

    def __init__(
        self,
        name: str = "modes",
        *,
        ns: str | None = None,
        modes: dict[str, Any],
        publish_hz: float = 1.0,
        watch_hz: float = 5.0,
    ) -> None:
        super().__init__(name, ns=ns)
        self.spec = ModesSpec.model_validate(modes)
        self.mode = self.spec.initial
        self.overrides: dict[str, Overrides] = {}  # mode -> overrides
        self.publish_hz = publish_hz
        self.watch_hz = watch_hz
        # Versions start from the wall clock so a restarted manager never goes backwards.
        self.version = time.time_ns() // 1_000_000
        self.transitions = 0
        self.watch = Watch(self.spec)
        self.watching = bool(self.spec.zones) or self.spec.recovery is not None
        self._requests: Dispatch[ModeRequest, None] = Dispatch(
            MODES, {ShowModes: self._show, SetMode: self._set_mode, SetWeight: self._set_weight}
        )
        problems = exclusive_violations(self.spec, weight_tables(self.spec, self.mode))
        if problems:
            raise ValueError(f"mode {self.mode!r} breaks an exclusive group: {problems}")

    def arbiters(self) -> list[str]:
        return sorted({a for t in self.spec.table.values() for a in t})

    def tables(self) -> dict[str, dict[str, float]]:
        return weight_tables(self.spec, self.mode, self.overrides.get(self.mode))

    def table_message(self, arbiter: str) -> WeightTable:
        return WeightTable(
            arbiter=arbiter,
            mode=self.mode,
            version=self.version,
            weights=self.tables().get(arbiter, {}),
            default_weight=self.spec.default_weight,
        )

    def info(self) -> dict[str, str]:
        return {
            "mode": self.mode,
            "version": str(self.version),
            "transitions": str(self.transitions),
            "recoveries": str(self.watch.recoveries),
        }

    async def setup(self) -> None:
        t = self.topics
        self._pubs: dict[str, Publisher[WeightTable]] = {
            a: self.bus.publisher(t.weights(a), WeightTable, kind="command")
            for a in self.arbiters()
        }
        self._mode_pub = self.bus.publisher(t.mode, ModeState)
        self._events = self.bus.subscribe(t.events, ModeEvent)
        for a in self.arbiters():
            self.bus.transport.queryable(t.weights(a), self._answer_table)
        self.bus.transport.queryable(f"{t.prefix}/modes/ctl", self._control)
        spec = self.spec
        if self.watching:
            self._state = self.bus.subscribe(t.state(spec.vehicle), VehicleState, delivery="latest")
            arbiter = spec.recovery.speed_arbiter if spec.recovery else "speed"
            self._speed = self.bus.subscribe(t.cmd(arbiter), SpeedCommand, delivery="latest")

    def watch_tick(self) -> None:
        """Feed the watch the newest pose and speed command, act on what it says."""
        now = self.clock.now_ns() / 1e9
        for _, st in self._state.drain():
            self.watch.pose(now, st.pose.x, st.pose.y)
        for _, cmd in self._speed.drain():
            self.watch.speed_command(now, cmd.speed)
        for event, why in self.watch.check(self.mode):
            if event == "stuck" and self.spec.recovery is not None:
                self.set_mode(self.spec.recovery.mode, f"stuck: {why}")
            elif event == "recovered":
                self.set_mode(self.watch.left or self.spec.initial, f"recovered: {why}")
            else:
                self.set_mode(next_mode(self.spec, self.mode, event), f"{event}: {why}")

    def _answer_table(self, key: str, _payload: bytes) -> bytes | None:
        arbiter = self.topics.last_chunk(key)
        return encode(self.table_message(arbiter)) if arbiter in self._pubs else None

    def publish(self) -> None:
        """Publish every table and the mode (at a change, and periodically)."""
        for a, pub in self._pubs.items():
            pub.publish(self.table_message(a))
        self._mode_pub.publish(
            ModeState(mode=self.mode, version=self.version, stamp_ns=self.clock.now_ns())
        )

    def set_mode(self, mode: str, why: str) -> None:
        if mode not in self.spec.table:
            raise ValueError(f"unknown mode {mode!r} (modes: {sorted(self.spec.table)})")
        if mode == self.mode:
            return
        self.log.info("mode %s -> %s (%s)", self.mode, mode, why)
        self.mode = mode
        self.version += 1
        self.transitions += 1
        self.publish()

    def set_weight(self, arbiter: str, behavior: str, value: float) -> None:
        if value < 0 or value != value:
            raise ValueError(f"weight must be >= 0, got {value}")
        trial = {k: dict(v) for k, v in self.overrides.get(self.mode, {}).items()}
        trial.setdefault(arbiter, {})[behavior] = value
        problems = exclusive_violations(self.spec, weight_tables(self.spec, self.mode, trial))
        if problems:
            arb, active = problems[0]
            raise ValueError(
                f"refused: {active} are mutually exclusive and would all have nonzero weight on {arb!r}"
            )
        self.overrides[self.mode] = trial
        self.version += 1
        self.publish()

    def _control(self, _key: str, payload: bytes) -> bytes:
        """The reply to one operator request (:data:`~damn.control.ModeRequest`): the
        mode and tables after it, or :class:`~damn.control.Refused` (nothing changed)."""
        try:
            self._requests(payload)
            reply: ModeTables | Refused = ModeTables(
                mode=self.mode, version=self.version, tables=self.tables()
            )
        except (ValueError, KeyError, TypeError) as e:  # ControlError is a ValueError
            reply = Refused(error=str(e))
        return encode_control(reply)

    def _show(self, _req: ShowModes) -> None:
        pass

    def _set_mode(self, req: SetMode) -> None:
        self.set_mode(req.mode, "operator")

    def _set_weight(self, req: SetWeight) -> None:
        self.set_weight(req.arbiter, req.behavior, req.value)

    async def run(self) -> None:
        self.publish()
        self.spawn(self.every(self.publish_hz, self.publish), name="republish")
        if self.watching:
            self.spawn(self.every(self.watch_hz, self.watch_tick), name="watch")
        while True:
            _, ev = await self._events.recv()
            target = next_mode(self.spec, self.mode, ev.event)
            self.set_mode(target, f"event {ev.event!r} from {ev.source}")
