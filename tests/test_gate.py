"""The generic safety gate with a command type that is not the vehicle's.

Unit tests drive :class:`damn.gate.SafetyGate` synchronously (no bus) with a toy
pan/tilt *position* command whose safe command holds the last position sent, and
a recording sink. The last tests run a :class:`damn.gate.GatedBridge` for a
pan-tilt head (:class:`PanTiltCommand` in, :class:`HeadState` out) on the memory
transport with a manual clock.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import logging
import math
from collections.abc import AsyncIterator
from dataclasses import dataclass, field, replace
from typing import Any, ClassVar

import msgspec
import pytest

from damn import GatedBridge, GatePolicy, SafetyGate
from damn.bus import Bus
from damn.clock import NS, ManualClock
from damn.gate import BridgeCounters, CommandDriver, GateCounters
from damn.messages import Codec, EStop, HeadState, PanTiltCommand
from damn.node import make_node, serve
from damn.testing import wait_all_idle
from damn.topics import Topics
from damn.transport import MemoryNetwork, MemoryTransport

RATE = 20.0
PERIOD = 1.0 / RATE
PERIOD_NS = int(PERIOD * NS)
START = 1_000 * NS


# =========================================================================== a toy command type


@dataclass(frozen=True)
class Aim:
    """Where a toy camera head should point (rad)."""

    pan: float
    tilt: float
    source: str = "cam"
    instance: str = ""


class AimPolicy(GatePolicy[Aim]):
    """Finite values; the safe command holds the last position; pan/tilt clipped to
    their ranges and slewed at most ``slew`` rad/s per axis (None: unlimited)."""

    def __init__(self, *, max_pan: float = 1.0, max_tilt: float = 0.5, slew: float | None = None):
        self.max_pan, self.max_tilt, self.slew = max_pan, max_tilt, slew

    def check_command(self, cmd: Aim) -> bool:
        return math.isfinite(cmd.pan) and math.isfinite(cmd.tilt)

    def safe_command(self, last: Aim | None) -> Aim:
        return last if last is not None else Aim(0.0, 0.0, source="gate")

    def limit_command(self, prev: Aim, target: Aim, dt: float) -> Aim:
        pan = min(max(target.pan, -self.max_pan), self.max_pan)
        tilt = min(max(target.tilt, -self.max_tilt), self.max_tilt)
        if self.slew is not None:
            step = self.slew * dt
            pan = prev.pan + min(max(pan - prev.pan, -step), step)
            tilt = prev.tilt + min(max(tilt - prev.tilt, -step), step)
        return replace(target, pan=pan, tilt=tilt)

    def command_info(self, cmd: Aim) -> dict[str, str]:
        return {"pan": f"{cmd.pan:.6g}", "tilt": f"{cmd.tilt:.6g}"}


class Toy:
    """A gate over :class:`Aim`, its clock (ns) and the sends its sink received."""

    def __init__(self, policy: AimPolicy | None = None, **params: Any) -> None:
        self.now = START
        self.sends: list[tuple[int, Aim]] = []
        params.setdefault("deadline_s", 0.5)
        params.setdefault("period_s", PERIOD)
        self.gate = SafetyGate(
            policy or AimPolicy(),
            lambda cmd, now_ns: self.sends.append((now_ns, cmd)),
            name="toy",
            **params,
        )
        self.gate.open(self.now)

    def advance(self, dt: float) -> None:
        self.now += int(dt * NS)

    def aim(self, pan: float, tilt: float = 0.0) -> bool:
        return self.gate.submit(Aim(pan, tilt, source="arb"), self.now)

    def tick(self, n: int = 1) -> None:
        """Advance one period and run one cycle, ``n`` times."""
        for _ in range(n):
            self.advance(PERIOD)
            self.gate.cycle(self.now)

    def estop(self, engaged: bool) -> None:
        self.gate.on_estop(EStop(engaged=engaged, source="op", stamp_ns=0, reason="t"), self.now)

    @property
    def last(self) -> tuple[float, float]:
        cmd = self.sends[-1][1]
        return cmd.pan, cmd.tilt

    @property
    def mode(self) -> str:
        return self.gate.state.mode


# =========================================================================== unit: the pure gate


def test_watchdog_holds_after_the_deadline_and_keeps_sending_every_cycle() -> None:
    g = Toy(AimPolicy(slew=0.5), deadline_s=0.5)
    assert g.aim(1.0)
    g.tick()
    assert g.mode == "driving"
    assert g.last[0] == pytest.approx(0.5 * PERIOD)
    assert g.last[1] == 0
    # 0.5 s = 10 periods after arrival the command is still fresh: still slewing ...
    g.tick(9)
    assert g.last[0] == pytest.approx(10 * 0.5 * PERIOD)
    held = g.last
    n = len(g.sends)
    # ... one period later it is stale: the head holds where it is
    g.tick()
    assert g.mode == "watchdog_stop"
    assert g.gate.state.reason.startswith("no command for")
    assert g.last == held
    # and the hold is sent on every cycle from then on, without creeping on
    g.tick(30)
    assert len(g.sends) == n + 31
    assert all((c.pan, c.tilt) == held for _, c in g.sends[n:])
    assert g.gate.counters.stops_by_watchdog == 1
    # a fresh command resumes
    assert g.aim(-1.0)
    g.tick()
    assert g.mode == "driving"
    assert g.last[0] == pytest.approx(held[0] - 0.5 * PERIOD)
    g.tick(20)
    assert g.mode == "watchdog_stop"
    assert g.gate.counters.stops_by_watchdog == 2


def test_fixed_cycle_sends_exactly_one_command_per_cycle() -> None:
    g = Toy()
    for _ in range(25):
        g.aim(0.3)
        g.aim(0.2)  # only the newest counts
        g.tick()
    assert len(g.sends) == 25
    assert g.gate.counters.sends == 25
    assert all(c.pan == 0.2 for _, c in g.sends)
    assert [t for t, _ in g.sends] == [START + (i + 1) * PERIOD_NS for i in range(25)]
    assert g.gate.counters.forwards == 0
    assert g.gate.counters.commands == 50


def test_estop_latch_holds_through_fresh_commands_until_release() -> None:
    g = Toy()
    g.aim(0.4, 0.1)
    g.tick()
    assert g.last == (0.4, 0.1)
    n = len(g.sends)
    g.estop(True)
    # the hold goes out at once, not at the next cycle
    assert len(g.sends) == n + 1
    assert g.last == (0.4, 0.1)
    assert g.mode == "estop"
    assert g.gate.latched
    assert g.gate.state.estop_source == "op"
    assert g.gate.state.reason == "e-stop by op: t"
    for _ in range(20):  # fresh commands do not release it, nor move the head
        assert not g.aim(-0.8, -0.3)
        g.tick()
        assert g.last == (0.4, 0.1)
        assert g.mode == "estop"
    g.estop(True)  # a second engage is no new latch, and sends nothing extra
    assert g.gate.counters.estop_latched == 1
    assert len(g.sends) == n + 21
    assert g.gate.counters.discarded_while_estop == 20
    g.estop(False)
    assert g.mode == "idle"
    assert not g.gate.latched
    assert g.gate.state.reason == "e-stop released by op"
    g.aim(-0.8, -0.3)
    g.tick()
    assert g.mode == "driving"
    assert g.last == (-0.8, -0.3)
    assert g.gate.counters.estop_released == 1


def test_release_does_not_resume_with_a_stale_command() -> None:
    g = Toy()
    g.tick()
    assert g.aim(0.9)  # fresh, not yet sent
    g.estop(True)
    g.advance(0.1)
    g.estop(False)  # well within the deadline of that command
    g.tick(5)
    assert g.mode == "idle"
    assert all(c.pan == 0.0 for _, c in g.sends)
    assert g.gate.forward(g.now) is False  # nothing to follow either
    assert g.aim(0.9)  # only a command that arrives after the release moves it
    g.tick()
    assert g.last[0] == 0.9


def test_start_estopped_needs_a_release_and_sends_only_once_open() -> None:
    sends: list[Aim] = []
    gate = SafetyGate(
        AimPolicy(),
        lambda cmd, _now: sends.append(cmd),
        deadline_s=0.5,
        period_s=PERIOD,
        start_estopped=True,
        name="toy",
    )
    assert gate.latched
    assert gate.state.mode == "estop"
    assert (gate.state.reason, gate.state.estop_source) == ("started e-stopped", "toy")
    gate.on_estop(EStop(engaged=False, source="op", stamp_ns=0), START)
    gate.on_estop(EStop(engaged=True, source="op", stamp_ns=0), START)
    assert sends == []  # not open yet: nothing goes to the sink
    gate.open(START)
    assert gate.state.since_ns == START
    assert gate.submit(Aim(0.5, 0.0), START) is False
    gate.cycle(START + PERIOD_NS)
    assert [c.pan for c in sends] == [0.0]
    gate.on_estop(EStop(engaged=False, source="op", stamp_ns=0), START + PERIOD_NS)
    assert gate.submit(Aim(0.5, 0.0), START + PERIOD_NS)
    gate.cycle(START + 2 * PERIOD_NS)
    assert sends[-1].pan == 0.5
    gate.close(START + 3 * PERIOD_NS)  # a last hold, then nothing more
    assert sends[-1].pan == 0.5
    assert len(sends) == 3
    assert (gate.state.mode, gate.state.reason, gate.live) == ("idle", "shutdown", False)
    gate.close(START + 4 * PERIOD_NS)
    assert len(sends) == 3


def test_limits_clip_to_the_envelope() -> None:
    g = Toy(AimPolicy(max_pan=1.0, max_tilt=0.5))
    g.aim(5.0, -2.0)
    g.tick()
    assert g.last == (1.0, -0.5)
    g.aim(-0.7, 0.2)  # inside: passed as is
    g.tick()
    assert g.last == (-0.7, 0.2)


def test_rate_limits_step_one_period_per_cycle_in_fixed_rate_mode() -> None:
    g = Toy(AimPolicy(slew=2.0), deadline_s=10.0)
    g.aim(1.0, -0.5)
    for i in range(20):
        # late or early cycles: one period's step each (the cycle is the only sender)
        g.advance(3 * PERIOD if i % 2 else PERIOD / 2)
        g.gate.cycle(g.now)
    pans = [c.pan for _, c in g.sends]
    tilts = [c.tilt for _, c in g.sends]
    assert all(b - a == pytest.approx(2.0 * PERIOD) for a, b in itertools.pairwise(pans[:9]))
    assert pans[0] == pytest.approx(2.0 * PERIOD)
    assert pans[-1] == pytest.approx(1.0)
    assert tilts[4] == pytest.approx(-0.5)
    assert tilts[3] == pytest.approx(-0.4)
    assert min(b - a for a, b in itertools.pairwise(pans)) >= 0


def test_on_arrival_rate_limits_follow_the_time_elapsed_since_the_previous_send() -> None:
    g = Toy(AimPolicy(slew=2.0), deadline_s=10.0, on_arrival=True)
    g.gate.cycle(g.now)  # the first cycle, at open
    for _ in range(8):  # four commands per period, each forwarded
        for _ in range(4):
            g.advance(PERIOD / 4)
            assert g.aim(1.0)
            assert g.gate.forward(g.now)
    pans = [c.pan for _, c in g.sends]
    steps = [b - a for a, b in itertools.pairwise(pans)]
    assert all(s == pytest.approx(2.0 * PERIOD / 4) for s in steps)
    assert pans[-1] == pytest.approx(2.0 * 8 * PERIOD)  # per second as at the fixed rate
    # a long gap allows at most one period's step
    before = g.last[0]
    g.advance(5 * PERIOD)
    g.aim(1.0)
    g.gate.forward(g.now)
    assert g.last[0] - before == pytest.approx(2.0 * PERIOD)
    # and a send right after another moves by nothing
    g.aim(1.0)
    g.gate.forward(g.now)
    assert g.last[0] - before == pytest.approx(2.0 * PERIOD)


def test_on_arrival_sends_each_accepted_command_at_once_and_the_cycle_keeps_the_watchdog() -> None:
    g = Toy(deadline_s=0.5, on_arrival=True)
    # no cycle: sent as it arrives
    assert g.aim(0.3, 0.1)
    assert g.gate.forward(g.now)
    assert g.sends == [(START, Aim(0.3, 0.1, source="arb"))]
    assert g.mode == "driving"
    assert g.gate.counters.forwards == 1
    g.tick()  # the cycle still runs and repeats it
    assert len(g.sends) == 2
    assert g.last == (0.3, 0.1)
    g.tick(10)  # the watchdog on the cycle
    assert g.mode == "watchdog_stop"
    assert g.gate.forward(g.now) is False
    g.estop(True)
    n = len(g.sends)
    # not while latched
    assert not g.aim(-0.3)
    assert g.gate.forward(g.now) is False
    assert len(g.sends) == n
    assert g.gate.counters.forwards == 1
    g.estop(False)
    assert g.aim(-0.3)
    assert g.gate.forward(g.now)
    assert g.last == (-0.3, 0.0)
    assert g.gate.counters.forwards == 2
    assert g.gate.counters.sends == len(g.sends)


def test_malformed_command_is_refused_counted_and_never_moves_nor_feeds_the_watchdog() -> None:
    g = Toy(deadline_s=0.5)
    for bad in (Aim(math.nan, 0.0), Aim(0.0, math.inf), Aim(-math.inf, math.nan)):
        assert g.gate.submit(bad, g.now) is False
    assert g.gate.counters.rejected == 3
    assert g.gate.counters.commands == 0
    assert g.sends == []  # refusing sends nothing
    g.tick()
    assert g.mode == "idle"
    assert g.last == (0.0, 0.0)
    assert g.aim(0.5)
    g.tick()
    assert g.last == (0.5, 0.0)
    for _ in range(12):  # a stream of garbage is no command: the watchdog trips
        assert g.gate.submit(Aim(math.nan, 0.2), g.now) is False
        g.tick()
    assert g.mode == "watchdog_stop"
    assert g.last == (0.5, 0.0)
    assert all(math.isfinite(c.pan) and math.isfinite(c.tilt) for _, c in g.sends)
    assert g.gate.counters.rejected == 15


def test_a_non_finite_limited_command_is_never_passed_on() -> None:
    class Broken(AimPolicy):
        def limit_command(self, prev: Aim, target: Aim, dt: float) -> Aim:
            return Aim(math.nan, target.tilt)

    g = Toy(Broken())
    g.aim(0.5, 0.2)
    g.tick()
    assert g.sends[-1][1] == Aim(0.0, 0.0, source="gate")  # safe_command(None)


def test_accept_command_can_refuse_more_than_non_finite_values() -> None:
    class Fresh(AimPolicy):
        def accept_command(self, cmd: Aim, now_ns: int) -> bool:
            return self.check_command(cmd) and cmd.source != "old"

    g = Toy(Fresh())
    assert g.gate.submit(Aim(0.5, 0.0, source="old"), g.now) is False
    g.tick()
    assert g.last == (0.0, 0.0)
    assert g.gate.counters.rejected == 1


def test_modes_are_logged_and_reported(caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.INFO, logger="damn.gate")
    g = Toy(deadline_s=0.2)
    g.aim(0.25, -0.125)
    g.tick()
    g.tick(5)
    g.estop(True)
    assert [(r.levelname, r.getMessage()) for r in caplog.records] == [
        ("INFO", "mode idle -> driving (following arb)"),
        ("WARNING", "mode driving -> watchdog_stop (no command for 0.250 s)"),
        ("WARNING", "mode watchdog_stop -> estop (e-stop by op: t)"),
    ]
    info = g.gate.info()
    assert list(info)[:8] == [
        "latched",
        "on_arrival",
        "mode",
        "mode_since_ns",
        "mode_reason",
        "pan",
        "tilt",
        "estop_source",
    ]
    assert info["pan"] == "0.25"
    assert info["tilt"] == "-0.125"
    assert info["latched"] == "1"
    assert info["mode_since_ns"] == str(g.now)
    assert set(info) - set(list(info)[:8]) == set(GateCounters().as_info()) | {
        "following_instance",
        "commands_from_retired",
    }
    assert info["sends"] == "7"
    assert info["stops_by_watchdog"] == "1"


def test_gate_refuses_bad_timing() -> None:
    for deadline_s, period_s in ((0.0, 0.05), (math.nan, 0.05), (0.5, -1.0), (0.5, math.inf)):
        with pytest.raises(ValueError, match="must be > 0"):
            SafetyGate(AimPolicy(), lambda c, n: None, deadline_s=deadline_s, period_s=period_s)


# =========================================================================== a pan-tilt bridge

T = Topics("t")


@dataclass
class HeadDriver:
    """Records every command sent; hands out queued head states."""

    sends: list[tuple[int, float, float]] = field(default_factory=list)
    states: list[HeadState] = field(default_factory=list)
    fail: bool = False
    opened: bool = False
    closed: bool = False

    async def open(self, bridge: Any) -> None:
        self.opened = True

    def send(self, command: PanTiltCommand, now_ns: int) -> None:
        if self.fail:
            raise RuntimeError("link down")
        self.sends.append((now_ns, command.pan, command.tilt))

    def poll_state(self) -> HeadState | None:
        return self.states.pop(0) if self.states else None

    async def close(self) -> None:
        self.closed = True

    def info(self) -> dict[str, str]:
        return {"sent": str(len(self.sends))}


class HeadBridge(GatedBridge[PanTiltCommand, HeadState, CommandDriver[PanTiltCommand, HeadState]]):
    """A pan-tilt bridge written on the generic base: hold position when unsafe."""

    command_kind: ClassVar[str] = "head"
    state_kind: ClassVar[str] = "head"
    drivers: ClassVar[dict[str, str]] = {"rec": "tests.test_gate:HeadDriver"}

    def __init__(
        self,
        name: str,
        *,
        ns: str | None = None,
        driver: Any = "rec",
        max_pan: float = 1.0,
        **params: Any,
    ) -> None:
        own = {k: params.pop(k) for k in ("rate_hz", "deadline_s", "on_arrival") if k in params}
        super().__init__(
            name,
            ns=ns,
            command_type=PanTiltCommand,
            state_type=HeadState,
            command="head",
            state_name="head",
            **own,
        )
        self.max_pan = max_pan
        self.driver_name, self.driver = self.make_driver(driver, params)

    def check_command(self, cmd: PanTiltCommand) -> bool:
        return math.isfinite(cmd.pan) and math.isfinite(cmd.tilt)

    def safe_command(self, last: PanTiltCommand | None) -> PanTiltCommand:
        if last is not None:
            return last
        return PanTiltCommand(source=self.name, seq=0, stamp_ns=0, pan=0.0, tilt=0.0)

    def limit_command(
        self, prev: PanTiltCommand, target: PanTiltCommand, dt: float
    ) -> PanTiltCommand:
        return msgspec.structs.replace(
            target, pan=min(max(target.pan, -self.max_pan), self.max_pan)
        )

    def command_info(self, cmd: PanTiltCommand) -> dict[str, str]:
        return {"pan": f"{cmd.pan:.6g}", "tilt": f"{cmd.tilt:.6g}"}

    def send_command(self, cmd: PanTiltCommand, now_ns: int) -> None:
        self.driver.send(cmd, now_ns)


class HeadRig:
    def __init__(self, estop_held: bool, **params: Any) -> None:
        self.net = MemoryNetwork()
        self.clock = ManualClock(start_ns=START)
        self.driver = HeadDriver()
        self.bridge = HeadBridge("h", ns="t", driver=self.driver, rate_hz=RATE, **params)
        self.estop_held = estop_held
        self.seq = 0

    async def start(self) -> None:
        self.bt = MemoryTransport(self.net)
        self.tt = MemoryTransport(self.net)
        self.bus = Bus(self.tt)
        if self.estop_held:  # the supervisor's memory of an engaged e-stop
            codec: Codec[EStop] = Codec(EStop)
            held = codec.encode(EStop(engaged=True, source="sup", stamp_ns=0, reason="r"))
            self.tt.queryable(T.estop_state, lambda _k, _p: held)
        self.head_pub = self.bus.publisher(T.cmd("head"), PanTiltCommand)
        self.estop_pub = self.bus.publisher(T.estop, EStop)
        self.states = self.bus.subscribe(T.state("head"), HeadState)
        self.task = asyncio.get_running_loop().create_task(
            serve(self.bridge, self.bt, clock=self.clock)
        )
        await self.settle()

    async def settle(self) -> None:
        await wait_all_idle()  # every delivery made, every woken task run

    async def tick(self, n: int = 1) -> None:
        for _ in range(n):
            self.clock.advance(PERIOD)
            await self.settle()

    async def aim(self, pan: float, tilt: float) -> None:
        self.seq += 1
        self.head_pub.publish(
            PanTiltCommand(
                source="cam", seq=self.seq, stamp_ns=self.clock.now_ns(), pan=pan, tilt=tilt
            )
        )
        await self.settle()

    async def estop(self, engaged: bool) -> None:
        self.estop_pub.publish(EStop(engaged=engaged, source="op", stamp_ns=0))
        await self.settle()

    async def stop(self) -> None:
        self.task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await self.task
        self.bt.close()
        self.tt.close()


@contextlib.asynccontextmanager
async def head_rig(estop_held: bool = False, **params: Any) -> AsyncIterator[HeadRig]:
    r = HeadRig(estop_held, **params)
    await r.start()
    try:
        yield r
    finally:
        await r.stop()


async def test_head_bridge_follows_forwards_on_arrival_and_republishes_state() -> None:
    async with head_rig(on_arrival=True, deadline_s=0.5) as r:
        assert r.driver.opened
        assert [s[1:] for s in r.driver.sends] == [(0.0, 0.0)]
        await r.aim(2.0, 0.3)  # no tick: forwarded as it arrives, pan clipped
        assert r.driver.sends[-1][1:] == (1.0, 0.3)
        assert r.bridge.counters.forwards == 1
        st = HeadState(stamp_ns=5, pan=0.9, tilt=0.3)
        r.driver.states += [st, HeadState(stamp_ns=6, pan=math.nan, tilt=0.0)]
        await r.tick(2)
        _, got = await asyncio.wait_for(r.states.recv(), 1.0)
        assert got == st
        assert r.bridge.counters.states == 1
        assert r.bridge.counters.bad_states == 1
        await r.tick(10)
        assert r.bridge.gate.state.mode == "watchdog_stop"
        assert r.driver.sends[-1][1:] == (1.0, 0.3)  # holds its position
        info = r.bridge.info()
        assert info["driver"] == "HeadDriver"
        assert info["on_arrival"] == "1"
        assert (info["pan"], info["tilt"], info["driver.sent"]) == (
            "1",
            "0.3",
            str(len(r.driver.sends)),
        )
        assert isinstance(r.bridge.counters, BridgeCounters)
    assert r.driver.closed
    assert r.driver.sends[-1][1:] == (1.0, 0.3)
    assert r.bridge.gate.state.reason == "shutdown"


async def test_head_bridge_starts_latched_when_the_estop_is_held() -> None:
    async with head_rig(estop_held=True) as r:
        assert r.bridge.latched
        assert r.bridge.gate.state.reason == "e-stop by sup: r"
        await r.aim(0.5, 0.1)
        await r.tick(3)
        assert all(s[1:] == (0.0, 0.0) for s in r.driver.sends)
        assert r.bridge.counters.discarded_while_estop == 1
        await r.estop(False)
        await r.aim(0.5, 0.1)
        await r.tick()
        assert r.driver.sends[-1][1:] == (0.5, 0.1)
        assert not r.bridge.latched


async def test_head_bridge_counts_driver_errors_and_keeps_cycling() -> None:
    async with head_rig() as r:
        r.driver.fail = True
        await r.aim(0.5, 0.1)
        await r.tick(3)
        assert r.bridge.counters.driver_errors == 3
        assert r.bridge.counters.sends == 4
        r.driver.fail = False
        await r.tick()
        assert r.driver.sends[-1][1:] == (0.5, 0.1)


def test_head_bridge_driver_selection() -> None:
    b = make_node("tests.test_gate:HeadBridge", "h", {"driver": "rec"})
    assert isinstance(b, HeadBridge)
    assert isinstance(b.driver, HeadDriver)
    assert b.driver_name == "rec"
    with pytest.raises(ValueError, match="unknown driver"):
        HeadBridge("h", driver="nope")
    with pytest.raises(TypeError, match="given with a driver object"):
        HeadBridge("h", driver=HeadDriver(), fail=True)
    with pytest.raises(ValueError, match="rate_hz must be > 0"):
        HeadBridge("h", rate_hz=0)


def test_the_gate_follows_the_newest_sending_process() -> None:
    """An arbiter swap: two processes publish commands; the gate follows the newer one
    from its first accepted command and ignores the older one while that is fresh."""
    g = Toy(deadline_s=0.5)
    old = Aim(0.1, 0.0, instance="host:1")
    new = Aim(-0.1, 0.0, instance="host:2")
    assert g.gate.submit(old, g.now)
    g.advance(0.05)
    assert g.gate.submit(new, g.now)
    assert g.gate.instance == "host:2"
    g.advance(0.05)
    assert not g.gate.submit(old, g.now)
    assert g.gate.from_retired == 1
    assert g.gate.latest == new
    g.advance(1.0)  # the newer one went silent past the deadline: the older counts again
    assert g.gate.submit(old, g.now)
    assert g.gate.instance == "host:1"
