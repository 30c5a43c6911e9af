"""One bus hop: typed damn messages vs raw zenoh-python, between two OS processes.

Every measurement runs two *spawned* child processes (never a fork after
``zenoh.open``) that talk over an explicit ``tcp/127.0.0.1:<free port>``
endpoint, peer mode, multicast scouting off.

Round trip (ping-pong, one message in flight). Two messages: ``small``, an
encoded :class:`~damn.messages.TurnCommand` (~75 B), and ``votes``, a
:class:`~damn.messages.TurnVotes` with 201 bins (~900 B). Raw payloads have
the same sizes. Variants:

- ``raw``: zenoh callbacks on both sides. Zenoh must not be called inside a
  Zenoh callback, so the echo's callback hands the payload to an echo thread
  through a ``queue.SimpleQueue`` and that thread re-publishes; the ping's
  callback hands the reply to the waiting main thread the same way. This is the
  *fair* baseline for damn: damn's transport also has exactly one hand-off per
  receive (callback -> :class:`~damn.transport.base.Inbox` -> event loop).
- ``raw_channel`` (context only): ``FifoChannel`` handlers, the main thread (or
  one thread per key) blocks in ``recv()`` and re-publishes: one hand-off less.
- ``typed``: damn :class:`~damn.bus.Bus` over
  :class:`~damn.transport.zenoh_session.ZenohTransport` on uvloop on both
  sides; the echo decodes (schema + value checks) and re-publishes (encodes),
  the ping encodes and decodes. Building the message is outside the timing.

Runs unpinned and with both processes pinned to CPU 0 (``os.sched_setaffinity``
in the child before Zenoh starts, so every Zenoh thread inherits it). Each
(pinning) runs ``rtt_repeats`` interleaved raw/typed pairs of fresh processes
(5 at full scale, the round trips split among them): the headline ratio is the
median of the pairs' p50 ratios, so a slow spell of the VM spoils one pair rather
than the comparison; the tables pool the samples.

Throughput (one way): a raw zenoh sender (identical in both variants, DROP
congestion control) publishes pre-encoded messages as fast as it can; the
receiver is either a raw callback (takes the payload bytes, counts) or a typed
damn subscription (decodes and checks each message). Rate = messages received /
(last arrival - first arrival) at the receiver; drops are expected.

Child roles: ``python -m benchmarks.bus_hop {echo,ping,recv,send} ...``.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import queue
import statistics
import struct
import sys
import threading
import time
from pathlib import Path
from typing import Any

from benchmarks import Children, Scale, children, emit, free_port, latency_stats, pin_self

KINDS = ("small", "votes")
VOTE_BINS = 201
RAW_MODES = ("raw", "raw_channel")


def ping_key(kind: str) -> str:
    return f"bench/hop/ping/{kind}"


def pong_key(kind: str) -> str:
    return f"bench/hop/pong/{kind}"


def tp_key(kind: str) -> str:
    return f"bench/hop/tp/{kind}"


# --------------------------------------------------------------------------- messages


def make_message(kind: str, seq: int) -> Any:
    """The typed message of ``kind`` with sequence number ``seq``."""
    import numpy as np

    from damn.messages import (
        Pose2D,
        SpaceSpec,
        TurnCommand,
        TurnVotes,
        VoteHeader,
        pack_f32,
    )

    now = time.time_ns()
    if kind == "small":
        return TurnCommand(source="turn", seq=seq, stamp_ns=now, curvature=0.0125)
    votes = np.cos(np.linspace(-np.pi, np.pi, VOTE_BINS)) * 0.9
    return TurnVotes(
        header=VoteHeader(
            source="obstacle_avoidance",
            seq=seq,
            stamp_ns=now,
            pose=Pose2D(x=1.0, y=2.0, theta=0.3),
        ),
        space=SpaceSpec(kind="curvature", lo=-0.125, hi=0.125, n=VOTE_BINS),
        votes=pack_f32(votes),
    )


def message_type(kind: str) -> Any:
    from damn.messages import TurnCommand, TurnVotes

    return TurnCommand if kind == "small" else TurnVotes


def seq_of(msg: Any) -> int:
    return int(msg.seq) if hasattr(msg, "seq") else int(msg.header.seq)


def encoded(kind: str, seq: int = 0) -> bytes:
    from damn.messages import encode

    return encode(make_message(kind, seq))


def raw_payload(size: int, seq: int) -> bytes:
    buf = bytearray(size)
    struct.pack_into("<q", buf, 0, seq)
    return bytes(buf)


def raw_seq(data: bytes) -> int:
    return int(struct.unpack_from("<q", data, 0)[0])


# --------------------------------------------------------------------------- zenoh config


def raw_config(listen: str | None, connect: str | None) -> Any:
    """The same Zenoh configuration damn's ZenohSettings produce for these endpoints."""
    import zenoh

    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"peer"')
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("listen/endpoints", json.dumps([listen] if listen else []))
    cfg.insert_json5("connect/endpoints", json.dumps([connect] if connect else []))
    return cfg


def typed_settings(listen: str | None, connect: str | None) -> Any:
    from damn.settings import ZenohSettings

    return ZenohSettings(
        multicast_scouting=False,
        listen=[listen] if listen else [],
        connect=[connect] if connect else [],
    )


def _ready() -> None:
    sys.stdout.write("ready\n")
    sys.stdout.flush()


# --------------------------------------------------------------------------- echo


def echo_raw(listen: str) -> None:
    import zenoh

    session = zenoh.open(raw_config(listen, None))
    q: queue.SimpleQueue[tuple[Any, bytes] | None] = queue.SimpleQueue()
    keep: list[Any] = []
    for kind in KINDS:
        pub = session.declare_publisher(
            pong_key(kind), congestion_control=zenoh.CongestionControl.DROP
        )

        def on_ping(sample: Any, pub: Any = pub) -> None:  # Zenoh thread: hand over only
            q.put((pub, sample.payload.to_bytes()))

        keep += [pub, session.declare_subscriber(ping_key(kind), on_ping)]

    def relay() -> None:
        while (item := q.get()) is not None:
            item[0].put(item[1])

    thread = threading.Thread(target=relay, name="echo", daemon=True)
    thread.start()
    _ready()
    sys.stdin.buffer.read()  # the orchestrator closes our stdin to stop us
    q.put(None)
    thread.join(timeout=2)
    session.close()


def echo_raw_channel(listen: str) -> None:
    import zenoh

    session = zenoh.open(raw_config(listen, None))
    threads: list[threading.Thread] = []
    keep: list[Any] = []
    for kind in KINDS:
        pub = session.declare_publisher(
            pong_key(kind), congestion_control=zenoh.CongestionControl.DROP
        )
        sub = session.declare_subscriber(ping_key(kind), zenoh.handlers.FifoChannel(1024))
        keep += [pub, sub]

        def relay(sub: Any = sub, pub: Any = pub) -> None:
            try:
                while True:
                    pub.put(sub.recv().payload)
            except Exception:  # channel closed at shutdown
                return

        threads.append(threading.Thread(target=relay, name=f"echo-{kind}", daemon=True))
    for t in threads:
        t.start()
    _ready()
    sys.stdin.buffer.read()
    session.close()
    sys.stdout.flush()
    os._exit(0)  # threads may still sit in recv(); nothing left to clean up


async def echo_typed(listen: str) -> None:
    from damn.bus import Bus, Publisher, Subscription
    from damn.transport.zenoh_session import ZenohTransport

    transport = ZenohTransport(typed_settings(listen, None))
    bus = Bus(transport)

    async def relay(sub: Subscription[Any], pub: Publisher[Any]) -> None:
        async for _, msg in sub:
            pub.publish(msg)

    tasks = []
    for kind in KINDS:
        t = message_type(kind)
        pub = bus.publisher(pong_key(kind), t)
        sub = bus.subscribe(ping_key(kind), t)
        tasks.append(asyncio.ensure_future(relay(sub, pub)))
    _ready()
    await asyncio.get_running_loop().run_in_executor(None, sys.stdin.buffer.read)
    for task in tasks:
        task.cancel()
    await asyncio.gather(*tasks, return_exceptions=True)
    transport.close()


# --------------------------------------------------------------------------- ping


def ping_raw(connect: str, n: int, warmup: int, channel: bool) -> dict[str, Any]:
    import zenoh

    session = zenoh.open(raw_config(None, connect))
    out: dict[str, Any] = {}
    try:
        for kind in KINDS:
            size = len(encoded(kind))
            pub = session.declare_publisher(
                ping_key(kind), congestion_control=zenoh.CongestionControl.DROP
            )
            chan: zenoh.Subscriber[Any]  # a channel's or a callback's, by `channel`
            # try_recv() and recv() read the one or the other: the same signature in both.
            if channel:
                chan = session.declare_subscriber(pong_key(kind), zenoh.handlers.FifoChannel(1024))

                def try_recv(src: Any = chan) -> bytes | None:
                    s = src.try_recv()
                    return None if s is None else bytes(s.payload.to_bytes())

                def recv(src: Any = chan) -> bytes:
                    return bytes(src.recv().payload.to_bytes())
            else:
                q: queue.SimpleQueue[bytes] = queue.SimpleQueue()

                def on_pong(sample: Any, q: queue.SimpleQueue[bytes] = q) -> None:
                    q.put(sample.payload.to_bytes())

                chan = session.declare_subscriber(pong_key(kind), on_pong)

                def try_recv(src: Any = q) -> bytes | None:
                    try:
                        return src.get_nowait()
                    except queue.Empty:
                        return None

                def recv(src: Any = q) -> bytes:
                    return src.get(timeout=5.0)

            # Probe until the echo answers (both sides' declarations have propagated).
            probe = raw_payload(size, -1)
            end = time.monotonic() + 15
            while try_recv() is None:
                if time.monotonic() > end:
                    raise RuntimeError("echo never answered")
                pub.put(probe)
                time.sleep(0.02)
            time.sleep(0.05)
            while try_recv() is not None:
                pass
            samples: list[int] = []
            perf = time.perf_counter_ns
            for i in range(warmup + n):
                payload = raw_payload(size, i)
                t0 = perf()
                pub.put(payload)
                while raw_seq(recv()) != i:
                    pass
                dt = perf() - t0
                if i >= warmup:
                    samples.append(dt)
            out[kind] = {"samples_ns": samples, "bytes": size}
            chan.undeclare()
            pub.undeclare()
    finally:
        session.close()
    return out


async def ping_typed(connect: str, n: int, warmup: int) -> dict[str, Any]:
    from damn.bus import Bus
    from damn.transport.zenoh_session import ZenohTransport

    transport = ZenohTransport(typed_settings(None, connect))
    bus = Bus(transport)
    out: dict[str, Any] = {}
    try:
        for kind in KINDS:
            t = message_type(kind)
            pub = bus.publisher(ping_key(kind), t)
            sub = bus.subscribe(pong_key(kind), t)
            probe = make_message(kind, -1)
            async with asyncio.timeout(15):
                while True:
                    pub.publish(probe)
                    await asyncio.sleep(0.02)
                    if sub.drain():
                        break
            await asyncio.sleep(0.05)
            sub.drain()
            msgs = [make_message(kind, i) for i in range(warmup + n)]
            samples: list[int] = []
            perf = time.perf_counter_ns
            async with asyncio.timeout(120):  # one timer for the whole run, none per hop
                for i, msg in enumerate(msgs):
                    t0 = perf()
                    pub.publish(msg)
                    while True:
                        _, reply = await sub.recv()
                        if seq_of(reply) == i:
                            break
                    dt = perf() - t0
                    if i >= warmup:
                        samples.append(dt)
            out[kind] = {"samples_ns": samples, "bytes": len(encoded(kind))}
            sub.close()
            pub.close()
    finally:
        transport.close()
    return out


# --------------------------------------------------------------------------- throughput


class _Phase:
    __slots__ = ("count", "first", "last")

    def __init__(self) -> None:
        self.count = 0
        self.first = 0
        self.last = 0

    def result(self) -> dict[str, float]:
        span = (self.last - self.first) / 1e9
        return {
            "received": self.count,
            "seconds": span,
            "msg_per_s": self.count / span if span > 0 else 0.0,
        }


def _wait_done(phases: dict[str, _Phase], idle_s: float, deadline_s: float) -> None:
    end = time.monotonic() + deadline_s
    while time.monotonic() < end:
        time.sleep(0.05)
        if all(p.count for p in phases.values()):
            last = max(p.last for p in phases.values())
            if (time.perf_counter_ns() - last) / 1e9 > idle_s:
                return


def recv_raw(listen: str, idle_s: float, deadline_s: float) -> dict[str, Any]:
    import zenoh

    session = zenoh.open(raw_config(listen, None))
    phases = {kind: _Phase() for kind in KINDS}
    subs = []
    perf = time.perf_counter_ns
    for kind in KINDS:
        ph = phases[kind]

        def on_sample(sample: Any, ph: _Phase = ph) -> None:
            sample.payload.to_bytes()  # a receiver has to take the bytes
            t = perf()
            if not ph.count:
                ph.first = t
            ph.count += 1
            ph.last = t

        subs.append(session.declare_subscriber(tp_key(kind), on_sample))
    _ready()
    _wait_done(phases, idle_s, deadline_s)
    session.close()
    return {kind: p.result() for kind, p in phases.items()}


async def recv_typed(listen: str, idle_s: float, deadline_s: float) -> dict[str, Any]:
    from damn.bus import Bus, Subscription
    from damn.transport.zenoh_session import ZenohTransport

    transport = ZenohTransport(typed_settings(listen, None))
    bus = Bus(transport)
    phases = {kind: _Phase() for kind in KINDS}
    perf = time.perf_counter_ns

    async def consume(sub: Subscription[Any], ph: _Phase) -> None:
        while True:
            await sub.wait()
            if not ph.count:
                ph.first = perf()
            ph.count += len(sub.drain())  # decodes and checks each message
            ph.last = perf()

    subs = {kind: bus.subscribe(tp_key(kind), message_type(kind), capacity=65536) for kind in KINDS}
    tasks = [asyncio.ensure_future(consume(subs[k], phases[k])) for k in KINDS]
    _ready()
    await asyncio.get_running_loop().run_in_executor(None, _wait_done, phases, idle_s, deadline_s)
    for task in tasks:
        task.cancel()
    await asyncio.gather(*tasks, return_exceptions=True)
    out: dict[str, Any] = {kind: p.result() for kind, p in phases.items()}
    for kind in KINDS:
        out[kind]["inbox_dropped"] = subs[kind].dropped
    out["decode_errors"] = sum(bus.stats.decode_errors.values())
    transport.close()
    return out


def send_raw(connect: str, m: int, pause_s: float) -> dict[str, Any]:
    import zenoh

    session = zenoh.open(raw_config(None, connect))
    out: dict[str, Any] = {}
    try:
        for kind in KINDS:
            payload = encoded(kind)
            pub = session.declare_publisher(
                tp_key(kind), congestion_control=zenoh.CongestionControl.DROP
            )
            end = time.monotonic() + 15
            # zenoh 1.10's stub types matching_status as bool; it is a MatchingStatus
            while not pub.matching_status.matching:  # type: ignore[attr-defined]
                if time.monotonic() > end:
                    raise RuntimeError("no subscriber matched")
                time.sleep(0.01)
            time.sleep(0.2)
            put = pub.put
            t0 = time.perf_counter()
            for _ in range(m):
                put(payload)
            dt = time.perf_counter() - t0
            out[kind] = {"sent": m, "seconds": dt, "msg_per_s": m / dt, "bytes": len(payload)}
            time.sleep(pause_s)
            pub.undeclare()
    finally:
        session.close()
    return out


# --------------------------------------------------------------------------- child main


def child_main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.bus_hop")
    ap.add_argument("role", choices=["echo", "ping", "recv", "send"])
    ap.add_argument("--mode", choices=["raw", "raw_channel", "typed"], default="raw")
    ap.add_argument("--listen")
    ap.add_argument("--connect")
    ap.add_argument("--cpu", type=int)
    ap.add_argument("--n", type=int, default=2000)
    ap.add_argument("--warmup", type=int, default=200)
    ap.add_argument("--m", type=int, default=100_000)
    ap.add_argument("--idle", type=float, default=0.5)
    ap.add_argument("--deadline", type=float, default=60.0)
    a = ap.parse_args(argv)
    pin_self(a.cpu)
    import uvloop

    if a.role == "echo":
        if a.mode == "typed":
            uvloop.run(echo_typed(a.listen))
        elif a.mode == "raw_channel":
            echo_raw_channel(a.listen)
        else:
            echo_raw(a.listen)
    elif a.role == "ping":
        if a.mode == "typed":
            emit(uvloop.run(ping_typed(a.connect, a.n, a.warmup)))
        else:
            emit(ping_raw(a.connect, a.n, a.warmup, channel=a.mode == "raw_channel"))
    elif a.role == "recv":
        if a.mode == "typed":
            emit(uvloop.run(recv_typed(a.listen, a.idle, a.deadline)))
        else:
            emit(recv_raw(a.listen, a.idle, a.deadline))
    else:
        emit(send_raw(a.connect, a.m, a.idle * 2))


# --------------------------------------------------------------------------- orchestration


def _role(role: str, mode: str, cpu: int | None, **opts: Any) -> list[str]:
    args = ["-m", "benchmarks.bus_hop", role, "--mode", mode]
    if cpu is not None:
        args += ["--cpu", str(cpu)]
    for k, v in opts.items():
        args += [f"--{k}", str(v)]
    return args


def round_trip(
    kids: Children, mode: str, cpu: int | None, scale: Scale, rep: int = 0
) -> dict[str, Any]:
    """One echo/ping pair (``rtt_n / rtt_repeats`` round trips per kind); returns
    per-kind samples (ns) and sizes."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    tag = f"{mode}-{'pinned' if cpu is not None else 'unpinned'}-{rep}"
    n = max(1, scale.rtt_n // scale.rtt_repeats)
    echo = kids.spawn(f"echo-{tag}", _role("echo", mode, cpu, listen=ep), stdin_pipe=True)
    try:
        kids.wait_ready(echo)
        ping = kids.spawn(
            f"ping-{tag}",
            _role("ping", mode, cpu, connect=ep, n=n, warmup=scale.rtt_warmup),
        )
        result: dict[str, Any] = kids.result(ping, timeout=60 + n * 0.02)
        return result
    finally:
        kids.stop(echo)


def throughput(kids: Children, mode: str, scale: Scale) -> dict[str, Any]:
    ep = f"tcp/127.0.0.1:{free_port()}"
    recv = kids.spawn(f"recv-{mode}", _role("recv", mode, None, listen=ep, idle=0.5))
    kids.wait_ready(recv)
    send = kids.spawn(f"send-{mode}", _role("send", "raw", None, connect=ep, m=scale.tp_msgs))
    sent = kids.result(send, timeout=60)
    got = kids.result(recv, timeout=60)
    for kind in KINDS:
        got[kind]["sent"] = sent[kind]["sent"]
        got[kind]["sender_msg_per_s"] = sent[kind]["msg_per_s"]
        got[kind]["bytes"] = sent[kind]["bytes"]
        got[kind]["delivered_fraction"] = got[kind]["received"] / sent[kind]["sent"]
    return got


def run(scale: Scale, out: Path) -> dict[str, Any]:
    """Round trips (pinned and unpinned) and throughput; writes two PNGs into ``out``."""
    modes = ["raw", "typed"] + (["raw_channel"] if scale.raw_channel else [])
    rtt: dict[str, Any] = {}
    samples: dict[tuple[str, str, str], list[int]] = {}
    with children(out / "logs") as kids:
        for pinning, cpu in (("unpinned", None), ("pinned", 0)):
            rtt[pinning] = {}
            sizes: dict[str, int] = {}
            pair_ratios: dict[str, list[float]] = {kind: [] for kind in KINDS}
            # Interleaved repeats (raw, typed, raw, typed, ...): a slow spell of the
            # machine then spoils one pair, not the whole comparison; the ratio is
            # the median of the pairs' p50 ratios.
            for rep in range(scale.rtt_repeats):
                p50: dict[tuple[str, str], float] = {}
                for mode in modes:
                    res = round_trip(kids, mode, cpu, scale, rep)
                    for kind in KINDS:
                        s = res[kind]["samples_ns"]
                        samples.setdefault((pinning, mode, kind), []).extend(s)
                        sizes[kind] = res[kind]["bytes"]
                        p50[(mode, kind)] = latency_stats(s)["p50_us"]
                for kind in KINDS:
                    pair_ratios[kind].append(p50[("typed", kind)] / p50[("raw", kind)])
            for mode in modes:
                rtt[pinning][mode] = {
                    kind: {**latency_stats(samples[(pinning, mode, kind)]), "bytes": sizes[kind]}
                    for kind in KINDS
                }
            rtt[pinning]["ratio_typed_raw_p50"] = {
                kind: statistics.median(pair_ratios[kind]) for kind in KINDS
            }
            rtt[pinning]["ratio_typed_raw_p50_pairs"] = pair_ratios
            rtt[pinning]["ratio_typed_raw_p99"] = {
                kind: rtt[pinning]["typed"][kind]["p99_us"] / rtt[pinning]["raw"][kind]["p99_us"]
                for kind in KINDS
            }
        tp: dict[str, Any] = {mode: throughput(kids, mode, scale) for mode in ("raw", "typed")}
    tp["ratio_typed_raw"] = {
        kind: tp["typed"][kind]["msg_per_s"] / tp["raw"][kind]["msg_per_s"] for kind in KINDS
    }
    result: dict[str, Any] = {"round_trip": rtt, "throughput": tp, "modes": modes}
    result["plots"] = plot(result, samples, out)
    return result


def plot(
    result: dict[str, Any], samples: dict[tuple[str, str, str], list[int]], out: Path
) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    files = []
    fig, axes = plt.subplots(2, 2, figsize=(10, 7), sharey=True)
    for r, pinning in enumerate(("unpinned", "pinned")):
        for c, kind in enumerate(KINDS):
            ax = axes[r][c]
            for mode in result["modes"]:
                s = np.sort(np.asarray(samples[(pinning, mode, kind)]) / 1e3)
                ax.plot(s, np.linspace(0, 1, s.size), label=mode)
            ax.set_xscale("log")
            ax.set_title(f"{kind} round trip, {pinning}")
            ax.set_xlabel("µs")
            ax.grid(True, which="both", alpha=0.3)
            ax.legend()
        axes[r][0].set_ylabel("fraction of round trips")
    fig.tight_layout()
    fig.savefig(out / "bus_hop_rtt.png", dpi=100)
    plt.close(fig)
    files.append("bus_hop_rtt.png")

    tp = result["throughput"]
    fig, ax = plt.subplots(figsize=(6, 4))
    x = np.arange(len(KINDS))
    for i, mode in enumerate(("raw", "typed")):
        ax.bar(
            x + (i - 0.5) * 0.4, [tp[mode][k]["msg_per_s"] / 1e3 for k in KINDS], 0.4, label=mode
        )
    ax.set_xticks(x, [f"{k} ({tp['raw'][k]['bytes']} B)" for k in KINDS])
    ax.set_ylabel("k msg/s received")
    ax.set_title("one-way throughput into one receiver")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "bus_hop_throughput.png", dpi=100)
    plt.close(fig)
    files.append("bus_hop_throughput.png")
    return files


def _ratio_cell(rtt: dict[str, Any], kind: str) -> str:
    """The median p50 ratio, and each pair's in brackets."""
    pairs = rtt.get("ratio_typed_raw_p50_pairs", {}).get(kind, [])
    median = f"{rtt['ratio_typed_raw_p50'][kind]:.2f}"
    return f"{median} [{' '.join(f'{x:.2f}' for x in pairs)}]" if len(pairs) > 1 else median


def markdown(result: dict[str, Any]) -> list[str]:
    lines = ["## Bus hop (two processes, loopback)", ""]
    lines += [
        "Round trip (µs):",
        "",
        "| pinning | variant | message | bytes | p50 | p90 | p99 | max | n |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    rtt = result["round_trip"]
    for pinning in ("unpinned", "pinned"):
        for mode in result["modes"]:
            for kind in KINDS:
                s = rtt[pinning][mode][kind]
                lines.append(
                    f"| {pinning} | {mode} | {kind} | {s['bytes']} | {s['p50_us']:.0f} | "
                    f"{s['p90_us']:.0f} | {s['p99_us']:.0f} | {s['max_us']:.0f} | {s['n']} |"
                )
    lines += [
        "",
        "Ratios typed/raw: p50 is the median over interleaved raw/typed pairs (each pair's "
        "p50 ratio in brackets); p99 is over the pooled samples.",
        "",
        "| pinning | ratio typed/raw | small | votes |",
        "|---|---|---:|---:|",
    ]
    for pinning in ("unpinned", "pinned"):
        cells = [_ratio_cell(rtt[pinning], kind) for kind in KINDS]
        lines.append(f"| {pinning} | p50 | {cells[0]} | {cells[1]} |")
        r99 = rtt[pinning]["ratio_typed_raw_p99"]
        lines.append(f"| {pinning} | p99 | {r99['small']:.2f} | {r99['votes']:.2f} |")
    tp = result["throughput"]
    lines += [
        "",
        "One-way throughput (raw sender, DROP):",
        "",
        "| receiver | message | sent | received | delivered | sender k msg/s | received k msg/s |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    for mode in ("raw", "typed"):
        for kind in KINDS:
            s = tp[mode][kind]
            lines.append(
                f"| {mode} | {kind} | {s['sent']} | {s['received']} | "
                f"{s['delivered_fraction']:.0%} | {s['sender_msg_per_s'] / 1e3:.0f} | "
                f"{s['msg_per_s'] / 1e3:.0f} |"
            )
    r = tp["ratio_typed_raw"]
    lines += [
        "",
        f"Throughput ratio typed/raw: small {r['small']:.2f}, votes {r['votes']:.2f}.",
        "",
    ]
    return lines


if __name__ == "__main__":
    child_main()
