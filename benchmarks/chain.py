"""The vote-to-actuator chain: N behavior processes -> drive arbiter -> vehicle bridge -> actuator.

Every piece runs as deployed (``python -m damn run ENTRY --name NAME --params JSON``,
loopback Zenoh, multicast scouting off; this process is the hub, a router):

- N turn-behavior processes: one ``probe`` (:class:`Probe`, below) and N - 1
  background ``behaviors.scripted:Bump`` processes (fixed Gaussian bumps spread over
  the curvature space, 10 Hz), plus one ``behaviors.scripted:FixedSpeed`` process for
  the speed core (1.0 m/s);
- one drive arbiter (``damn.arbiter:ArbiterNode``, kind ``drive``, 51 bins), either
  fixed-rate (``rate_hz`` 50) or on arrival (``on_arrival`` true, ``min_interval_s``
  2 ms, ``rate_hz`` 50 as the fallback cycle);
- one vehicle bridge (``bridges.vehicle:VehicleBridge``, driver ``sim``, 100 Hz control
  cycle, rate limits off so each command passes unchanged) that writes DriveCommand on
  ``hw/vehicle/cmd``;
- this process, subscribed to ``hw/vehicle/cmd`` in place of the actuator.

**Attributing a command to a vote (the marker).** The probe changes its desired
curvature at random instants (uniform 50-100 ms apart, so no phase lock with the 50 Hz
arbiter or the 100 Hz bridge), cycling through four levels, and publishes one vote per
change; the vote's own ``header.stamp_ns`` is the change's time. The background votes
never change and the probe's weight is N - 1 (half of the total), so the fused
curvature is one of four values, one per probe level. This process computes those
four values in advance with the arbiter's own :class:`~damn.arbiter.TurnCore` fed the
same float32 votes, and decodes every command's curvature back to a level (commands
that match no level are counted as ``unknown``). It also subscribes to the probe's
votes (to learn each change's stamp and level) and to the arbiter's ``cmd/drive``.
For change k (stamp t_k, level j_k) the answer is the first command stamped >= t_k
whose level is j_k; if the level of change k + 1 shows first (stamped >= t_(k+1)),
change k never reached that stage: a ``miss``. Levels cycle with period 4, so the
levels of changes k - 1, k and k + 1 are all different and the decoding is
unambiguous. Only public damn API and the wire messages are used.

Latencies per change, all from the vote's stamp (one clock: every process is on this
machine): to the arbiter's DriveCommand stamp (``arbiter``), to the bridge's actuator
DriveCommand stamp (``actuator``: the write, the headline figure) and to that command's
arrival here (``received``). The bridge only writes on its own 100 Hz cycle, so up to
10 ms of the ``actuator`` figure is the bridge's sampling, in either arbiter mode.

**The floor.** Measured in the same run, next to damn's chain and through the same
hub: the physics of the chain without damn, two raw zenoh-python hops and one fusion.
A raw probe process publishes a payload of the size of the probe's encoded vote (its
stamp and the float32 votes inside) at the same random instants; a raw relay process
(callback -> ``queue.SimpleQueue`` -> a thread, as in ``benchmarks.bus_hop``: Zenoh is
never called inside a Zenoh callback) runs one :func:`damn.fusion.fuse` of the
arbiter's size (N votes x 51 bins) on it and publishes a payload of the size of an
encoded DriveCommand (real-time priority, as damn's commands); a raw receiver process
(the bridge's place) stamps each arrival. The floor's latency, vote stamp -> arrival
at the receiver, is the counterpart of ``actuator`` (vote stamp -> the bridge's write).

Behavior processes are started once and added as N grows (1 -> 10 -> 50); the arbiter
is restarted for every (N, mode). CPU per process group comes from ``/proc``.
"""

from __future__ import annotations

import bisect
import contextlib
import json
import os
import random
import signal
import struct
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from benchmarks import Children, Scale, children, cpu_seconds, emit, free_port, latency_stats
from damn.behavior import TurnBehavior
from damn.spaces import bump

NS = "chain"
BINS = 51
MAX_CURVATURE = 0.125
LEVELS = (-0.075, -0.025, 0.025, 0.075)  # probe levels, on bin centres (bins are 0.005 apart)
PROBE_WIDTH = 0.02
BG_WIDTH = 0.055
BG_RATE_HZ = 10.0
ARBITER_RATE_HZ = 50.0
BRIDGE_RATE_HZ = 100.0
SPEED = 1.0
INTERVAL_S = (0.05, 0.10)
MODES = ("rate", "arrival", "forward")
MODE_TITLES = {
    "rate": "50 Hz",
    "arrival": "on arrival",
    "forward": "on arrival, bridge on arrival",
}
"""``rate``: arbiter at 50 Hz, bridge at 100 Hz; ``arrival``: the arbiter cycles on
arrival (50 Hz fallback), the bridge at 100 Hz; ``forward``: both on arrival (the
bridge also sends each command as it arrives; its 100 Hz cycle keeps the watchdog)."""


def arbiter_on_arrival(mode: str) -> bool:
    return mode != "rate"


def bridge_on_arrival(mode: str) -> bool:
    return mode == "forward"


FLOOR_NS = (1,)
"""The N at which the floor (two raw hops and one fusion) is measured."""
FLOOR_TARGET = 2.0
"""Target: vote -> actuator p50, both on arrival, N = 1, at most this times the floor."""

PROBE = "probe"
SPEED_BEHAVIOR = "speed_limit"


@dataclass(frozen=True)
class ChainScale:
    ns: tuple[int, ...]  # numbers of turn-behavior processes (the probe included)
    window_s: float  # measurement window of one (N, mode)


CHAIN_SCALES: dict[str, ChainScale] = {
    "full": ChainScale((1, 10, 50), 10.0),
    "quick": ChainScale((1, 10), 2.0),
    "tiny": ChainScale((1, 2), 1.0),
}


# --------------------------------------------------------------------------- the probe


class Probe(TurnBehavior):
    """A turn behavior that changes its desired curvature at random instants.

    Each vote is a narrow bump around the next of ``levels`` (cycling); one vote is
    published per change, ``interval_s`` (uniform between the two bounds) apart.
    """

    def __init__(
        self,
        name: str,
        *,
        levels: list[float] | tuple[float, ...] = LEVELS,
        width: float = PROBE_WIDTH,
        interval_s: list[float] | tuple[float, float] = INTERVAL_S,
        seed: int = 0,
        **kwargs: Any,
    ) -> None:
        super().__init__(name, **kwargs)
        self.levels = [float(v) for v in levels]
        if len(self.levels) < 3:
            raise ValueError("the probe needs at least 3 levels (unambiguous decoding)")
        self._shapes = [bump(self.space, v, width) for v in self.levels]
        self.lo, self.hi = float(interval_s[0]), float(interval_s[1])
        self._rng = random.Random(seed)
        self.changes = 0

    def vote(self, inputs: Any) -> NDArray[np.float64]:
        shape = self._shapes[self.changes % len(self._shapes)]
        self.changes += 1
        return shape

    async def run(self) -> None:
        while True:
            await self.clock.sleep(self._rng.uniform(self.lo, self.hi))
            self.step()


# --------------------------------------------------------------------------- the set-up


def background_desired(i: int) -> float:
    """Desired curvature of background behavior ``i`` (1-based), spread over +-0.1."""
    return round(-0.1 + 0.2 * ((i * 0.6180339887) % 1.0), 4)


def background_names(n: int) -> list[str]:
    return [f"bg{i:02d}" for i in range(1, n)]


def turn_config(n: int) -> dict[str, Any]:
    return {
        "bins": BINS,
        "max_curvature": MAX_CURVATURE,
        "default_weight": 1.0,
        "weights": {PROBE: float(max(1, n - 1))},
    }


def arbiter_params(n: int, mode: str) -> dict[str, Any]:
    return {
        "kind": "drive",
        "rate_hz": ARBITER_RATE_HZ,
        "on_arrival": arbiter_on_arrival(mode),
        "min_interval_s": 0.002,
        "turn": turn_config(n),
        "speed": {"max_speed": 2.0},
    }


def bridge_params(mode: str = "rate") -> dict[str, Any]:
    return {
        "driver": "sim",
        "on_arrival": bridge_on_arrival(mode),
        "rate_hz": BRIDGE_RATE_HZ,
        "deadline_s": 0.5,
        "max_curvature": 1.0,
        "max_speed": 2.0,
        "max_accel": None,
        "max_curvature_rate": None,
    }


def expected_curvatures(n: int) -> list[float]:
    """The fused curvature for each probe level, as the arbiter computes it."""
    from damn.arbiter import ArbiterConfig, TurnCore
    from damn.messages import Pose2D, TurnVotes, VoteHeader, pack_f32

    cfg = ArbiterConfig(**turn_config(n))
    out = []
    for level in LEVELS:
        core = TurnCore("turn", cfg)
        now = time.time_ns()
        votes = [(PROBE, bump(core.space, level, PROBE_WIDTH))]
        votes += [
            (name, bump(core.space, background_desired(i), BG_WIDTH))
            for i, name in enumerate(background_names(n), start=1)
        ]
        for name, v in votes:
            core.offer(
                TurnVotes(
                    header=VoteHeader(
                        source=name, seq=1, stamp_ns=now, pose=Pose2D(x=0.0, y=0.0, theta=0.0)
                    ),
                    space=core.spec,
                    votes=pack_f32(v),
                ),
                now,
            )
        result = core.cycle(now, None)
        assert result.command is not None
        out.append(float(result.command))
    gaps = [abs(a - b) for i, a in enumerate(out) for b in out[i + 1 :]]
    if min(gaps) < 1e-3:
        raise RuntimeError(f"probe levels are not distinguishable after fusion: {out}")
    return out


class Decoder:
    """Curvature -> probe level index (-1: none), for one N."""

    def __init__(self, expected: list[float]) -> None:
        self.expected = expected
        gaps = [abs(a - b) for i, a in enumerate(expected) for b in expected[i + 1 :]]
        self.tol = min(1e-6, min(gaps) / 4)

    def level(self, curvature: float) -> int:
        for j, c in enumerate(self.expected):
            if abs(curvature - c) <= self.tol:
                return j
        return -1


def probe_level(votes: bytes) -> int:
    """The level a probe vote is for (its peak bin, nearest level)."""
    from damn.messages import unpack_f32
    from damn.spaces import curvature_space

    v = unpack_f32(votes)
    peak = float(curvature_space(BINS, MAX_CURVATURE).values[int(np.argmax(v))])
    return int(np.argmin([abs(peak - lv) for lv in LEVELS]))


# --------------------------------------------------------------------------- attribution


Change = tuple[int, int]  # (vote stamp ns, level)
Cmd = tuple[int, int, int]  # (command stamp ns, arrival here ns, level)


def attribute(changes: list[Change], cmds: list[Cmd]) -> list[Cmd | None]:
    """For each change but the last, the first command that reflects it (None: a miss).

    ``changes`` and ``cmds`` are sorted by stamp.
    """
    stamps = [c[0] for c in cmds]
    out: list[Cmd | None] = []
    for k in range(len(changes) - 1):
        t, level = changes[k]
        t_next, level_next = changes[k + 1]
        hit: Cmd | None = None
        for i in range(bisect.bisect_left(stamps, t), len(cmds)):
            c = cmds[i]
            if c[2] == level:
                hit = c
                break
            if c[2] == level_next and c[0] >= t_next:
                break  # the next change showed first: this one never did
        out.append(hit)
    return out


def stage_stats(samples_ns: list[int]) -> dict[str, float]:
    if not samples_ns:
        return {"n": 0}
    s = latency_stats(samples_ns)  # µs
    return {
        (k[:-3] + "_ms" if k.endswith("_us") else k): (v / 1e3 if k.endswith("_us") else v)
        for k, v in s.items()
    }


def window_result(
    probe: list[Any],
    drive: list[Any],
    act: list[Any],
    w0: int,
    w1: int,
    *,
    n: int,
    mode: str,
    cpu: tuple[dict[str, float], dict[str, float], Any],
) -> dict[str, Any]:
    """:func:`evaluate` plus the rates, unknown commands and CPU of one window
    ``[w0, w1)`` (ns); ``cpu`` is (CPU seconds at w0, at w1, process names).
    Shared by this chain and its peers so both report the same figures."""
    cpu0, cpu1, procs = cpu
    result = evaluate(probe, drive, act, w0, w1)
    span = (w1 - w0) / 1e9
    in_window = [c for c in drive if w0 <= c[0] < w1]
    act_in = [c for c in act if w0 <= c[0] < w1]
    result.update(
        {
            "n_behaviors": n,
            "mode": mode,
            "window_s": span,
            "arbiter_cycles_per_s": len(in_window) / span,
            "actuator_writes_per_s": len(act_in) / span,
            "unknown_drive": sum(1 for c in in_window if c[2] < 0),
            "unknown_actuator": sum(1 for c in act_in if c[2] < 0),
            "cpu_cores": {k: (cpu1[k] - cpu0[k]) / span for k in procs},
        }
    )
    return result


def evaluate(
    changes: list[Change], drive: list[Cmd], act: list[Cmd], w0: int, w1: int
) -> dict[str, Any]:
    """Latency figures for the changes stamped inside the window [w0, w1)."""
    first = bisect.bisect_left([c[0] for c in changes], w0)
    chosen = changes[first:]
    at_arbiter = attribute(chosen, drive)
    at_actuator = attribute(chosen, act)
    arb_ns: list[int] = []
    act_ns: list[int] = []
    recv_ns: list[int] = []
    bridge_ns: list[int] = []
    counted = 0
    for k, (t, _level) in enumerate(chosen[:-1]):
        if t >= w1:
            break
        counted += 1
        a, b = at_arbiter[k], at_actuator[k]
        if a is not None:
            arb_ns.append(a[0] - t)
        if b is not None:
            act_ns.append(b[0] - t)
            recv_ns.append(b[1] - t)
            if a is not None:
                bridge_ns.append(b[0] - a[0])
    return {
        "changes": counted,
        "missed_arbiter": counted - len(arb_ns),
        "missed_actuator": counted - len(act_ns),
        "arbiter": stage_stats(arb_ns),
        "actuator": stage_stats(act_ns),
        "received": stage_stats(recv_ns),
        "bridge_stage": stage_stats(bridge_ns),
        "samples_actuator_ms": [x / 1e6 for x in act_ns],
    }


# --------------------------------------------------------------------------- recording


class Recorder:
    """The hub session (a router): timestamps everything this benchmark listens to.

    Callbacks run on Zenoh threads and only append ``(arrival ns, payload)`` to lists
    (``list.append`` is atomic); decoding happens later on the main thread.
    """

    def __init__(self, port: int, ns: str = NS) -> None:
        import zenoh

        from damn.settings import ZenohSettings
        from damn.topics import Topics
        from damn.transport.zenoh_session import make_config

        self.topics = Topics(ns)
        self.session = zenoh.open(make_config(ZenohSettings.loopback(port, hub=True)))
        self.act: list[tuple[int, bytes]] = []
        self.drive: list[tuple[int, bytes]] = []
        self.probe: list[tuple[int, bytes]] = []
        self.voters: set[str] = set()
        now = time.time_ns

        def keep(into: list[tuple[int, bytes]]) -> Any:
            return lambda s: into.append((now(), s.payload.to_bytes()))

        def voter(s: Any) -> None:
            self.voters.add(str(s.key_expr).rsplit("/", 1)[-1])

        t = self.topics
        self._subs = [
            self.session.declare_subscriber(t.hw("vehicle", "cmd"), keep(self.act)),
            self.session.declare_subscriber(t.cmd("drive"), keep(self.drive)),
            self.session.declare_subscriber(t.votes("turn", PROBE), keep(self.probe)),
        ]
        self._voters: Any = self.session.declare_subscriber(f"{t.prefix}/votes/*/*", voter)

    def listen(self, key: str) -> Any:
        """Subscribe to ``key`` too, timestamping into a throw-away list (the caller
        undeclares the returned subscriber)."""
        sink: list[tuple[int, bytes]] = []
        now = time.time_ns
        return self.session.declare_subscriber(
            key, lambda s: sink.append((now(), s.payload.to_bytes()))
        )

    def stop_watching_voters(self) -> None:
        if self._voters is not None:
            self._voters.undeclare()
            self._voters = None

    def close(self) -> None:
        self.stop_watching_voters()
        for s in self._subs:
            s.undeclare()
        self.session.close()


def decode_cmds(raw: list[tuple[int, bytes]], decoder: Decoder) -> list[Cmd]:
    from damn.messages import Codec, DriveCommand

    codec: Codec[DriveCommand] = Codec(DriveCommand)
    out = []
    for arrived, data in raw:
        cmd = codec.decode(data)
        out.append((cmd.stamp_ns, arrived, decoder.level(cmd.curvature)))
    out.sort()
    return out


def decode_probe(raw: list[tuple[int, bytes]]) -> list[Change]:
    from damn.messages import Codec, TurnVotes

    codec: Codec[TurnVotes] = Codec(TurnVotes)
    out = []
    for _arrived, data in raw:
        v = codec.decode(data)
        out.append((v.header.stamp_ns, probe_level(v.votes)))
    out.sort()
    return out


# --------------------------------------------------------------------------- the floor

FLOOR_VOTE = f"{NS}/floor/vote"
FLOOR_CMD = f"{NS}/floor/cmd"
_STAMP = struct.Struct("<q")
_CMD = struct.Struct("<qd")


def _probe_vote_size() -> int:
    """Bytes of the damn probe's encoded vote (the floor's payloads have this size)."""
    from damn.messages import Pose2D, SpaceSpec, TurnVotes, VoteHeader, encode, pack_f32

    msg = TurnVotes(
        header=VoteHeader(
            source=PROBE, seq=1, stamp_ns=time.time_ns(), pose=Pose2D(x=0.0, y=0.0, theta=0.0)
        ),
        space=SpaceSpec(kind="curvature", lo=-MAX_CURVATURE, hi=MAX_CURVATURE, n=BINS),
        votes=pack_f32(np.zeros(BINS)),
    )
    return len(encode(msg))


def _drive_command_size() -> int:
    from damn.messages import DriveCommand, encode

    cmd = DriveCommand(
        source="drive",
        seq=1,
        stamp_ns=time.time_ns(),
        curvature=0.0125,
        speed=1.0,
        instance="host:12345",
    )
    return len(encode(cmd))


def _floor_session(port: int) -> Any:
    import zenoh

    from damn.settings import ZenohSettings
    from damn.transport.zenoh_session import make_config

    return zenoh.open(make_config(ZenohSettings.loopback(port)))


def _until_stdin_closes() -> None:
    sys.stdout.write("ready\n")
    sys.stdout.flush()
    sys.stdin.buffer.read()


def floor_probe(port: int, seed: int) -> None:
    """Publish a vote-sized payload (stamp, then the float32 votes) at the probe's
    random instants, cycling through the probe's levels, until stdin closes."""
    import zenoh

    from damn.spaces import curvature_space

    session = _floor_session(port)
    pub = session.declare_publisher(FLOOR_VOTE, congestion_control=zenoh.CongestionControl.DROP)
    space = curvature_space(BINS, MAX_CURVATURE)
    size = _probe_vote_size()
    shapes = [bump(space, v, PROBE_WIDTH).astype("<f4").tobytes() for v in LEVELS]
    rng = random.Random(seed)
    stop = threading.Event()

    def loop() -> None:
        k = 0
        while not stop.wait(rng.uniform(*INTERVAL_S)):
            body = shapes[k % len(shapes)]
            k += 1
            pad = bytes(size - _STAMP.size - len(body))
            pub.put(_STAMP.pack(time.time_ns()) + body + pad)

    t = threading.Thread(target=loop, name="probe", daemon=True)
    t.start()
    _until_stdin_closes()
    stop.set()
    t.join(timeout=2)
    pub.undeclare()
    session.close()


def floor_relay(port: int, n: int) -> None:
    """Receive a vote, fuse it with n - 1 fixed ones (the arbiter's size), publish a
    DriveCommand-sized payload carrying the vote's stamp and the fused curvature."""
    import queue

    import zenoh

    from damn.fusion import fuse
    from damn.spaces import curvature_space

    session = _floor_session(port)
    pub = session.declare_publisher(
        FLOOR_CMD,
        congestion_control=zenoh.CongestionControl.DROP,
        priority=zenoh.Priority.REAL_TIME,
    )
    space = curvature_space(BINS, MAX_CURVATURE)
    background = np.array(
        [bump(space, background_desired(i), BG_WIDTH) for i in range(1, n)], dtype=np.float64
    ).reshape(n - 1, BINS)
    weights = np.array([float(max(1, n - 1))] + [1.0] * (n - 1))
    pad = bytes(max(0, _drive_command_size() - _CMD.size))
    q: queue.SimpleQueue[bytes | None] = queue.SimpleQueue()

    def relay() -> None:
        while (data := q.get()) is not None:
            (stamp,) = _STAMP.unpack_from(data, 0)
            votes = np.frombuffer(data, "<f4", count=BINS, offset=_STAMP.size)
            matrix = np.vstack([votes.astype(np.float64)[None, :], background])
            result = fuse(space, matrix, weights)
            pub.put(_CMD.pack(stamp, result.command) + pad)

    t = threading.Thread(target=relay, name="relay", daemon=True)
    t.start()
    sub = session.declare_subscriber(FLOOR_VOTE, lambda s: q.put(s.payload.to_bytes()))
    _until_stdin_closes()
    sub.undeclare()
    q.put(None)
    t.join(timeout=2)
    pub.undeclare()
    session.close()


def floor_recv(port: int) -> None:
    """Stamp every command's arrival; on stdin close, print [(vote stamp, arrival)]."""
    session = _floor_session(port)
    got: list[tuple[int, int]] = []
    now = time.time_ns

    def on_cmd(s: Any) -> None:
        got.append((_STAMP.unpack_from(s.payload.to_bytes(), 0)[0], now()))

    sub = session.declare_subscriber(FLOOR_CMD, on_cmd)
    _until_stdin_closes()
    sub.undeclare()
    session.close()
    emit({"samples": got})


def floor_main(argv: list[str] | None = None) -> None:
    import argparse

    ap = argparse.ArgumentParser(prog="python -m benchmarks.chain")
    ap.add_argument("role", choices=["floor-probe", "floor-relay", "floor-recv"])
    ap.add_argument("--port", type=int, required=True)
    ap.add_argument("--n", type=int, default=1)
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args(argv)
    if a.role == "floor-probe":
        floor_probe(a.port, a.seed)
    elif a.role == "floor-relay":
        floor_relay(a.port, a.n)
    else:
        floor_recv(a.port)


def measure_floor(
    kids: Children, port: int, n: int, window_s: float, hub: Any = None
) -> dict[str, Any]:
    """The floor for N behaviors: one window of raw probe -> relay (fuse) -> receiver.

    ``hub`` (the chain's :class:`Recorder`) also subscribes to the floor's vote and
    command, as it does to damn's probe votes, ``cmd/drive`` and ``hw/vehicle/cmd``,
    so the floor's publishers send to the same number of subscribers as damn's.
    """
    listening = [] if hub is None else [hub.listen(FLOOR_VOTE), hub.listen(FLOOR_CMD)]
    args = ["-m", "benchmarks.chain"]
    recv = kids.spawn(
        "chain-floor-recv", [*args, "floor-recv", "--port", str(port)], stdin_pipe=True
    )
    relay = kids.spawn(
        f"chain-floor-relay-{n}",
        [*args, "floor-relay", "--port", str(port), "--n", str(n)],
        stdin_pipe=True,
    )
    probe = kids.spawn(
        "chain-floor-probe", [*args, "floor-probe", "--port", str(port)], stdin_pipe=True
    )
    try:
        for p in (recv, relay, probe):
            kids.wait_ready(p)
        time.sleep(1.0)  # declarations propagate, the first samples warm up
        w0 = time.time_ns()
        time.sleep(window_s)
        w1 = time.time_ns()
        kids.stop(probe)
        time.sleep(0.3)
        got = kids.result(recv, timeout=30)["samples"]
    finally:
        for p in (probe, relay, recv):
            kids.stop(p)
        for sub in listening:
            sub.undeclare()
    lat = [arrival - stamp for stamp, arrival in got if w0 <= stamp < w1]
    return {"n_behaviors": n, "changes": len(lat), "actuator": stage_stats(lat)}


# --------------------------------------------------------------------------- orchestration


def _damn_run(entry: str, name: str, params: dict[str, Any]) -> list[str]:
    return ["-m", "damn", "run", entry, "--name", name, "--params", json.dumps(params)]


def _wait(cond: Any, timeout: float, what: str, procs: list[subprocess.Popen[bytes]]) -> None:
    end = time.monotonic() + timeout
    while not cond():
        for p in procs:
            if p.poll() is not None:
                raise RuntimeError(f"{p.args!r} exited with {p.returncode} while waiting: {what}")
        if time.monotonic() > end:
            raise RuntimeError(f"timed out after {timeout:.0f} s waiting: {what}")
        time.sleep(0.02)


def stop_all(kids: Children, procs: list[subprocess.Popen[bytes]], grace: float = 5.0) -> None:
    """SIGTERM every process first, then wait for each (SIGKILL after ``grace``), reap."""
    for p in procs:
        if p.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(p.pid, signal.SIGTERM)
    end = time.monotonic() + grace
    for p in procs:
        with contextlib.suppress(subprocess.TimeoutExpired):
            p.wait(timeout=max(0.05, end - time.monotonic()))
        kids.kill(p)


class Chain:
    """The processes of one chain run and the recorder."""

    def __init__(self, kids: Children, port: int) -> None:
        from damn.settings import ZenohSettings

        self.kids = kids
        self.port = port
        self.rec = Recorder(port)
        self.env = {
            "DAMN_ZENOH": ZenohSettings.loopback(port).to_env(),
            "DAMN_NS": NS,
            "DAMN_LOG": "WARNING",
        }
        self.behaviors: dict[str, subprocess.Popen[bytes]] = {}
        self.fixed: list[subprocess.Popen[bytes]] = []
        self.bridge_mode = False  # on arrival

    def _start_bridge(self, mode: str) -> subprocess.Popen[bytes]:
        self.bridge_mode = bridge_on_arrival(mode)
        return self._node(
            f"chain-bridge-{mode}", "bridges.vehicle:VehicleBridge", "bridge", bridge_params(mode)
        )

    def use_bridge(self, mode: str) -> None:
        """Restart the bridge if ``mode`` wants the other bridge setting."""
        if self.bridge_mode == bridge_on_arrival(mode):
            return
        self._stop(self.fixed[:1])
        mark = len(self.rec.act)
        self.fixed[0] = self._start_bridge(mode)
        _wait(lambda: len(self.rec.act) > mark, 30, "bridge commands", self.fixed)

    def start_fixed(self) -> None:
        """The bridge, the speed behavior and the probe."""
        self.fixed.append(self._start_bridge("rate"))
        self.fixed.append(
            self._node(
                "chain-speed",
                "behaviors.scripted:FixedSpeed",
                SPEED_BEHAVIOR,
                {"max_accepted": SPEED, "rate_hz": BG_RATE_HZ},
            )
        )
        self.behaviors[PROBE] = self._node(
            "chain-probe",
            "benchmarks.chain:Probe",
            PROBE,
            {"bins": BINS, "max_curvature": MAX_CURVATURE, "seed": 1},
        )
        self._wait_voters({PROBE, SPEED_BEHAVIOR})
        _wait(lambda: len(self.rec.act) > 0, 30, "bridge commands", self.fixed)

    def grow(self, n: int) -> None:
        """Start background behaviors until there are ``n`` turn behaviors."""
        for i, name in enumerate(background_names(n), start=1):
            if name in self.behaviors:
                continue
            params = {
                "bins": BINS,
                "max_curvature": MAX_CURVATURE,
                "desired": background_desired(i),
                "width": BG_WIDTH,
                "rate_hz": BG_RATE_HZ,
            }
            self.behaviors[name] = self._node(
                f"chain-{name}", "behaviors.scripted:Bump", name, params
            )
        self._wait_voters({PROBE, SPEED_BEHAVIOR, *background_names(n)})

    def _wait_voters(self, names: set[str]) -> None:
        _wait(
            lambda: names <= self.rec.voters,
            60,
            f"votes from {len(names)} behaviors",
            [*self.fixed, *self.behaviors.values()],
        )

    def measure(self, n: int, mode: str, window_s: float) -> dict[str, Any]:
        """One arbiter in ``mode`` over the current N behaviors; one window."""
        decoder = Decoder(expected_curvatures(n))
        self.use_bridge(mode)
        arb = self._node(
            f"chain-arbiter-{n}-{mode}",
            "damn.arbiter:ArbiterNode",
            "drive",
            arbiter_params(n, mode),
        )
        try:
            mark, mark_drive = len(self.rec.act), len(self.rec.drive)

            def flowing() -> bool:
                recent = decode_cmds(self.rec.act[mark:][-40:], decoder)
                levels = {c[2] for c in recent if c[2] >= 0}
                return (
                    len(recent) >= 20 and len(levels) >= 2 and len(self.rec.drive) > mark_drive + 5
                )

            _wait(flowing, 30, f"fused commands at the actuator (N={n}, {mode})", [arb])
            time.sleep(0.3)
            procs = self._cpu_procs(arb)
            cpu0 = {k: sum(cpu_seconds(p) for p in v) for k, v in procs.items()}
            i_act, i_drive, i_probe = len(self.rec.act), len(self.rec.drive), len(self.rec.probe)
            w0 = time.time_ns()
            time.sleep(window_s)
            w1 = time.time_ns()
            cpu1 = {k: sum(cpu_seconds(p) for p in v) for k, v in procs.items()}
            time.sleep(0.4)  # the last changes of the window reach the actuator
            act_raw = self.rec.act[max(0, i_act - 50) :]
            drive_raw = self.rec.drive[max(0, i_drive - 50) :]
            probe_raw = self.rec.probe[max(0, i_probe - 5) :]
        finally:
            self._stop([arb])
        act = decode_cmds(act_raw, decoder)
        drive = decode_cmds(drive_raw, decoder)
        result = window_result(
            decode_probe(probe_raw), drive, act, w0, w1, n=n, mode=mode, cpu=(cpu0, cpu1, procs)
        )
        result["expected_curvatures"] = decoder.expected
        return result

    def close(self) -> None:
        self._stop([*self.behaviors.values(), *self.fixed])
        self.rec.close()

    # One process per node; :class:`GroupChain` runs them as nodes of one process.

    def _node(self, label: str, entry: str, name: str, params: dict[str, Any]) -> Any:
        return self.kids.spawn(label, _damn_run(entry, name, params), env=self.env)

    def _stop(self, nodes: list[Any]) -> None:
        stop_all(self.kids, nodes)

    def _cpu_procs(self, arb: Any) -> dict[str, list[int]]:
        return {
            "arbiter": [arb.pid],
            "bridge": [self.fixed[0].pid],
            "behaviors": [p.pid for p in self.behaviors.values()] + [self.fixed[1].pid],
            "bench": [os.getpid()],
        }


class _GroupProcess:
    """The bench's ``python -m damn.group chain``: nodes started and stopped through its
    stdin, their ends read from its stdout (damn.group's protocol)."""

    def __init__(self, kids: Children, env: dict[str, str]) -> None:
        self.kids = kids
        self.proc = kids.spawn(
            "chain-group", ["-m", "damn.group", "chain"], env=env, stdin_pipe=True
        )
        self.exited: dict[str, int] = {}
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        from damn.group import EVENT

        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            text = line.decode(errors="replace")
            if text.startswith(EVENT):
                ev = json.loads(text[len(EVENT) :])
                if ev["event"] == "exited":
                    self.exited[ev["name"]] = int(ev["code"])

    def send(self, request: dict[str, Any]) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write((json.dumps(request) + "\n").encode())
        self.proc.stdin.flush()


class _Member:
    """A node of the group process, with the part of ``Popen`` the chain uses."""

    def __init__(self, group: _GroupProcess, name: str) -> None:
        self.group, self.name = group, name
        self.pid = group.proc.pid
        self.args = f"group node {name}"

    def poll(self) -> int | None:
        code = self.group.proc.poll()
        return code if code is not None else self.group.exited.get(self.name)

    @property
    def returncode(self) -> int | None:
        return self.poll()


class GroupChain(Chain):
    """The same chain with every damn node (probe, behaviors, arbiter, bridge) in one
    group process on one Zenoh session (issue #16); the recorder is this process."""

    def __init__(self, kids: Children, port: int) -> None:
        super().__init__(kids, port)
        self.group = _GroupProcess(kids, self.env)

    def _node(self, label: str, entry: str, name: str, params: dict[str, Any]) -> Any:
        self.group.exited.pop(name, None)
        self.group.send({"op": "start", "name": name, "entry": entry, "params": params})
        return _Member(self.group, name)

    def _stop(self, nodes: list[Any]) -> None:
        for m in nodes:
            self.group.send({"op": "stop", "name": m.name})
        _wait(
            lambda: all(m.name in self.group.exited for m in nodes),
            30,
            "the group's nodes to stop",
            [self.group.proc],
        )

    def _cpu_procs(self, arb: Any) -> dict[str, list[int]]:
        return {"group": [self.group.proc.pid], "bench": [os.getpid()]}

    def close(self) -> None:
        try:
            super().close()
        finally:
            stop_all(self.kids, [self.group.proc])


def run(scale: Scale, out: Path) -> dict[str, Any]:
    cs = CHAIN_SCALES[scale.name]
    runs: list[dict[str, Any]] = []
    floors: list[dict[str, Any]] = []
    t0 = time.monotonic()
    with children(out / "logs") as kids:
        chain = Chain(kids, free_port())
        try:
            chain.start_fixed()
            for n in cs.ns:
                t = time.monotonic()
                chain.grow(n)
                grow_s = time.monotonic() - t
                if n in FLOOR_NS:
                    floors.append(measure_floor(kids, chain.port, n, cs.window_s, chain.rec))
                for mode in MODES:
                    r = chain.measure(n, mode, cs.window_s)
                    r["spawn_s"] = grow_s
                    runs.append(r)
        finally:
            chain.close()
    for r in runs:
        floor = next((f for f in floors if f["n_behaviors"] == r["n_behaviors"]), None)
        if floor is not None and floor["actuator"].get("n") and r["actuator"].get("n"):
            r["floor_ratio"] = {
                k: r["actuator"][k] / floor["actuator"][k] for k in ("p50_ms", "p99_ms")
            }
    result: dict[str, Any] = {
        "runs": runs,
        "floor": floors,
        "config": {
            "bins": BINS,
            "arbiter_rate_hz": ARBITER_RATE_HZ,
            "bridge_rate_hz": BRIDGE_RATE_HZ,
            "background_rate_hz": BG_RATE_HZ,
            "probe_interval_s": list(INTERVAL_S),
            "window_s": cs.window_s,
        },
        "seconds": time.monotonic() - t0,
    }
    result["plots"] = plot(result, out)
    for r in runs:  # the raw samples went into the plot; keep results.json small
        r.pop("samples_actuator_ms", None)
    return result


def plot(result: dict[str, Any], out: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(MODES), figsize=(5 * len(MODES), 4), sharey=True)
    for ax, mode in zip(axes, MODES, strict=True):
        for r in result["runs"]:
            if r["mode"] != mode or not r["samples_actuator_ms"]:
                continue
            s = np.sort(np.asarray(r["samples_actuator_ms"]))
            ax.plot(s, np.linspace(0, 1, s.size), label=f"N={r['n_behaviors']}")
        ax.set_title(f"arbiter {MODE_TITLES[mode]}")
        ax.set_xlabel("vote stamp -> actuator write (ms)")
        ax.grid(True, alpha=0.3)
        ax.legend()
    axes[0].set_ylabel("fraction of probe changes")
    fig.suptitle(f"vote-to-actuator latency (bridge {BRIDGE_RATE_HZ:.0f} Hz, {BINS} bins)")
    fig.tight_layout()
    fig.savefig(out / "chain_latency.png", dpi=100)
    plt.close(fig)
    return ["chain_latency.png"]


def _ms(s: dict[str, Any], key: str) -> str:
    return f"{s[key]:.1f}" if s.get("n") else "-"


def _ms2(s: dict[str, Any], key: str) -> str:
    return f"{s[key]:.2f}" if s.get("n") else "-"


def markdown(result: dict[str, Any]) -> list[str]:
    c = result["config"]
    lines = [
        "## Vote-to-actuator chain",
        "",
        f"N turn-behavior processes (a probe + N-1 bumps at {c['background_rate_hz']:.0f} Hz) "
        f"+ 1 speed behavior -> drive arbiter ({c['bins']} bins) -> bridge (sim driver, "
        f"{c['bridge_rate_hz']:.0f} Hz) -> this process on `hw/vehicle/cmd`. Latency from the "
        "probe vote's stamp, ms.",
        "",
        "| N | arbiter | changes | vote->arbiter p50 / p99 | arbiter->actuator p50 | "
        "vote->actuator write p50 | p90 | p99 | max | received p50 / p99 | missed | "
        "arbiter cycles/s | CPU cores arbiter / bridge / behaviors |",
        "|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in result["runs"]:
        a, e, rc, br = r["arbiter"], r["actuator"], r["received"], r["bridge_stage"]
        cpu = r["cpu_cores"]
        lines.append(
            f"| {r['n_behaviors']} | {MODE_TITLES[r['mode']]} | "
            f"{r['changes']} | {_ms(a, 'p50_ms')} / {_ms(a, 'p99_ms')} | {_ms(br, 'p50_ms')} | "
            f"{_ms(e, 'p50_ms')} | "
            f"{_ms(e, 'p90_ms')} | {_ms(e, 'p99_ms')} | {_ms(e, 'max_ms')} | "
            f"{_ms(rc, 'p50_ms')} / {_ms(rc, 'p99_ms')} | "
            f"{r['missed_actuator']} | {r['arbiter_cycles_per_s']:.0f} | "
            f"{cpu['arbiter']:.2f} / {cpu['bridge']:.2f} / {cpu['behaviors']:.2f} |"
        )
    unknown = sum(r["unknown_actuator"] + r["unknown_drive"] for r in result["runs"])
    lines += [
        "",
        f"Commands whose curvature matched no probe level: {unknown}.",
        "",
    ]
    floors = result.get("floor", [])
    if floors:
        lines += [
            "The floor, in the same run: two raw zenoh-python hops and one `fuse` of the "
            "arbiter's size (raw probe -> raw relay -> raw receiver, same hub, same "
            "payload sizes), vote stamp -> arrival at the receiver, ms; and damn's vote -> "
            "actuator write against it:",
            "",
            "| N | floor changes | floor p50 | floor p99 | arbiter | damn p50 | damn p99 | "
            "damn/floor p50 | damn/floor p99 |",
            "|---:|---:|---:|---:|---|---:|---:|---:|---:|",
        ]
        for f in floors:
            fa = f["actuator"]
            for r in result["runs"]:
                if r["n_behaviors"] != f["n_behaviors"]:
                    continue
                ratio = r.get("floor_ratio", {})
                lines.append(
                    f"| {f['n_behaviors']} | {f['changes']} | {_ms2(fa, 'p50_ms')} | "
                    f"{_ms2(fa, 'p99_ms')} | {MODE_TITLES[r['mode']]} | "
                    f"{_ms2(r['actuator'], 'p50_ms')} | {_ms2(r['actuator'], 'p99_ms')} | "
                    f"{ratio.get('p50_ms', float('nan')):.2f} | "
                    f"{ratio.get('p99_ms', float('nan')):.2f} |"
                )
        lines.append("")
    return lines


def target_rows(result: dict[str, Any]) -> list[tuple[str, str, str]]:
    """The chain's row of the results' Targets table: (figure, measured, target)."""
    rows = []
    for r in result.get("runs", []):
        if r["mode"] == "forward" and r["n_behaviors"] == 1 and "floor_ratio" in r:
            ratio = r["floor_ratio"]["p50_ms"]
            floor = next(f for f in result["floor"] if f["n_behaviors"] == 1)
            rows.append(
                (
                    "vote -> actuator p50 damn/floor, N = 1, arbiter and bridge on arrival",
                    f"{ratio:.2f}x (damn {r['actuator']['p50_ms']:.2f} ms, "
                    f"floor {floor['actuator']['p50_ms']:.2f} ms)",
                    f"<= {FLOOR_TARGET:g}x: {'met' if ratio <= FLOOR_TARGET else 'missed'}",
                )
            )
    return rows


if __name__ == "__main__":
    floor_main()
