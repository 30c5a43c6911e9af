"""The pure safety gate: :class:`SafetyGate`, the watchdog / e-stop / limits state machine.

Synchronous and bus-free (the rules are in :mod:`damn.gate`'s docstring): the
caller feeds it commands (:meth:`SafetyGate.submit`), e-stops
(:meth:`SafetyGate.on_estop`) and ``now_ns`` on the node clock; every
:meth:`SafetyGate.cycle` (and, on arrival, :meth:`SafetyGate.forward`) hands
exactly one command to its sink. :class:`~damn.gate.runtime.GatedBridge` wraps
one in a node.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import replace
from typing import Generic

from damn.clock import NS
from damn.gate.policy import C, GateCounters, GateMode, GatePolicy, GateState, check_positive
from damn.messages import EStop

_log = logging.getLogger("damn.gate")


class SafetyGate(Generic[C]):
    """Watchdog, e-stop latch, limits and on-arrival sends for commands of type ``C``.

    Synchronous and bus-free: the caller passes ``now_ns`` (node clock) to each
    call. ``sink(cmd, now_ns)`` receives every command sent and must not raise.
    An e-stop latch sends the safe command at once only between :meth:`open`
    (the driver is ready) and :meth:`close`; :meth:`cycle` and :meth:`forward`
    always send (call them only while open). ``counters`` may be a subclass instance
    (a bridge's :class:`BridgeCounters`); ``name`` is the e-stop source of
    ``start_estopped``.
    """

    def __init__(
        self,
        policy: GatePolicy[C],
        sink: Callable[[C, int], None],
        *,
        deadline_s: float,
        period_s: float,
        on_arrival: bool = False,
        start_estopped: bool = False,
        name: str = "",
        counters: GateCounters | None = None,
        log: logging.Logger | None = None,
    ) -> None:
        check_positive("deadline_s", deadline_s)
        check_positive("period_s", period_s)
        self.policy = policy
        self.sink = sink
        self.deadline_s = float(deadline_s)
        self.deadline_ns = int(deadline_s * NS)
        self.period_s = float(period_s)
        self.on_arrival = bool(on_arrival)
        self.counters = counters if counters is not None else GateCounters()
        self.log = log if log is not None else _log
        self.state = GateState(mode="idle", since_ns=0, reason="no command yet")
        self.latched = False
        """True while an e-stop is latched."""
        if start_estopped:
            self.latched = True
            self.state = GateState(
                mode="estop", since_ns=0, reason="started e-stopped", estop_source=name
            )
        self.latest: C | None = None
        """The newest accepted command (None: none, or forgotten by an e-stop)."""
        self.arrival_ns = 0
        self.instance = ""  # the process whose commands are followed (``instance`` field)
        self.retired: set[str] = set()  # processes it replaced (an arbiter swap)
        self.from_retired = 0  # commands ignored because they came from one of those
        self.sent: C | None = None
        """The last command sent (None: nothing sent yet)."""
        self.sent_ns: int | None = None
        self.live = False
        """True between :meth:`open` and :meth:`close`."""

    @property
    def last_sent(self) -> C:
        """The last command sent, or ``safe_command(None)`` before the first send."""
        return self.sent if self.sent is not None else self.policy.safe_command(None)

    # ------------------------------------------------------------------ lifecycle

    def open(self, since_ns: int) -> None:
        """The sink is ready: e-stops send at once from now on; the mode dates from
        ``since_ns``."""
        self.state = replace(self.state, since_ns=since_ns)
        self.live = True

    def close(self, now_ns: int) -> None:
        """Send the safe command a last time (mode ``idle``, "shutdown"); no-op unless open."""
        if not self.live:
            return
        try:
            self._set_mode("idle", "shutdown", now_ns)
            self._send(self.policy.safe_command(self.sent), now_ns)
        finally:
            self.live = False

    # ------------------------------------------------------------------ inputs

    def submit(self, cmd: C, now_ns: int) -> bool:
        """Take one command arriving at ``now_ns``. False when it is refused
        (``accept_command``) or discarded (e-stop latched); neither feeds the watchdog."""
        if not self.policy.accept_command(cmd, now_ns):
            self.counters.rejected += 1
            return False
        if not self._follow(str(getattr(cmd, "instance", "")), now_ns):
            return False
        if self.latched:
            self.counters.discarded_while_estop += 1
            return False
        self.counters.commands += 1
        self.latest = cmd
        self.arrival_ns = now_ns
        return True

    def _follow(self, instance: str, now_ns: int) -> bool:
        """Which sending process to follow when two publish commands (an arbiter swap):
        the newest, from its first accepted command; the one it replaced is ignored
        while the newest's commands are fresh (it counts again once they go stale)."""
        if instance == self.instance:
            return True
        fresh = now_ns - self.arrival_ns <= self.deadline_ns
        if instance in self.retired and fresh:
            self.from_retired += 1
            return False
        if self.instance:
            self.retired.add(self.instance)
        self.retired.discard(instance)
        self.instance = instance
        return True

    def on_estop(self, msg: EStop, now_ns: int) -> None:
        """Latch (engaged) or release an e-stop; a latch sends the safe command at once."""
        if msg.engaged:
            if self.latched:
                return
            self.latched = True
            self.counters.estop_latched += 1
            self.latest = None
            why = f"e-stop by {msg.source}" + (f": {msg.reason}" if msg.reason else "")
            self._set_mode("estop", why, now_ns, estop_source=msg.source)
            if self.live:
                self._send(self.policy.safe_command(self.sent), now_ns)
        elif self.latched:
            self.latched = False
            self.counters.estop_released += 1
            self.latest = None  # move again only on a command that arrives from now on
            self._set_mode("idle", f"e-stop released by {msg.source}", now_ns)

    # ------------------------------------------------------------------ decisions

    def decide(self, now_ns: int) -> tuple[GateMode, str, C | None]:
        """The mode at ``now_ns``, a reason, and the command to follow (if driving)."""
        if self.latched:
            return "estop", self.state.reason, None
        cmd = self.latest
        if cmd is None:
            reason = self.state.reason if self.state.mode == "idle" else "no command"
            return "idle", reason, None
        age_ns = now_ns - self.arrival_ns
        if age_ns > self.deadline_ns:
            return "watchdog_stop", f"no command for {age_ns / NS:.3f} s", None
        return "driving", f"following {self.policy.command_source(cmd)}", cmd

    def cycle(self, now_ns: int) -> C:
        """One control cycle: decide, limit, send; returns what was sent."""
        mode, reason, cmd = self.decide(now_ns)
        out = self._limited(cmd, now_ns) if cmd is not None else self.policy.safe_command(self.sent)
        self._set_mode(mode, reason, now_ns)
        return self._send(out, now_ns)

    def forward(self, now_ns: int) -> bool:
        """Send the newest command now, between cycles (``on_arrival``); False when
        there is nothing to follow (latched, idle or stale: the cycle handles those)."""
        mode, reason, cmd = self.decide(now_ns)
        if cmd is None:
            return False
        self._set_mode(mode, reason, now_ns)
        out = self._limited(cmd, now_ns)
        self.counters.forwards += 1
        self._send(out, now_ns)
        return True

    def _limited(self, cmd: C, now_ns: int) -> C:
        """``cmd`` limited over the time since the previous send (one period in
        fixed-rate mode, as the cycle is the only sender there)."""
        dt = self.period_s
        if self.on_arrival and self.sent_ns is not None:
            dt = min(self.period_s, max(0.0, (now_ns - self.sent_ns) / NS))
        return self.policy.limit_command(self.last_sent, cmd, dt)

    def _send(self, cmd: C, now_ns: int) -> C:
        if not self.policy.check_command(cmd):  # cannot happen; never pass garbage on
            cmd = self.policy.safe_command(None)
        self.sent = cmd
        self.sent_ns = now_ns
        self.counters.sends += 1
        if self.policy.is_stop(cmd):
            self.counters.stop_sends += 1
        self.sink(cmd, now_ns)
        return cmd

    def _set_mode(
        self, mode: GateMode, reason: str, now_ns: int, *, estop_source: str | None = None
    ) -> None:
        if mode == self.state.mode:
            return
        prev = self.state.mode
        if mode == "watchdog_stop":
            self.counters.stops_by_watchdog += 1
        self.state = replace(
            self.state,
            mode=mode,
            since_ns=now_ns,
            reason=reason,
            estop_source=estop_source if estop_source is not None else "",
        )
        logf = self.log.warning if mode in ("watchdog_stop", "estop") else self.log.info
        logf("mode %s -> %s (%s)", prev, mode, reason)

    # ------------------------------------------------------------------ status

    def state_info(self) -> dict[str, str]:
        """Mode, since, reason, the last command sent (``command_info``), e-stop source."""
        s = self.state
        return {
            "mode": s.mode,
            "mode_since_ns": str(s.since_ns),
            "mode_reason": s.reason,
            **self.policy.command_info(self.last_sent),
            "estop_source": s.estop_source,
        }

    def info(self) -> dict[str, str]:
        """``latched``, ``on_arrival`` (``1``/``0``), :meth:`state_info`, the counters."""
        out = {
            "latched": "1" if self.latched else "0",
            "on_arrival": "1" if self.on_arrival else "0",
        }
        out.update(self.state_info())
        out.update(self.counters.as_info())
        out["following_instance"] = self.instance
        out["commands_from_retired"] = str(self.from_retired)
        return out
