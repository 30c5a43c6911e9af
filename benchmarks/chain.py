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

Behavior processes are started once and added as N grows (1 -> 10 -> 50); the arbiter
is restarted for every (N, mode). CPU per process group comes from ``/proc``.
"""

from __future__ import annotations

import bisect
import json
import os
import random
import signal
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from benchmarks import Children, Scale, children, cpu_seconds, free_port, latency_stats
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
            try:
                os.kill(p.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
    end = time.monotonic() + grace
    for p in procs:
        try:
            p.wait(timeout=max(0.05, end - time.monotonic()))
        except subprocess.TimeoutExpired:
            pass
        kids.kill(p)


class Chain:
    """The processes of one chain run and the recorder."""

    def __init__(self, kids: Children, port: int) -> None:
        from damn.settings import ZenohSettings

        self.kids = kids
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
        return self.kids.spawn(
            f"chain-bridge-{mode}",
            _damn_run("bridges.vehicle:VehicleBridge", "bridge", bridge_params(mode)),
            env=self.env,
        )

    def use_bridge(self, mode: str) -> None:
        """Restart the bridge if ``mode`` wants the other bridge setting."""
        if self.bridge_mode == bridge_on_arrival(mode):
            return
        stop_all(self.kids, self.fixed[:1])
        mark = len(self.rec.act)
        self.fixed[0] = self._start_bridge(mode)
        _wait(lambda: len(self.rec.act) > mark, 30, "bridge commands", self.fixed)

    def start_fixed(self) -> None:
        """The bridge, the speed behavior and the probe."""
        self.fixed.append(self._start_bridge("rate"))
        self.fixed.append(
            self.kids.spawn(
                "chain-speed",
                _damn_run(
                    "behaviors.scripted:FixedSpeed",
                    SPEED_BEHAVIOR,
                    {"max_accepted": SPEED, "rate_hz": BG_RATE_HZ},
                ),
                env=self.env,
            )
        )
        self.behaviors[PROBE] = self.kids.spawn(
            "chain-probe",
            _damn_run(
                "benchmarks.chain:Probe",
                PROBE,
                {"bins": BINS, "max_curvature": MAX_CURVATURE, "seed": 1},
            ),
            env=self.env,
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
            self.behaviors[name] = self.kids.spawn(
                f"chain-{name}", _damn_run("behaviors.scripted:Bump", name, params), env=self.env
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
        arb = self.kids.spawn(
            f"chain-arbiter-{n}-{mode}",
            _damn_run("damn.arbiter:ArbiterNode", "drive", arbiter_params(n, mode)),
            env=self.env,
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
            procs = {
                "arbiter": [arb.pid],
                "bridge": [self.fixed[0].pid],
                "behaviors": [p.pid for p in self.behaviors.values()] + [self.fixed[1].pid],
                "bench": [os.getpid()],
            }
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
            stop_all(self.kids, [arb])
        act = decode_cmds(act_raw, decoder)
        drive = decode_cmds(drive_raw, decoder)
        result = window_result(
            decode_probe(probe_raw), drive, act, w0, w1, n=n, mode=mode, cpu=(cpu0, cpu1, procs)
        )
        result["expected_curvatures"] = decoder.expected
        return result

    def close(self) -> None:
        stop_all(self.kids, [*self.behaviors.values(), *self.fixed])
        self.rec.close()


def run(scale: Scale, out: Path) -> dict[str, Any]:
    cs = CHAIN_SCALES[scale.name]
    runs: list[dict[str, Any]] = []
    t0 = time.monotonic()
    with children(out / "logs") as kids:
        chain = Chain(kids, free_port())
        try:
            chain.start_fixed()
            for n in cs.ns:
                t = time.monotonic()
                chain.grow(n)
                grow_s = time.monotonic() - t
                for mode in MODES:
                    r = chain.measure(n, mode, cs.window_s)
                    r["spawn_s"] = grow_s
                    runs.append(r)
        finally:
            chain.close()
    result: dict[str, Any] = {
        "runs": runs,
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
    return lines
