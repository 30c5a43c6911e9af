"""The mode manager (layer 5): modes are data, transitions are pure.

The paper's meta-level control: sequential activity and discrete mode changes
are handled by a mode manager that changes the behaviors' weights, and makes
sure behaviors with mutually exclusive goals never act at once.

- :func:`next_mode` and :func:`weight_tables` are pure functions of a
  :class:`~damn.deploy.ModesSpec`, the current mode and operator overrides;
  :func:`exclusive_violations` checks the invariant.
- :class:`ModeManager` is the process: it publishes a versioned
  :class:`~damn.messages.WeightTable` per arbiter on ``weights/<arbiter>`` at
  every change and once a second, answers queries on the same keys (an arbiter
  asks when it starts, so a restarted arbiter uses the current mode), follows
  :class:`~damn.messages.ModeEvent` on ``event``, and takes operator requests
  on ``damn/<ns>/modes/ctl`` (JSON: ``{"op": "set_mode", "mode": M}``,
  ``{"op": "set_weight", "arbiter": A, "behavior": B, "value": W}``,
  ``{"op": "show"}``).
"""

from __future__ import annotations

import json
import math
import time
from typing import Any, ClassVar

from pydantic import BaseModel, ConfigDict, Field, model_validator

from damn.bus import Publisher
from damn.messages import ModeEvent, ModeState, WeightTable, encode
from damn.node import Node


class Transition(BaseModel):
    """On ``event`` in mode ``source`` (``*``: any), switch to ``target``."""

    model_config = ConfigDict(extra="forbid", frozen=True, populate_by_name=True)

    source: str = Field("*", alias="from")
    event: str
    target: str = Field(alias="to")


class ModesSpec(BaseModel):
    """Modes as data: a weight table per arbiter per mode, transitions, exclusive groups."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    initial: str
    table: dict[str, dict[str, dict[str, float]]]
    default_weight: float = Field(0.0, ge=0, allow_inf_nan=False)
    transitions: list[Transition] = Field(default_factory=list)
    exclusive: list[list[str]] = Field(default_factory=list)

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
    ) -> None:
        super().__init__(name, ns=ns)
        self.spec = ModesSpec.model_validate(modes)
        self.mode = self.spec.initial
        self.overrides: dict[str, Overrides] = {}  # mode -> overrides
        self.publish_hz = publish_hz
        # Versions start from the wall clock so a restarted manager never goes backwards.
        self.version = time.time_ns() // 1_000_000
        self.transitions = 0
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
        try:
            req = json.loads(payload or b"{}")
            op = req.get("op", "show")
            if op == "set_mode":
                self.set_mode(str(req["mode"]), "operator")
            elif op == "set_weight":
                self.set_weight(str(req["arbiter"]), str(req["behavior"]), float(req["value"]))
            elif op != "show":
                raise ValueError(f"unknown op {op!r}")
            out: dict[str, Any] = {
                "ok": True,
                "mode": self.mode,
                "version": self.version,
                "tables": self.tables(),
            }
        except (ValueError, KeyError, TypeError) as e:
            out = {"ok": False, "error": str(e)}
        return json.dumps(out).encode()

    async def run(self) -> None:
        self.publish()
        self.spawn(self.every(self.publish_hz, self.publish), name="republish")
        while True:
            _, ev = await self._events.recv()
            target = next_mode(self.spec, self.mode, ev.event)
            self.set_mode(target, f"event {ev.event!r} from {ev.source}")
