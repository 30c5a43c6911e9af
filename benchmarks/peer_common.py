"""The chain's application logic, free of any middleware, for the peer implementations.

The ROS 2 (:mod:`benchmarks.peer_ros`) and dora-rs (:mod:`benchmarks.peer_dora`) chains
are thin adapters around these classes, so that only the runtime and the middleware
differ from damn's chain (:mod:`benchmarks.chain`): the same vote arrays and wire bytes
(damn's msgspec messages), the same fusion cores, the same bridge limits and watchdog,
the same recorder lines, the same measurement window. Payloads in and out are ``bytes``.
"""

from __future__ import annotations

import math
import os
import random
import socket
import time
from collections.abc import Callable, Iterable, Iterator
from typing import Any

from benchmarks import ROOT, cpu_seconds
from benchmarks.chain import (
    ARBITER_RATE_HZ,
    BG_RATE_HZ,
    BG_WIDTH,
    BINS,
    INTERVAL_S,
    LEVELS,
    MAX_CURVATURE,
    PROBE,
    PROBE_WIDTH,
    SPEED,
    SPEED_BEHAVIOR,
    Change,
    Cmd,
    Decoder,
    arbiter_on_arrival,
    background_names,
    bridge_on_arrival,
    bridge_params,
    expected_curvatures,
    probe_level,
    turn_config,
    window_result,
)

MIN_INTERVAL_NS = 2_000_000  # on arrival: at most one cycle per 2 ms, as damn's arbiter
VOTE_RATE_HZ = BG_RATE_HZ


def peer_env(drop: tuple[str, ...], **extra: str) -> dict[str, str]:
    """This environment without damn's and the peer's own variables, plus ``extra``."""
    env = {
        k: v
        for k, v in os.environ.items()
        if not (k.startswith((*drop, "DAMN_")) or k == "VIRTUAL_ENV")
    }
    env.update(PYTHONUNBUFFERED="1", PYTHONPATH=str(ROOT), **extra)
    return env


def turn_sources(n: int) -> list[str]:
    return [PROBE, *background_names(n)]


class VoteSender:
    """Encodes one behavior's votes as damn's wire messages (header, seq, stamp)."""

    def __init__(self, name: str) -> None:
        from damn.messages import Codec, Pose2D, SpeedVotes, TurnVotes, space_spec
        from damn.spaces import curvature_space

        self.name = name
        self.instance = f"{socket.gethostname()}:{os.getpid()}"
        self.origin = Pose2D(x=0.0, y=0.0, theta=0.0)
        self.space = curvature_space(BINS, MAX_CURVATURE)
        self.spec = space_spec(self.space)
        self.turn_codec: Codec[TurnVotes] = Codec(TurnVotes)
        self.speed_codec: Codec[SpeedVotes] = Codec(SpeedVotes)
        self.seq = 0

    def _header(self) -> Any:
        from damn.messages import VoteHeader

        self.seq += 1
        return VoteHeader(
            source=self.name,
            seq=self.seq,
            stamp_ns=time.time_ns(),
            pose=self.origin,
            instance=self.instance,
        )

    def turn(self, votes: Any) -> bytes:
        import numpy as np

        from damn.messages import TurnVotes, pack_f32

        a = np.clip(np.asarray(votes, dtype=np.float64), -1.0, 1.0)  # as TurnBehavior does
        return self.turn_codec.encode(
            TurnVotes(header=self._header(), space=self.spec, votes=pack_f32(a))
        )

    def speed(self) -> bytes:
        from damn.messages import SpeedVotes

        return self.speed_codec.encode(SpeedVotes(header=self._header(), max_speed=SPEED))

    def bump(self, desired: float) -> Any:
        from damn.spaces import bump

        return bump(self.space, desired, BG_WIDTH)


class ProbeSchedule:
    """The probe's votes and random intervals (:class:`benchmarks.chain.Probe`)."""

    def __init__(self, sender: VoteSender, seed: int) -> None:
        from damn.spaces import bump

        self.sender = sender
        self.shapes = [bump(sender.space, v, PROBE_WIDTH) for v in LEVELS]
        self.rng = random.Random(seed)
        self.k = 0

    def interval(self) -> float:
        return self.rng.uniform(*INTERVAL_S)

    def next_vote(self) -> bytes:
        data = self.sender.turn(self.shapes[self.k % len(self.shapes)])
        self.k += 1
        return data


class ArbiterLogic:
    """The drive arbiter of :class:`damn.arbiter.ArbiterNode` without its runtime.

    Keeps the newest raw vote per source, decodes only those per cycle, fuses with
    damn's pure cores and returns what ``ArbiterNode`` publishes, as ``(output, bytes)``
    with outputs ``cmd_turn``, ``cmd_speed``, ``report_turn``, ``report_speed`` and
    ``drive``. On arrival it cycles at most every 2 ms, with a 50 Hz fallback.
    """

    OUTPUTS = ("cmd_turn", "cmd_speed", "report_turn", "report_speed", "drive")

    def __init__(self, n: int, mode: str, clock: Callable[[], int] = time.time_ns) -> None:
        """``clock``: the time in ns (wall time in the peers; a test's own in unit tests)."""
        from damn.arbiter import ArbiterConfig, SpeedCore, TurnCore
        from damn.messages import (
            ArbiterReport,
            Codec,
            DriveCommand,
            SpeedCommand,
            SpeedVotes,
            TurnCommand,
            TurnVotes,
        )

        self.cores: list[Any] = [
            TurnCore("turn", ArbiterConfig(**turn_config(n))),
            SpeedCore("speed", ArbiterConfig.model_validate({"max_speed": 2.0})),
        ]
        self.vote_codecs: list[Any] = [Codec(TurnVotes), Codec(SpeedVotes)]
        self.pending: list[dict[str, bytes]] = [{}, {}]
        self.sources = [turn_sources(n), [SPEED_BEHAVIOR]]
        self.on_arrival = arbiter_on_arrival(mode)
        self.period_ns = int(1e9 / ARBITER_RATE_HZ)
        self.last_ns = 0
        self.cycles = 0
        self.tc: Codec[TurnCommand] = Codec(TurnCommand)
        self.sc: Codec[SpeedCommand] = Codec(SpeedCommand)
        self.rc: Codec[ArbiterReport] = Codec(ArbiterReport)
        self.dc: Codec[DriveCommand] = Codec(DriveCommand)
        self._types = (TurnCommand, SpeedCommand, DriveCommand)
        self.clock = clock

    def offer(self, core: int, source: str, data: bytes) -> float | None:
        """Keep a vote; on arrival, the delay (s) before the next cycle (0: now), else None."""
        self.pending[core][source] = data
        if not self.on_arrival:
            return None
        gap = self.clock() - self.last_ns
        return 0.0 if gap >= MIN_INTERVAL_NS else (MIN_INTERVAL_NS - gap) / 1e9

    def tick_due(self) -> bool:
        """On the fixed-rate timer: cycle (always in rate mode; on arrival, if idle)."""
        return not self.on_arrival or self.clock() - self.last_ns >= self.period_ns

    def cycle(self) -> Iterator[tuple[str, bytes]]:
        """Ingest and decide; yields the commands, then the reports (encoded as the
        caller publishes them, so the commands go out first, as in ``ArbiterNode``)."""
        turn_cmd, speed_cmd, drive_cmd = self._types
        now = self.clock()
        self.last_ns = now
        for i, core in enumerate(self.cores):
            for data in self.pending[i].values():
                core.offer(self.vote_codecs[i].decode(data), now)
            self.pending[i].clear()
        now = self.clock()
        self.cycles += 1
        results = [core.cycle(now, None) for core in self.cores]
        k, v = (r.command for r in results)
        if k is not None:
            yield (
                "cmd_turn",
                self.tc.encode(
                    turn_cmd(source="turn", seq=self.cores[0].seq, stamp_ns=now, curvature=k)
                ),
            )
        if v is not None:
            yield (
                "cmd_speed",
                self.sc.encode(
                    speed_cmd(source="speed", seq=self.cores[1].seq, stamp_ns=now, speed=v)
                ),
            )
        if k is not None:
            drive = drive_cmd(
                source="drive",
                seq=self.cycles,
                stamp_ns=now,
                curvature=k,
                speed=v if v is not None else 0.0,
            )
            yield "drive", self.dc.encode(drive)
        for core, result in zip(self.cores, results, strict=True):
            yield f"report_{core.name}", self.rc.encode(result.report)


class BridgeLogic:
    """The vehicle bridge's control cycle (watchdog, limits) with the sim driver's output.

    With ``mode`` ``forward`` (the bridge on arrival) :meth:`on_drive` also returns the
    command to write at once, rate-limited over the time since the previous write.
    """

    def __init__(self, mode: str = "rate") -> None:
        from damn.bridge import Limits
        from damn.messages import Codec, DriveCommand

        p = bridge_params(mode)
        self.on_arrival = bridge_on_arrival(mode)
        self.limits = Limits(
            max_speed=p["max_speed"],
            max_curvature=p["max_curvature"],
            max_accel=p["max_accel"],
            max_curvature_rate=p["max_curvature_rate"],
        )
        self.deadline_ns = int(p["deadline_s"] * 1e9)
        self.period = 1.0 / p["rate_hz"]
        self.codec: Codec[DriveCommand] = Codec(DriveCommand)
        self._drive = DriveCommand
        self.cmd: Any = None
        self.arrival = 0
        self.k = 0.0
        self.v = 0.0
        self.seq = 0
        self.sent_ns: int | None = None

    def on_drive(self, data: bytes) -> bytes | None:
        """Keep a command; on arrival, the write to make now (None: none)."""
        cmd = self.codec.decode(data)
        if math.isfinite(cmd.curvature) and math.isfinite(cmd.speed):
            self.cmd, self.arrival = cmd, time.time_ns()
            if self.on_arrival:
                return self._write(self._limited(cmd, self.arrival), self.arrival)
        return None

    def _limited(self, cmd: Any, now: int) -> tuple[float, float]:
        dt = self.period
        if self.on_arrival and self.sent_ns is not None:
            dt = min(self.period, max(0.0, (now - self.sent_ns) / 1e9))
        return self.limits.step((self.k, self.v), self.limits.clip(cmd.curvature, cmd.speed), dt)

    def cycle(self) -> bytes:
        now = time.time_ns()
        cmd = self.cmd
        if cmd is not None and now - self.arrival <= self.deadline_ns:
            k, v = self._limited(cmd, now)
        else:
            k, v = self.k, 0.0  # the watchdog: no fresh command, stop
        return self._write((k, v), now)

    def _write(self, kv: tuple[float, float], now: int) -> bytes:
        k, v = kv
        self.k, self.v, self.sent_ns = k, v, now
        self.seq += 1
        out = self._drive(source="bridge", seq=self.seq, stamp_ns=now, curvature=k, speed=v)
        return self.codec.encode(out)


class RecorderLogic:
    """One text line per actuator command (``a``), drive command (``d``), probe vote (``p``)."""

    def __init__(self) -> None:
        from damn.messages import Codec, DriveCommand, TurnVotes

        self.dc: Codec[DriveCommand] = Codec(DriveCommand)
        self.vc: Codec[TurnVotes] = Codec(TurnVotes)

    def command(self, tag: str, data: bytes) -> str:
        now = time.time_ns()
        c = self.dc.decode(data)
        return f"{tag} {c.stamp_ns} {now} {c.curvature!r} {c.speed!r}\n"

    def probe(self, data: bytes) -> str:
        v = self.vc.decode(data)
        return f"p {v.header.stamp_ns} {probe_level(v.votes)}\n"


class Feed:
    """The recorder's lines, parsed: actuator and drive commands, probe changes."""

    def __init__(self) -> None:
        self.act: list[tuple[int, int, float, float]] = []
        self.drive: list[tuple[int, int, float, float]] = []
        self.probe: list[Change] = []

    def line(self, raw: bytes) -> None:
        parts = raw.split()
        if not parts:
            return
        if parts[0] in (b"a", b"d") and len(parts) == 5:
            item = (int(parts[1]), int(parts[2]), float(parts[3]), float(parts[4]))
            (self.act if parts[0] == b"a" else self.drive).append(item)
        elif parts[0] == b"p" and len(parts) == 3:
            self.probe.append((int(parts[1]), int(parts[2])))


def measure_window(
    feed: Feed,
    n: int,
    mode: str,
    window_s: float,
    procs: Callable[[], dict[str, list[int]]],
    alive: Callable[[], bool],
    what: str,
    settle_timeout_s: float = 60.0,
) -> dict[str, Any]:
    """Wait until the recorder sees fused commands of two levels, drive commands and
    probe votes (discovery may match its subscriptions one by one), then measure one
    window as damn's chain does.

    ``procs`` gives the pids of each process group (arbiter, bridge, behaviors,
    recorder) for CPU; ``alive`` tells whether the chain is still running.
    """
    decoder = Decoder(expected_curvatures(n))

    def decode(items: Iterable[tuple[int, int, float, float]]) -> list[Cmd]:
        return sorted((s, r, decoder.level(k)) for s, r, k, _v in items)

    mark, mark_drive, mark_probe = len(feed.act), len(feed.drive), len(feed.probe)
    end = time.monotonic() + settle_timeout_s
    while True:
        recent = decode(feed.act[mark:][-40:])
        levels = {c[2] for c in recent if c[2] >= 0}
        if (
            len(recent) >= 20
            and len(levels) >= 2
            and len(feed.drive) > mark_drive + 5
            and len(feed.probe) > mark_probe + 2  # the recorder hears the probe too
        ):
            break
        if time.monotonic() > end or not alive():
            raise RuntimeError(f"{what}: no fused commands (N={n}, {mode})")
        time.sleep(0.02)
    time.sleep(0.3)
    groups = procs()
    cpu0 = {k: sum(cpu_seconds(p) for p in v) for k, v in groups.items()}
    i_act, i_drive, i_probe = len(feed.act), len(feed.drive), len(feed.probe)
    w0 = time.time_ns()
    time.sleep(window_s)
    w1 = time.time_ns()
    cpu1 = {k: sum(cpu_seconds(p) for p in v) for k, v in groups.items()}
    time.sleep(0.4)
    act = decode(feed.act[max(0, i_act - 50) :])
    drive = decode(feed.drive[max(0, i_drive - 50) :])
    probe: list[Change] = sorted(feed.probe[max(0, i_probe - 5) :])
    result = window_result(probe, drive, act, w0, w1, n=n, mode=mode, cpu=(cpu0, cpu1, groups))
    result.pop("samples_actuator_ms", None)
    return result


def run_role(
    prog: str,
    argv: list[str] | None,
    behavior: Callable[[str, str, float, int], None],
    arbiter: Callable[[int, str], None],
    bridge: Callable[[str], None],
    recorder: Callable[[], None],
) -> None:
    """The command line of a peer's child process: parse it and run the role."""
    import argparse

    from benchmarks.chain import MODES

    ap = argparse.ArgumentParser(prog=prog)
    ap.add_argument("role", choices=["behavior", "arbiter", "bridge", "recorder"])
    ap.add_argument("--name", default="")
    ap.add_argument("--kind", choices=["probe", "bump", "speed"], default="bump")
    ap.add_argument("--desired", type=float, default=0.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--n", type=int, default=1)
    ap.add_argument("--mode", choices=MODES, default="rate")
    a = ap.parse_args(argv)
    if a.role == "behavior":
        behavior(a.name, a.kind, a.desired, a.seed)
    elif a.role == "arbiter":
        arbiter(a.n, a.mode)
    elif a.role == "bridge":
        bridge(a.mode)
    else:
        recorder()
