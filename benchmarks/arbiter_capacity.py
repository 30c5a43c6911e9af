"""Arbiter capacity: how many votes/s one arbiter process ingests while it cycles at 100 Hz.

Setup (all loopback, multicast scouting off): this process opens the Zenoh hub (a
router, as in ``tests/harness.py``) and spawns

- the arbiter, exactly as deployed: ``python -m damn run damn.arbiter:ArbiterNode
  --name turn --params '{"rate_hz": 100, "turn": {"bins": 201}, ...}'`` with
  ``DAMN_ZENOH`` loopback settings;
- one or more load generators (``python -m benchmarks.arbiter_capacity gen``): typed
  damn publishers that send fresh TurnVotes (201 bins) for 32 distinct behaviors,
  round-robin, as fast as they can (DROP congestion control), until told to stop.

Once votes flow, a window of ``scale.capacity_window_s`` seconds lies between two
snapshots: the arbiter's NodeStatus (``msgs_in``, cycles, loop overruns) from its
status queryable ``damn/<ns>/node/arbiter/turn``, its CPU time (``/proc/<pid>/stat``,
and per thread ``/proc/<pid>/task/*/stat``), and the ArbiterReports this process
received. An arbiter that answers no status query under load is starved. For it the
figures run from an idle snapshot to the end of the backlog.

Runs: unpinned with 1 (and 2) generators, and "pinned" (the arbiter alone on CPU 0;
the generators and this process on CPU 1). The arbiter declares each kept behavior's
vote key to Zenoh (``Transport.declare_keyexpr``), so Zenoh's receive thread routes a
vote by a cached route instead of computing it again. Target (issue #16): >= 250,000
votes/s ingested by the stock arbiter while cycling at 100 Hz. When it is missed, the stock arbiter runs once more
under ``python -m cProfile`` (the event-loop thread only; the Zenoh callback thread
shows in the per-thread CPU).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import pstats
import sys
import threading
import time
from pathlib import Path
from typing import Any

from benchmarks import (
    Children,
    Scale,
    children,
    cpu_seconds,
    emit,
    free_port,
    pin_tree,
    thread_cpu,
)

NS = "bench"
ARBITER = "turn"
BINS = 201
BEHAVIORS = 32
RATE_HZ = 100.0
TARGET_VOTES_PER_S = 250_000
ARBITER_CPU, REST_CPU = 0, 1


# --------------------------------------------------------------------------- load generator


async def generate(index: int, names: list[str]) -> dict[str, Any]:
    """Publish TurnVotes for ``names`` round-robin until stdin closes."""
    import numpy as np

    from damn.bus import Bus
    from damn.messages import Pose2D, SpaceSpec, TurnVotes, VoteHeader, pack_f32
    from damn.settings import ZenohSettings
    from damn.topics import Topics
    from damn.transport.zenoh_session import ZenohTransport

    transport = ZenohTransport(ZenohSettings.from_env())
    bus = Bus(transport)
    topics = Topics(NS)
    space = SpaceSpec(kind="curvature", lo=-0.125, hi=0.125, n=BINS)
    pose = Pose2D(x=0.0, y=0.0, theta=0.0)
    x = np.linspace(-1.0, 1.0, BINS)
    jobs = [
        (
            bus.publisher(topics.votes(ARBITER, name), TurnVotes),
            name,
            pack_f32(np.exp(-(((x - (i / len(names)) + 0.5) / 0.3) ** 2)) * 2 - 1),
        )
        for i, name in enumerate(names)
    ]
    stop = threading.Event()

    def watch_stdin() -> None:
        sys.stdin.buffer.read()
        stop.set()

    threading.Thread(target=watch_stdin, daemon=True).start()
    await asyncio.sleep(0.3)  # let the peer links come up
    sys.stdout.write("ready\n")
    sys.stdout.flush()
    sent = 0
    seq = 0
    t0 = time.perf_counter()
    while not stop.is_set():
        seq += 1
        for _ in range(8):
            now = time.time_ns()
            for pub, name, votes in jobs:
                pub.publish(
                    TurnVotes(
                        header=VoteHeader(source=name, seq=seq, stamp_ns=now, pose=pose),
                        space=space,
                        votes=votes,
                    )
                )
            sent += len(jobs)
        await asyncio.sleep(0)
    dt = time.perf_counter() - t0
    transport.close()
    return {"index": index, "sent": sent, "seconds": dt, "votes_per_s": sent / dt}


def child_main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.arbiter_capacity")
    ap.add_argument("role", choices=["gen"])
    ap.add_argument("--index", type=int, default=0)
    ap.add_argument("--names", help="gen: comma-separated behavior names")
    a = ap.parse_args(argv)
    import uvloop

    emit(uvloop.run(generate(a.index, a.names.split(","))))


# --------------------------------------------------------------------------- orchestration


def arbiter_params() -> dict[str, Any]:
    return {"rate_hz": RATE_HZ, "turn": {"bins": BINS}, "capacity": 65536}


class NoReply(RuntimeError):
    """The arbiter did not answer its status query (it is starved, see the docs)."""


class _Probe:
    """The hub session of this process: queries the arbiter, counts its reports."""

    def __init__(self, port: int) -> None:
        from damn.messages import Codec, NodeStatus
        from damn.settings import ZenohSettings
        from damn.topics import Topics
        from damn.transport import open_zenoh

        self.topics = Topics(NS)
        self.transport = open_zenoh(ZenohSettings.loopback(port, hub=True))
        self.reports = self.transport.subscribe(
            self.topics.report(ARBITER), delivery="latest", capacity=1
        )
        self.status_codec: Codec[NodeStatus] = Codec(NodeStatus)

    async def status(self, timeout: float = 1.0) -> Any | None:
        replies = await self.transport.query(self.topics.node("arbiter", ARBITER), timeout=timeout)
        return self.status_codec.decode(replies[0][1]) if replies else None

    async def snapshot(self, pid: int, tries: int = 3) -> dict[str, Any]:
        for _ in range(tries):  # a loaded arbiter may answer late
            t0 = time.perf_counter()
            st = await self.status(timeout=2.0)
            t1 = time.perf_counter()
            if st is not None:
                break
        else:
            raise NoReply(f"arbiter status query got no reply in {tries} x 2 s")
        return {
            "t": (t0 + t1) / 2,
            "query_s": t1 - t0,
            "msgs_in": st.stats["msgs_in"],
            # Every vote that reached the arbiter; only the newest per behavior is decoded.
            "votes_in": int(st.info.get("turn.votes_received", st.stats["msgs_in"])),
            "decode_errors": st.stats.get("decode_errors", 0),
            "overruns": st.stats.get("loop_overruns", 0),
            "lag_max_us": st.stats.get("loop_lag_max_us", 0),
            "cycles": int(st.info.get("cycles", "0")),
            "cpu": cpu_seconds(pid),
            "threads": thread_cpu(pid),
            "reports": self.reports.inbox.received,
            "self_cpu": cpu_seconds(os.getpid()),
        }

    def last_report(self) -> Any | None:
        from damn.messages import ArbiterReport, Codec

        items = self.reports.inbox.drain()
        return Codec(ArbiterReport).decode(items[-1][1]) if items else None

    def close(self) -> None:
        self.transport.close()


VARIANTS = {"stock": "damn.arbiter:ArbiterNode"}


def arbiter_command(variant: str) -> list[str]:
    """How the arbiter is started: exactly as deployed (``damn run``)."""
    params = json.dumps(arbiter_params())
    return ["-m", "damn", "run", VARIANTS[variant], "--name", ARBITER, "--params", params]


class _Cluster:
    """The arbiter and the load generators of one run, plus the probe."""

    def __init__(self, kids: Children, port: int, tag: str, pinned: bool) -> None:
        from damn.settings import ZenohSettings

        self.kids = kids
        self.tag = tag
        self.pinned = pinned and (os.cpu_count() or 1) >= 2
        if self.pinned:  # this process (the hub) shares CPU 1 with the generators
            pin_tree(os.getpid(), {REST_CPU})
        self.probe = _Probe(port)
        self.env = {
            "DAMN_ZENOH": ZenohSettings.loopback(port).to_env(),
            "DAMN_NS": NS,
            "DAMN_LOG": "WARNING",
        }
        self.arb: Any = None
        self.gens: list[Any] = []

    async def start_arbiter(self, args: list[str]) -> None:
        self.arb = self.kids.spawn(f"arbiter-{self.tag}", args, env=self.env)
        self._pin(self.arb.pid, ARBITER_CPU)
        end = time.monotonic() + 30
        while await self.probe.status() is None:
            if time.monotonic() > end or self.arb.poll() is not None:
                raise RuntimeError(f"arbiter did not come up (see {self.kids.log_dir})")
            await asyncio.sleep(0.1)
        self._pin(self.arb.pid, ARBITER_CPU)

    def _pin(self, pid: int, cpu: int) -> None:
        if self.pinned:
            pin_tree(pid, {cpu})

    async def start_generators(self, n: int) -> None:
        names = [f"behavior_{i:02d}" for i in range(BEHAVIORS)]
        for g in range(n):
            self.gens.append(
                self.kids.spawn(
                    f"gen{g}-{self.tag}",
                    [
                        *("-m", "benchmarks.arbiter_capacity", "gen", "--index", str(g)),
                        *("--names", ",".join(names[g::n])),
                    ],
                    env=self.env,
                    stdin_pipe=True,
                )
            )
            self._pin(self.gens[-1].pid, REST_CPU)
        for p in self.gens:
            await asyncio.to_thread(self.kids.wait_ready, p)
            self._pin(p.pid, REST_CPU)

    def stop_generators(self) -> list[dict[str, Any]]:
        return [self.kids.result(p, timeout=15) for p in self.gens]

    def close(self) -> None:
        for p in self.gens:
            self.kids.kill(p)
        if self.arb is not None:
            self.kids.stop(self.arb, timeout=10)
        self.probe.close()
        if self.pinned:
            pin_tree(os.getpid(), set(range(os.cpu_count() or 1)))

    def gen_cpu(self) -> float:
        return sum(cpu_seconds(p.pid) for p in self.gens if p.poll() is None)


async def capacity_run(
    kids: Children, generators: int, scale: Scale, variant: str = "stock", pinned: bool = False
) -> dict[str, Any]:
    """One arbiter + ``generators`` load processes; returns the window's figures.

    ``pinned``: the arbiter alone on CPU 0; generators and this process on CPU 1.
    """
    tag = f"{generators}gen-{variant}" + ("-pinned" if pinned else "")
    c = _Cluster(kids, free_port(), tag, pinned)
    try:
        await c.start_arbiter(arbiter_command(variant))
        pid = c.arb.pid
        first = await c.probe.snapshot(pid)  # idle arbiter
        g_first = 0.0
        await c.start_generators(generators)
        method = "window"
        try:
            end = time.monotonic() + 20
            while (await c.probe.snapshot(pid, tries=2))["msgs_in"] < first["msgs_in"] + 1000:
                if time.monotonic() > end:
                    raise RuntimeError("no votes reached the arbiter")
                await asyncio.sleep(0.1)
            await asyncio.sleep(0.5)  # settle
            a = await c.probe.snapshot(pid)
            g0 = c.gen_cpu()
            await asyncio.sleep(scale.capacity_window_s)
            b = await c.probe.snapshot(pid)
            g1 = c.gen_cpu()
            report = c.probe.last_report()
            gen_results = c.stop_generators()
        except NoReply:
            # Overloaded: the arbiter's rate loop no longer yields, so it answers nothing.
            # Measure from the idle snapshot to the end of the backlog instead.
            method = "until_recovered"
            a, g0, g1 = first, g_first, c.gen_cpu()
            gen_results = c.stop_generators()
            b = await c.probe.snapshot(pid, tries=15)
            report = c.probe.last_report()
    finally:
        c.close()
    dt = b["t"] - a["t"]
    votes = b["votes_in"] - a["votes_in"]
    cpu = b["cpu"] - a["cpu"]
    offered = sum(g["votes_per_s"] for g in gen_results)
    return {
        "variant": variant,
        "pinned": c.pinned,
        "generators": generators,
        "behaviors": BEHAVIORS,
        "bins": BINS,
        "rate_hz": RATE_HZ,
        "window_s": dt,
        "method": method,
        "votes_per_s": votes / dt,
        "decoded_per_s": (b["msgs_in"] - a["msgs_in"]) / dt,
        "offered_votes_per_s": offered,
        "ingested_fraction": (votes / dt) / offered if offered else 0.0,
        "cpu_us_per_vote": cpu / votes * 1e6 if votes else 0.0,
        "arbiter_cpu_cores": cpu / dt,
        "thread_cpu_cores": _thread_rates(a["threads"], b["threads"], dt),
        "cycles_per_s": (b["cycles"] - a["cycles"]) / dt,
        "reports_per_s": (b["reports"] - a["reports"]) / dt,
        "loop_overruns": b["overruns"] - a["overruns"],
        "loop_lag_max_us": b["lag_max_us"],
        "status_query_max_s": max(a["query_s"], b["query_s"]),
        "answered_under_load": method == "window",
        "decode_errors": b["decode_errors"] - a["decode_errors"],
        "valid_behaviors_last_report": (
            sum(1 for e in report.behaviors if e.status == "valid") if report else 0
        ),
        "bench_process_cpu_cores": (b["self_cpu"] - a["self_cpu"]) / dt,
        "generator_votes_per_s": [g["votes_per_s"] for g in gen_results],
        "generators_cpu_cores": (g1 - g0) / dt,
    }


def _thread_rates(a: dict[str, float], b: dict[str, float], dt: float) -> dict[str, float]:
    rates = {name: (b[name] - a.get(name, 0.0)) / dt for name in b}
    return {k: round(v, 3) for k, v in sorted(rates.items()) if v > 0.005}


async def profile_run(kids: Children, generators: int, scale: Scale, prof: Path) -> dict[str, Any]:
    """The stock arbiter under ``python -m cProfile``, loaded for one window.

    No status queries under load: an overloaded arbiter does not answer them (its rate
    loop never yields, see docs/performance.md), so only /proc is read meanwhile.
    """
    c = _Cluster(kids, free_port(), f"{generators}gen-profile", pinned=True)
    try:
        await c.start_arbiter(["-m", "cProfile", "-o", str(prof), *arbiter_command("stock")])
        pid = c.arb.pid
        await c.start_generators(generators)
        t0, cpu0, th0 = time.perf_counter(), cpu_seconds(pid), thread_cpu(pid)
        await asyncio.sleep(scale.capacity_window_s + 0.5)
        t1, cpu1, th1 = time.perf_counter(), cpu_seconds(pid), thread_cpu(pid)
        c.stop_generators()
        st = await c.probe.snapshot(pid)  # answers again once the load is gone
        kids.stop(c.arb, timeout=15)  # SIGTERM: graceful exit, cProfile writes its file
    finally:
        c.close()
    return {
        "variant": "stock under cProfile",
        "pinned": c.pinned,
        "generators": generators,
        "window_s": t1 - t0,
        "arbiter_cpu_cores": (cpu1 - cpu0) / (t1 - t0),
        "thread_cpu_cores": _thread_rates(th0, th1, t1 - t0),
        "msgs_in_total": st["msgs_in"],
        "cycles_total": st["cycles"],
    }


def profile_summary(path: Path, out_txt: Path, top: int = 20) -> list[dict[str, Any]]:
    """Top functions by own time, from a cProfile file; the full listing goes to ``out_txt``."""
    with out_txt.open("w") as fh:
        st = pstats.Stats(str(path), stream=fh)
        st.sort_stats("tottime").print_stats(40)
        st.sort_stats("cumulative").print_stats(40)
    st = pstats.Stats(str(path))
    raw: dict[Any, Any] = st.stats  # type: ignore[attr-defined]
    total = sum(v[2] for v in raw.values())
    rows = []
    for (file, line, func), (_cc, nc, tt, ct, _callers) in sorted(
        raw.items(), key=lambda kv: kv[1][2], reverse=True
    )[:top]:
        short = file.replace(str(Path(sys.prefix)), "<venv>").replace(str(Path.cwd()) + "/", "")
        rows.append(
            {
                "function": f"{short}:{line}({func})",
                "calls": nc,
                "tottime_s": round(tt, 4),
                "cumtime_s": round(ct, 4),
                "share_of_total": round(tt / total, 4) if total else 0.0,
            }
        )
    return rows


async def _run_all(scale: Scale, out: Path) -> dict[str, Any]:
    runs = []
    with children(out / "logs") as kids:
        for g in scale.capacity_generators:
            runs.append(await capacity_run(kids, g, scale))
        if scale.capacity_pinned:
            runs.append(await capacity_run(kids, 1, scale, pinned=True))

        def best_of(variant: str) -> dict[str, Any] | None:
            """The variant's best run that kept the cycle rate (any run if none did)."""
            mine = [r for r in runs if r["variant"] == variant]
            cycling = [r for r in mine if r["cycles_per_s"] >= 0.95 * RATE_HZ] or mine
            return max(cycling, key=lambda r: r["votes_per_s"]) if cycling else None

        best = best_of("stock")
        assert best is not None
        met = best["votes_per_s"] >= TARGET_VOTES_PER_S and best["cycles_per_s"] >= 0.95 * RATE_HZ
        result: dict[str, Any] = {
            "runs": runs,
            "target": {
                "what": f">= {TARGET_VOTES_PER_S} votes/s ingested while cycling at {RATE_HZ:.0f} Hz",
                "limit_votes_per_s": TARGET_VOTES_PER_S,
                "measured_votes_per_s": best["votes_per_s"],
                "measured_cycles_per_s": best["cycles_per_s"],
                "met": met,
            },
        }
        if not met and scale.profile:
            prof = out / "arbiter.prof"
            prof.unlink(missing_ok=True)
            result["profile_run"] = await profile_run(kids, 1, scale, prof)
            if prof.exists():
                result["profile_top"] = profile_summary(prof, out / "arbiter_profile.txt")
    return result


def run(scale: Scale, out: Path) -> dict[str, Any]:
    import uvloop

    result = uvloop.run(_run_all(scale, out))
    result["plots"] = plot(result, out)
    return result


def plot(result: dict[str, Any], out: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    runs = result["runs"]
    labels = [
        f"{r['variant']}\n{r['generators']} gen{', pinned' if r['pinned'] else ''}" for r in runs
    ]
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    ax = axes[0]
    x = np.arange(len(runs))
    ax.bar(x - 0.2, [r["votes_per_s"] / 1e3 for r in runs], 0.4, label="ingested votes/s")
    ax.bar(x + 0.2, [r["cycles_per_s"] for r in runs], 0.4, label="cycles/s (x1)")
    ax.axhline(
        TARGET_VOTES_PER_S / 1e3,
        color="red",
        ls=":",
        label=f"target {TARGET_VOTES_PER_S // 1000} k votes/s",
    )
    ax.set_xticks(x, labels, fontsize=7)
    ax.set_ylabel("k votes/s  |  cycles/s")
    ax.set_title(f"arbiter ingest ({BEHAVIORS} behaviors x {BINS} bins, {RATE_HZ:.0f} Hz)")
    ax.legend(fontsize=7)
    ax = axes[1]
    names = sorted({n for r in runs for n in r["thread_cpu_cores"]})
    bottom = np.zeros(len(runs))
    for n in names:
        vals = np.array([r["thread_cpu_cores"].get(n, 0.0) for r in runs])
        ax.bar(x, vals, bottom=bottom, label=n)
        bottom += vals
    ax.set_xticks(x, labels, fontsize=7)
    ax.set_ylabel("CPU cores used by the arbiter process")
    ax.set_title("arbiter CPU by thread")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "arbiter_capacity.png", dpi=100)
    plt.close(fig)
    return ["arbiter_capacity.png"]


def markdown(result: dict[str, Any]) -> list[str]:
    lines = [
        f"## Arbiter capacity ({BEHAVIORS} behaviors x {BINS} bins, {RATE_HZ:.0f} Hz)",
        "",
        "| arbiter | pinned | generators | offered votes/s | ingested votes/s | decoded/s | "
        "CPU µs/vote | arbiter cores | generator cores | cycles/s | overruns | "
        "status reply max ms |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    runs = result["runs"]
    for r in runs:
        lines.append(
            f"| {r['variant']} | {'yes' if r['pinned'] else 'no'} | {r['generators']} | "
            f"{r['offered_votes_per_s']:.0f} | {r['votes_per_s']:.0f} | {r['decoded_per_s']:.0f} | "
            f"{r['cpu_us_per_vote']:.1f} | {r['arbiter_cpu_cores']:.2f} | "
            f"{r['generators_cpu_cores']:.2f} | {r['cycles_per_s']:.1f} | {r['loop_overruns']} | "
            + (
                f"{r['status_query_max_s'] * 1e3:.0f} |"
                if r["answered_under_load"]
                else "none under load (starved)* |"
            )
        )
    if not all(r["answered_under_load"] for r in runs):
        lines += [
            "",
            "\\* the arbiter answered no status query under load; its figures span from an "
            "idle snapshot to the end of the backlog after the generators stopped.",
        ]
    lines += ["", "Arbiter CPU by thread (cores; `main` runs the event loop):", ""]
    for r in runs:
        parts = ", ".join(f"{k} {v:.2f}" for k, v in r["thread_cpu_cores"].items())
        pin = "pinned" if r["pinned"] else "unpinned"
        lines.append(f"- {r['variant']}, {pin}, {r['generators']} generator(s): {parts}")
    t = result["target"]
    lines += [
        "",
        f"Target: {t['what']}: measured {t['measured_votes_per_s']:.0f} votes/s at "
        f"{t['measured_cycles_per_s']:.1f} cycles/s (stock arbiter) -> "
        f"**{'met' if t['met'] else 'missed'}**.",
        "",
    ]
    if "profile_top" in result:
        pr = result["profile_run"]
        parts = ", ".join(f"{k} {v:.2f}" for k, v in pr["thread_cpu_cores"].items())
        lines += [
            "Profile of the stock arbiter's event-loop thread (cProfile, top by own time; "
            f"threads under cProfile: {parts}):",
            "",
            "| function | calls | own s | cum s | share |",
            "|---|---:|---:|---:|---:|",
        ]
        for row in result["profile_top"][:15]:
            lines.append(
                f"| `{row['function']}` | {row['calls']} | {row['tottime_s']:.3f} | "
                f"{row['cumtime_s']:.3f} | {row['share_of_total']:.1%} |"
            )
        lines.append("")
    return lines


if __name__ == "__main__":
    child_main()
