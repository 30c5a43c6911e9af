"""The pan-tilt bridge: its limits and loss policies, then real processes over Zenoh.

The integration tests run ``bridges.pantilt:PanTiltBridge`` (driver ``sim``) and
``bridges.drivers.head_sim:FakeHead`` as processes on loopback and check what
the head (the actuator) was commanded on ``hw/head/cmd``.
"""

from __future__ import annotations

import asyncio
import itertools
import math
from pathlib import Path
from typing import Any

import pytest
from bridges.pantilt import DRIVERS, PanTiltBridge

from damn.messages import Codec, EStop, HeadState, NodeStatus, PanTiltCommand
from damn.pantilt import HeadLimits
from damn.topics import Topics

from .conftest import wait_for
from .harness import Collector, open_cluster


class NullDriver:
    async def open(self, bridge: Any) -> None: ...

    def send(self, command: PanTiltCommand, now_ns: int) -> None: ...

    def poll_state(self) -> HeadState | None:
        return None

    async def close(self) -> None: ...


def cmd(pan: float, tilt: float, seq: int = 1) -> PanTiltCommand:
    return PanTiltCommand(source="regard", seq=seq, stamp_ns=0, pan=pan, tilt=tilt)


def bridge(**params: Any) -> PanTiltBridge:
    return PanTiltBridge("head_bridge", driver=NullDriver(), **params)


# =========================================================================== the policy


def test_limits_clip_and_rate_limit_each_axis() -> None:
    b = bridge(pan_min=-1.0, pan_max=1.0, tilt_min=0.0, tilt_max=0.8, pan_rate_max=1.0)
    out = b.limit_command(cmd(0.0, 0.0), cmd(3.0, -2.0), 0.1)
    assert (out.pan, out.tilt) == pytest.approx((0.1, 0.0))  # pan 1 rad/s x 0.1 s; tilt clipped
    out = b.limit_command(cmd(0.95, 0.0), cmd(3.0, 5.0), 0.1)
    assert out.pan == pytest.approx(1.0)  # clipped to pan_max before the step
    assert out.tilt == pytest.approx(math.radians(60.0) * 0.1)


def test_hold_keeps_the_last_command_and_park_goes_to_the_park_position() -> None:
    hold = bridge()
    last = cmd(0.4, 0.2)
    assert hold.safe_command(last) == last
    park = bridge(on_loss="park", park_pan=0.1, park_tilt=0.5)
    safe = park.safe_command(last)
    assert (safe.pan, safe.tilt) == (0.1, 0.5)
    assert park.safe_command(None) == safe


def test_non_finite_commands_are_refused() -> None:
    b = bridge()
    assert not b.gate.submit(cmd(math.nan, 0.0), 0)
    assert not b.gate.submit(cmd(0.0, math.inf), 0)
    assert b.counters.rejected == 2
    assert b.gate.latest is None


@pytest.mark.parametrize(
    ("params", "field"),
    [
        ({"on_loss": "drop"}, "on_loss"),
        ({"pan_min": 1.0, "pan_max": -1.0}, "pan_min"),
        ({"tilt_rate_max": -1.0}, "tilt_rate_max"),
        ({"park_pan": math.nan}, "park"),
        ({"driver": "nope"}, "unknown driver"),
    ],
)
def test_bad_configuration_names_the_field(params: dict[str, Any], field: str) -> None:
    with pytest.raises(ValueError, match=field):
        PanTiltBridge("head_bridge", **({"driver": NullDriver()} | params))


def test_every_registered_driver_resolves() -> None:
    import importlib

    for name, entry in DRIVERS.items():
        module, _, cls = entry.partition(":")
        assert callable(getattr(importlib.import_module(module), cls)), name


def test_head_limits_reject_unordered_bounds() -> None:
    with pytest.raises(ValueError, match="tilt_min"):
        HeadLimits(tilt_min=1.0, tilt_max=0.0)


# =========================================================================== over Zenoh

STATUS: Codec[NodeStatus] = Codec(NodeStatus)


async def info_of(transport: Any, name: str = "head_bridge") -> dict[str, str]:
    replies = await transport.query(Topics("test").node("bridge", name), timeout=2)
    return STATUS.decode(replies[0][1]).info if replies else {}


async def aim_forever(bus: Any, key: str, pan: float, tilt: float) -> None:
    pub = bus.publisher(key, PanTiltCommand)
    seq = 0
    while True:
        seq += 1
        pub.publish(PanTiltCommand(source="regard", seq=seq, stamp_ns=0, pan=pan, tilt=tilt))
        await asyncio.sleep(0.05)


async def _start(c: Any, **params: Any) -> tuple[Collector, Collector]:
    assert c.bus is not None
    hw = Collector(c.bus, c.topics.hw("head", "cmd"), PanTiltCommand)
    states = Collector(c.bus, c.topics.state("head"), HeadState)
    c.node("bridges.drivers.head_sim:FakeHead", "hw", pan_rate=4.0, tilt_rate=4.0)
    c.node("bridges.pantilt:PanTiltBridge", "head_bridge", driver="sim", **params)
    await states.wait(lambda s: True, what="the head's first state")
    return hw, states


@pytest.mark.integration
async def test_the_head_follows_commands_within_rate_limits_and_holds_on_loss(
    port: int, tmp_path: Path
) -> None:
    async with open_cluster(port, tmp_path) as c:
        hw, states = await _start(c, pan_rate_max=1.0, tilt_rate_max=0.5, deadline_s=0.5)
        aim = asyncio.create_task(aim_forever(c.bus, c.topics.cmd("regard"), 0.8, 0.4))
        try:
            await states.wait(
                lambda s: abs(s.pan - 0.8) < 1e-3 and abs(s.tilt - 0.4) < 1e-3,
                what="the head at (0.8, 0.4)",
            )
        finally:
            aim.cancel()
        sent = hw.messages
        # Every command the head got moved at most one period's worth of the rate limits.
        steps = [(b.pan - a.pan, b.tilt - a.tilt) for a, b in itertools.pairwise(sent)]
        assert max(abs(p) for p, _ in steps) <= 1.0 / 20 + 1e-9
        assert max(abs(t) for _, t in steps) <= 0.5 / 20 + 1e-9
        # Command loss: the watchdog holds the head where it was.
        n = len(hw.items)
        await wait_for(lambda: len(hw.items) >= n + 30, what="commands after the loss")
        assert all((m.pan, m.tilt) == pytest.approx((0.8, 0.4)) for m in hw.messages[n:])
        info = await info_of(c.transport)
        assert info["mode"] == "watchdog_stop"
        assert int(info["stops_by_watchdog"]) == 1


@pytest.mark.integration
async def test_park_on_loss_and_estop_latch(port: int, tmp_path: Path) -> None:
    async with open_cluster(port, tmp_path) as c:
        assert c.bus is not None
        hw, states = await _start(
            c, on_loss="park", park_pan=0.0, park_tilt=0.3, deadline_s=0.5, pan_rate_max=None
        )
        aim = asyncio.create_task(aim_forever(c.bus, c.topics.cmd("regard"), -1.2, 0.1))
        try:
            await states.wait(lambda s: abs(s.pan + 1.2) < 1e-3, what="the head at pan -1.2")
        finally:
            aim.cancel()
        await hw.wait(lambda m: (m.pan, m.tilt) == (0.0, 0.3), what="parked after the loss")
        await states.wait(lambda s: abs(s.pan) < 1e-3, what="the head back at park")
        # An e-stop latches: commands that arrive while latched never move the head.
        c.bus.publisher(c.topics.estop, EStop).publish(
            EStop(engaged=True, source="test", stamp_ns=0, reason="pan-tilt test")
        )
        await wait_for_info(c, lambda i: i.get("mode") == "estop", "e-stop latched")
        aim = asyncio.create_task(aim_forever(c.bus, c.topics.cmd("regard"), 1.0, 0.2))
        try:
            await wait_for_info(
                c, lambda i: int(i.get("discarded_while_estop", 0)) >= 5, "discarded commands"
            )
            n = len(hw.items)
            await wait_for(lambda: len(hw.items) >= n + 10, what="commands while latched")
            assert all((m.pan, m.tilt) == (0.0, 0.3) for m in hw.messages[n:])
            c.bus.publisher(c.topics.estop, EStop).publish(
                EStop(engaged=False, source="test", stamp_ns=0, reason="released")
            )
            await states.wait(lambda s: abs(s.pan - 1.0) < 1e-3, what="moving after release")
        finally:
            aim.cancel()


async def wait_for_info(c: Any, cond: Any, what: str, timeout: float = 15.0) -> dict[str, str]:
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout
    while True:
        info = await info_of(c.transport)
        if info and cond(info):
            return info
        if loop.time() > end:
            raise AssertionError(f"timed out waiting for {what}; last info {info}")
        await asyncio.sleep(0.05)


@pytest.mark.integration
async def test_malformed_commands_never_move_the_head(port: int, tmp_path: Path) -> None:
    async with open_cluster(port, tmp_path) as c:
        assert c.bus is not None
        assert c.transport is not None
        hw, states = await _start(c, deadline_s=0.5)
        key = c.topics.cmd("regard")
        nan = PanTiltCommand(source="regard", seq=1, stamp_ns=0, pan=math.nan, tilt=0.0)
        encoded = Codec(PanTiltCommand).encode(nan)
        raw = c.transport.publisher(key)
        for i in range(20):
            raw.put(encoded if i % 2 else b"\xc1garbage")
            await asyncio.sleep(0.01)
        loop = asyncio.get_running_loop()
        end = loop.time() + 15
        while True:
            replies = await c.transport.query(
                Topics("test").node("bridge", "head_bridge"), timeout=2
            )
            stats = STATUS.decode(replies[0][1]).stats if replies else {}
            if (
                stats.get("decode_errors.nonfinite", 0)
                and len(stats)
                and any(
                    k.startswith("decode_errors.") and k != "decode_errors.nonfinite" for k in stats
                )
            ):
                break
            assert loop.time() < end, f"bad commands not counted: {stats}"
            await asyncio.sleep(0.05)
        n = len(hw.items)
        await wait_for(lambda: len(hw.items) >= n + 5, what="more commands")
        assert all(math.isfinite(m.pan) and (m.pan, m.tilt) == (0.0, 0.3) for m in hw.messages)
        assert all(abs(s.pan) < 1e-9 for s in states.messages)


# =========================================================================== device drivers


def _device(name: str, tcp: int, udp: int) -> tuple[list[str], dict[str, Any]]:
    """The emulator's command line and the bridge's driver parameters for one protocol."""
    if name == "flir-ptu":
        return ["-m", "bridges.emulators.flir_ptu", "--tcp-port", str(tcp), "--banner"], {
            "link": f"tcp:127.0.0.1:{tcp}"
        }
    if name == "pelco-d":
        return ["-m", "bridges.emulators.pelco_d", "--udp-port", str(udp)], {
            "link": f"udp:127.0.0.1:{udp}"
        }
    if name == "visca":
        return ["-m", "bridges.emulators.visca", "--udp-port", str(udp)], {
            "link": f"udp:127.0.0.1:{udp}"
        }
    return ["-m", "bridges.emulators.mavlink_gimbal", "--udp-port", str(udp)], {
        "link": f"udp:127.0.0.1:{udp}"
    }


@pytest.mark.integration
@pytest.mark.parametrize("driver", ["flir-ptu", "pelco-d", "visca", "mavlink-gimbal"])
async def test_each_device_driver_aims_its_emulated_head_through_the_bridge(
    driver: str, port: int, tmp_path: Path
) -> None:
    """The bridge process with a real device driver, its emulator as another process:
    commands in on ``cmd/regard``, the measured angles back on ``state/head``; when the
    device dies, the head's state says so."""
    from .conftest import free_port
    from .harness import free_udp_port

    async with open_cluster(port, tmp_path) as c:
        assert c.bus is not None
        args, params = _device(driver, free_port(), free_udp_port())
        emu = c.spawn("emulator", args)
        await wait_for(lambda: "127.0.0.1" in emu.output(), what=f"{driver} emulator up")
        states = Collector(c.bus, c.topics.state("head"), HeadState)
        c.node("bridges.pantilt:PanTiltBridge", "head_bridge", driver=driver, **params)
        await states.wait(lambda s: True, timeout=30, what=f"{driver}: first head state")
        aim = asyncio.create_task(aim_forever(c.bus, c.topics.cmd("regard"), 0.5, 0.15))
        try:
            got = await states.wait(
                lambda s: abs(s.pan - 0.5) < 0.01 and abs(s.tilt - 0.15) < 0.01,
                timeout=30,
                what=f"{driver}: the head at pan 0.5 (left), tilt 0.15 (down)",
            )
            assert got.fault == ""
            c.kill(emu)
            c.reap(emu)
            dead = await states.wait(lambda s: s.fault != "", timeout=30, what="a fault")
            assert math.isfinite(dead.pan)
            assert math.isfinite(dead.tilt)
        finally:
            aim.cancel()
        info = await info_of(c.transport)
        assert info["driver.fault"] != "", info  # the bridge's status names the device's fault
