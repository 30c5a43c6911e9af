#!/usr/bin/env python3
"""Raw zenoh-python reproduction of issue 13, points 2 and 3 (no damn imports).

Zenoh: eclipse-zenoh 1.10.2 from PyPI (``importlib.metadata.version("eclipse-zenoh")``;
``zenoh.__version__`` does not exist), whose wheel is built from eclipse-zenoh/zenoh commit
cc83980 (paths inside zenoh.abi3.so). Linux 6.18, 2 CPUs, root.

Run: ``python tests/repro/zenoh_link_cut.py --cut 20 [--method linkdown|blackhole|qdrop]
[--variant damn|fix|key=value,...] [--behaviors N] [--keep] [--probe sim@12]``. One run takes
about warmup + sum(cut + 12 s). It creates three network namespaces (host A, host B, and a
switch between them), addresses 10.213.x.1/.2 only inside them, deletes them at the end, and
starts one process per Zenoh session (``ip netns exec``), which it stops by pid.

Topology, as damn's demo on two hosts: on A a router (``mode: router`` in a plain Python
process, listening on A's address; it also polls ``node/*`` every 2 s like the supervisor) and
the peers sim (clock 50 Hz, state/vehicle 20 Hz, scan 10 Hz from one session), bridge, arbiter
(cmd/drive express + REAL_TIME), recorder (``**``); on B the peers far, planner, bsup (B's
supervisor: queries node/* every 2 s) and N more behaviors (default 8; the demo has about a
dozen there). Every peer connects to A's router and listens on its host's address, so gossip
makes a full peer mesh across the hosts, as damn's children do. Every session declares a
liveliness token and a status queryable; all data publishers use CongestionControl.DROP.
Every payload starts with its key, so a sample that arrives on another key is seen.

Cut methods: ``linkdown`` = ``ip link set DEV down`` in B (B: ENETUNREACH; A keeps its carrier
and sends into nothing); ``blackhole`` = both switch ports down (both hosts send into nothing:
a cable cut behind a switch); ``qdrop`` = a ``pfifo limit 0`` qdisc on both hosts (this kernel
has no netem: TCP then sees local transmit failures, nothing is in flight, and nothing below
reproduces with it; not like a real cut).

Table columns: A_gap_s = largest gap between arrivals of A-local traffic (A publisher -> A
subscriber) from 1 s before the cut to 2 s after the heal; A_lat_s = the largest age of an
A-local sample on arrival; burst = samples within 100 ms after that gap; put_max_s = the longest
``put()``; B>A / A>B / clk>B = delay after the heal to the first sample published after the heal
(votes/far at arbiter, cmd/drive at planner, clock at far); wrong_key = samples whose payload
names another key than the one they arrived on.

CAUSES FOUND
1. The local stall (point 2) is Zenoh's TCP SO_LINGER, not congestion control. Every Zenoh TCP
   (and TLS, QUIC) link sets SO_LINGER = 10 s (zenoh-link-tcp TCP_LINGER_TIMEOUT, a compile-time
   constant). When a lease expires on a link to the unreachable host, the RX task drops the
   socket; close(2) on a socket with unacknowledged data then blocks the calling thread for up
   to 10 s. It blocks a worker of Zenoh's RX runtime (2 threads by default). Each A process has
   one link per B process, so several closes run at once, every RX worker of that process is
   stuck in close(2) (gdb, ``--probe sim@6``: rx-0 and rx-1 in __GI___close <- drop_glue
   <LinkUnicastTcp> <- TransportLinkUnicastUniversal::start_rx), and nothing that process
   receives, not even from its own host, is handled for ~10 s. Then the backlog arrives in one
   burst. The stall starts at the lease expiry, whatever the lease (10 s: 9-10 s after the cut;
   3 s: 2.4 s; 1 s: 0.8 s) and lasts 10.0-10.4 s each time. put() never blocks with DROP (max
   0.1 s); with BLOCK it blocks 5.0 s more (wait_before_close). A lease shorter than the stall
   makes it worse: with lease 1 s, healthy links on A (sim<->arbiter, sim<->bridge) expire
   during the stall, and the stall repeats (21 s without the sim's data at the arbiter).
   A peer link that dies like this is rebuilt only by the next gossip event, and the router does
   not route between peers (``routing/router/peers_failover_brokering`` is deprecated and has
   no effect in 1.10; gossip=0 or listen=0 carries no peer<->peer data at all). So bridge got
   nothing from the sim (same host) for 27 s, until the next heal, while the recorder did
   (point 3's "the hub's bridge never received a drive command again").
2. Wrong-key delivery (point 3) is Zenoh reusing a stale transport. A's side of a link to B is
   not torn down in time (TCP: its lease/close task waits behind the RX workers that are stuck
   in close(2); ws: close() waits for the link's send lock, which a writer stuck on the dead
   socket holds). B has closed its side and reconnects with the same ZID. A attaches the new
   link to its old transport: no "open" event on A, while B sees a new transport. A's face for
   B keeps its old key-expression id mappings, and B re-declares its ids in another order
   (A logs "Resource N remapped. Remapping unsupported!"). Samples that A routes to B with the
   old ids then resolve to other keys on B: clock payloads on state/vehicle and scan, state on
   clock, scan on state (a rotation). Ids that B no longer has are dropped ("Route data with
   unknown scope N"). This lasts until A finally closes that transport: 0.2-10 s here, and the
   end of the run (>10 s) in one case.
3. Resuming after the heal takes 0.2-47 s with damn's defaults. The reasons are connect retry
   backoff (1 s doubling to 4 s), p2p links that come back only by gossip, A-side transports
   still closing (B's connection is refused or joins a stale transport), and TCP's RTO backoff
   for cuts shorter than the lease (5 s cut: 1.7 s).

MEASURED (a row: one or more cuts; 3 B processes unless "+8" = 11; lease 10 s unless given;
resume = A>B and B>A delays after the heal; "a/b" = first/second cut of one run)
  variant                                 method    cut s      A_gap_s        resume s     wrong
  damn                                    linkdown  5          0.33           1.7          0
  damn (2 runs)                           linkdown  20         9.0, 10.0      0.2-3.4      0
  damn                                    linkdown  34         10.8 (twice)   0.3-5.8      0
  damn                                    blackhole 20         10.3           0.4          0
  damn +8                                 linkdown  20         10.3           7.8-9.6      0
  damn +8                                 linkdown  20/34      10.3/10.3      9.1/5.5-none 13/3276
  damn +8                                 blackhole 20/34      10.2/20.3      3.6-47/0.9   0/3096
  lease=3000                              linkdown  20         10.2           3.8-3.9      0
  lease=1000                              linkdown  20         21.0 (twice)   2.0-2.1      0
  lease=1000                              linkdown  20/20/34   10.3/none/10.2 1.9-7.6      0
  lease=1000                              blackhole 20/20/34   10.1/10.3/10.3 0.5-2.5      0
  lease=1000 +8                           linkdown  20/34      10.3/20.4      7.7/2.0      1064 sum
  control=0 (no tokens, queries)          linkdown  20         10.4           1.0          0
  cc=block                                linkdown  20         10.4, put 5.0  8.6-9.1      0
  express=1                               linkdown  20         10.2           6.5-8.6      141
  ts=1 / keepalive=2                      linkdown  20         9.8 / 10.3     6.7-9.1      0
  retries2=5 (sysctl, both hosts)         linkdown  20         7.1            3.5          0
  gossip=0 / listen=0                     linkdown  20         0.4 / 10.4     (no p2p data at all)
  rxthreads=8 (ZENOH_RUNTIME)             linkdown  20         0.34           0.9          0
  rxthreads=16,lease=1000 +8              linkdown  20/34      10.0/10.0      3.9/2.0      0
  proto=ws                                linkdown  20         0.24           3.5          0
  proto=ws,lease=1000 +8                  linkdown  20/34      0.2/0.2        4.0/2.0      332/2097
  local=client (3 runs; B still peers)    linkdown  20         0.2-1.6        1.0-1.1      0
  local=client,lease=1000 +8              linkdown  20/34      20.4/10.1      4.0/2.2      0
  brouter=1,local=client,remote=client +8 linkdown  20/34 x2   0.2-0.6        2.1-4.1      0
  fix +8 (3 runs)                         linkdown  5,8,12,20x3  0.21-0.38    0.14-0.69    0
  fix +8 (2 runs)                         blackhole 8,12,20,34x2 0.23-0.50    0.32-0.95    0
  Wrong keys: in 1 of ~30 cuts with 3 B processes and 7 of 12 cuts with 11 (peer mesh, damn's
  way), in 0 of 15 cuts with a router per host and clients (11 of them "fix"). qdrop: no stall,
  no wrong key (damn 0.41 s, ws 0.2 s).
  Cost of "fix" on one host (loopback, 64 B): client->router->client round trip p50 430-480 us
  against 220-260 us peer<->peer; throughput about the same (80-160 k msg/s, noisy).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve()

# ---------------------------------------------------------------------------------------------
# Variants: every knob the brief asks about, as key=value overrides of damn's defaults.
# ---------------------------------------------------------------------------------------------

DEFAULTS: dict[str, Any] = {
    "local": "peer",  # mode of host A's sessions (sim, bridge, arbiter, recorder)
    "remote": "peer",  # mode of host B's sessions
    "listen": 1,  # peers listen on their host's address (damn's children do)
    "gossip": 1,  # scouting/gossip/enabled (damn default: on)
    "lease": 0,  # transport/link/tx/lease in ms, 0 = Zenoh's default (10000; damn's demo)
    "keepalive": 0,  # transport/link/tx/keep_alive, 0 = default (4; damn sets 4 with a lease)
    "cc": "drop",  # congestion control of data publishers (damn: drop)
    "express": 0,  # express for data publishers (damn: only commands)
    "failover": -1,  # routing/router/peers_failover_brokering, -1 = unset (1.10: deprecated, no effect)
    "ts": 0,  # timestamping/enabled
    "control": 1,  # control plane like damn: liveliness tokens, status queryables, queries / 2 s
    "qcc": "default",  # congestion control of queries and replies: default (block) | drop
    "replyloop": 1,  # replies sent from the publishing thread (damn: on its event loop)
    "block_before_close": 0,  # ..queue/congestion_control/block/wait_before_close in us, 0 = default
    "rxthreads": 0,  # ZENOH_RUNTIME='(rx: (worker_threads: N))' in every process, 0 = default (2)
    "proto": "tcp",  # link protocol of every endpoint: tcp | ws (ws sets no SO_LINGER)
    "retries2": 0,  # net.ipv4.tcp_retries2 in both namespaces, 0 = kernel default (15)
    "brouter": 0,  # 1: a router on host B too (connected to A's); B's sessions connect to it
    "retry": 0,  # connect/retry period_init_ms = period_max_ms = N (0 = default 1000..4000)
}

# Which processes run where, what they publish (key, Hz, payload bytes, kind) and subscribe,
# mirroring damn's demo deployment on two hosts (sim, bridge, arbiter, recorder + the hub on A;
# behaviors and the rover host's supervisor on B).
TOPOLOGY: dict[str, dict[str, Any]] = {
    "sim": {"host": "A", "pubs": [("clock", 50, 24, "data"), ("state/vehicle", 20, 200, "data"),
                                  ("scan", 10, 1500, "data")],
            "subs": ["cmd/drive"]},
    "bridge": {"host": "A", "pubs": [("report/bridge", 5, 80, "data")],
               "subs": ["clock", "state/vehicle", "cmd/drive"]},
    "arbiter": {"host": "A", "pubs": [("cmd/drive", 10, 40, "command"), ("report/turn", 5, 300, "data")],
                "subs": ["votes/*", "clock", "state/vehicle"]},
    "recorder": {"host": "A", "pubs": [], "subs": ["**"]},
    "far": {"host": "B", "pubs": [("votes/far", 20, 900, "data")], "subs": ["clock", "state/vehicle"]},
    "planner": {"host": "B", "pubs": [("votes/planner", 5, 900, "data")],
                "subs": ["state/vehicle", "cmd/drive"]},
    "bsup": {"host": "B", "pubs": [], "subs": ["report/*"], "query": True},
}  # fmt: skip
PREFIX = "zlc"  # every key is PREFIX/<key>


def add_behaviors(n: int) -> None:
    """``n`` more behavior processes on host B (the demo has about a dozen there)."""
    for i in range(n):
        TOPOLOGY[f"beh{i}"] = {"host": "B", "pubs": [(f"votes/beh{i}", 10, 900, "data")],
                               "subs": ["clock", "state/vehicle", "scan"]}  # fmt: skip


PRESETS = {
    "damn": "",  # what damn does today (deployments/demo.toml on two hosts)
    # What removed both faults here: a router per host, every other session a client of its own
    # host's router, a 1 s lease and a 500 ms reconnect period.
    "fix": "brouter=1,local=client,remote=client,lease=1000,retry=500",
}


def parse_variant(text: str) -> dict[str, Any]:
    v = dict(DEFAULTS)
    items = [s.strip() for s in text.split(",")]
    items = [x for it in items for x in (PRESETS[it].split(",") if it in PRESETS else [it])]
    for item in filter(None, items):
        k, _, val = item.partition("=")
        if k not in DEFAULTS:
            raise SystemExit(f"unknown variant key {k!r}; known: {', '.join(DEFAULTS)}")
        v[k] = int(val) if isinstance(DEFAULTS[k], int) else val
    return v


# ---------------------------------------------------------------------------------------------
# Worker: one Zenoh session in one process (run inside a namespace by the orchestrator).
# ---------------------------------------------------------------------------------------------


def zenoh_config(zenoh: Any, spec: dict[str, Any]) -> Any:
    v = spec["variant"]
    c = zenoh.Config()

    def put(path: str, value: Any) -> None:
        c.insert_json5(path, json.dumps(value))

    put("mode", spec["mode"])
    put("scouting/multicast/enabled", False)
    put("scouting/gossip/enabled", bool(v["gossip"]))
    put("connect/endpoints", spec["connect"])
    put("listen/endpoints", spec["listen"])
    if v["lease"]:
        put("transport/link/tx/lease", int(v["lease"]))
        put("transport/link/tx/keep_alive", int(v["keepalive"] or 4))
    elif v["keepalive"]:
        put("transport/link/tx/keep_alive", int(v["keepalive"]))
    if v["retry"]:
        put("connect/retry", {"period_init_ms": int(v["retry"]), "period_max_ms": int(v["retry"]),
                              "period_increase_factor": 1.0})  # fmt: skip
    if v["ts"]:
        put("timestamping/enabled", True)
    if spec["mode"] == "router" and v["failover"] >= 0:
        put("routing/router/peers_failover_brokering", bool(v["failover"]))
    if v["block_before_close"]:
        put("transport/link/tx/queue/congestion_control/block/wait_before_close",
            int(v["block_before_close"]))  # fmt: skip
    return c


def worker(spec: dict[str, Any]) -> None:
    import zenoh  # noqa: TID251  (a raw reproduction: Zenoh without damn)

    zenoh.init_log_from_env_or("warn")  # Zenoh's own warnings/errors go to this worker's log
    v = spec["variant"]
    name = spec["name"]
    mono = time.monotonic
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())

    recv: list[tuple[float, str, str, bytes]] = []  # (t, subscription, sample key, payload head)
    puts: list[tuple[float, str, float]] = []  # (t, key, put duration) for puts > 20 ms
    events: list[tuple[float, str, str, str]] = []  # transport events: (t, open/close, zid, what)
    queries: list[tuple[float, float, int]] = []  # (t, duration of get() incl. replies, n replies)
    replies: list[tuple[float, float]] = []  # (t, reply() duration)
    n_put: dict[str, int] = {}

    session = zenoh.open(zenoh_config(zenoh, spec))
    zid = str(session.info.zid())  # now: a wedged runtime must not block the final dump
    keep: list[Any] = []

    def on_transport(ev: Any) -> None:
        events.append((mono(), "open" if ev.kind == zenoh.SampleKind.PUT else "close",
                       str(ev.transport.zid), str(ev.transport.whatami)))  # fmt: skip

    try:
        keep.append(session.info.declare_transport_events_listener(on_transport, history=True))
    except Exception as e:  # older binding: no events
        events.append((mono(), "no-events", repr(e), ""))

    def make_cb(sub: str) -> Any:
        def cb(sample: Any) -> None:  # Zenoh thread: record only
            recv.append((mono(), sub, str(sample.key_expr), sample.payload.to_bytes()[:96]))

        return cb

    for s in spec["subs"]:
        keep.append(session.declare_subscriber(f"{PREFIX}/{s}", make_cb(s)))

    qcc = None if v["qcc"] == "default" else getattr(zenoh.CongestionControl, v["qcc"].upper())
    pending: list[Any] = []  # queries to answer from the publishing thread (damn: the loop)
    plock = threading.Lock()
    if spec["control"]:
        keep.append(session.liveliness().declare_token(f"{PREFIX}/alive/{name}"))

        def do_reply(q: Any) -> None:
            t0 = mono()
            try:
                kw = {} if qcc is None else {"congestion_control": qcc}
                q.reply(f"{PREFIX}/node/{name}", f"status {name} {t0:.3f}".encode(), **kw)
            except Exception:
                pass
            finally:
                q.drop()
            d = mono() - t0
            if d > 0.02:
                replies.append((t0, d))

        def on_query(q: Any) -> None:  # Zenoh thread: hand over like damn does
            if v["replyloop"]:
                with plock:
                    pending.append(q)
            else:
                threading.Thread(target=do_reply, args=(q,), daemon=True).start()

        keep.append(session.declare_queryable(f"{PREFIX}/node/{name}", on_query))
        if spec.get("query"):

            def querier() -> None:  # the supervisors' health poll: node/* every 2 s, 1 s timeout
                while not stop.wait(2.0):
                    t0 = mono()
                    kw = {} if qcc is None else {"congestion_control": qcc}
                    try:
                        n = sum(1 for r in session.get(f"{PREFIX}/node/*", timeout=1.0, **kw)
                                if r.ok is not None)  # fmt: skip
                    except Exception:
                        n = -1
                    queries.append((t0, mono() - t0, n))

            threading.Thread(target=querier, daemon=True).start()

    pubs = []
    for key, hz, size, kind in spec["pubs"]:
        if kind == "command":
            kw = dict(congestion_control=zenoh.CongestionControl.DROP,
                      priority=zenoh.Priority.REAL_TIME, express=True)  # fmt: skip
        else:
            kw = dict(congestion_control=getattr(zenoh.CongestionControl, v["cc"].upper()))
            if v["express"]:
                kw["express"] = True
        pub = session.declare_publisher(f"{PREFIX}/{key}", **kw)
        keep.append(pub)
        pubs.append([mono() + 0.05, 1.0 / hz, pub, key, size, 0])
        n_put[key] = 0

    def publish() -> None:  # one thread per process, like damn's single event loop
        while not stop.is_set():
            with plock:
                todo, pending[:] = list(pending), []
            for q in todo:
                do_reply(q)
            if not pubs:
                stop.wait(0.01)
                continue
            p = min(pubs, key=lambda x: x[0])
            dt = p[0] - mono()
            if dt > 0:
                time.sleep(min(dt, 0.01))
                if p[0] > mono():
                    continue
            _, period, pub, key, size, seq = p
            t0 = mono()
            head = f"{key}|{name}|{seq}|{t0:.6f}|".encode()
            pub.put(head + b"x" * max(0, size - len(head)))
            d = mono() - t0
            if d > 0.02:
                puts.append((t0, key, d))
            n_put[key] += 1
            p[5] = seq + 1
            p[0] += period
            if p[0] < mono():  # no catch-up after a stall: skip missed ticks
                p[0] = mono() + period

    th = threading.Thread(target=publish, daemon=True)
    th.start()
    with open(spec["ready"], "w") as f:
        f.write(zid)
    stop.wait()
    time.sleep(0.05)
    out = {
        "name": name, "zid": zid,
        "recv": [(t, s, k, p.decode(errors="replace")) for t, s, k, p in list(recv)],
        "puts": puts, "events": events, "queries": queries, "replies": replies, "n_put": n_put,
        "publisher_alive": th.is_alive(),
    }  # fmt: skip
    Path(spec["out"]).write_text(json.dumps(out))
    os._exit(0)  # do not wait for session.close(): a wedged transport could hang it


# ---------------------------------------------------------------------------------------------
# Orchestrator: namespaces, processes, cuts, analysis.
# ---------------------------------------------------------------------------------------------


def sh(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    return subprocess.run(list(args), capture_output=True, text=True, check=check)


@dataclass
class Net:
    tag: str
    ns: dict[str, str]
    dev: dict[str, str]
    ip: dict[str, str]
    made: list[str] = field(default_factory=list)

    @classmethod
    def create(cls) -> Net:
        tag = uuid.uuid4().hex[:6]
        octet = int(tag[:2], 16) % 200 + 20
        n = cls(tag, {"A": f"zlc-a-{tag}", "B": f"zlc-b-{tag}", "M": f"zlc-m-{tag}"},
                {"A": f"zla{tag}", "B": f"zlb{tag}", "MA": f"zma{tag}", "MB": f"zmb{tag}",
                 "BR": f"zbr{tag}"},
                {"A": f"10.213.{octet}.1", "B": f"10.213.{octet}.2"})  # fmt: skip
        for h in "ABM":
            sh("ip", "netns", "add", n.ns[h])
            n.made.append(n.ns[h])
        # A = veth = [M: bridge] = veth = B: a switch between the hosts, so that a cable can be
        # pulled on either side while the other side keeps its carrier (a silent blackhole).
        sh("ip", "-n", n.ns["M"], "link", "add", n.dev["BR"], "type", "bridge")
        for h in "AB":
            m = n.dev["M" + h]
            sh("ip", "link", "add", n.dev[h], "type", "veth", "peer", "name", m)
            sh("ip", "link", "set", n.dev[h], "netns", n.ns[h])
            sh("ip", "link", "set", m, "netns", n.ns["M"])
            sh("ip", "-n", n.ns["M"], "link", "set", m, "master", n.dev["BR"])
            sh("ip", "-n", n.ns["M"], "link", "set", m, "up")
            sh("ip", "-n", n.ns[h], "addr", "add", f"{n.ip[h]}/24", "dev", n.dev[h])
            sh("ip", "-n", n.ns[h], "link", "set", n.dev[h], "up")
            sh("ip", "-n", n.ns[h], "link", "set", "lo", "up")
        sh("ip", "-n", n.ns["M"], "link", "set", n.dev["BR"], "up")
        return n

    def cut(self, method: str) -> None:
        if method == "linkdown":  # B's interface down: B gets ENETUNREACH, A a silent blackhole
            sh("ip", "-n", self.ns["B"], "link", "set", self.dev["B"], "down")
        elif method == "blackhole":  # both switch ports down: both hosts keep sending into nothing
            for h in "AB":
                sh("ip", "-n", self.ns["M"], "link", "set", self.dev["M" + h], "down")
        else:  # qdrop: both hosts' qdisc drops every packet (pfifo limit 0; no netem here), so
            # TCP sees local transmit failures and nothing is in flight
            for h in "AB":
                sh("ip", "netns", "exec", self.ns[h], "tc", "qdisc", "add", "dev", self.dev[h],
                   "root", "pfifo", "limit", "0")  # fmt: skip

    def heal(self, method: str) -> None:
        if method == "linkdown":
            sh("ip", "-n", self.ns["B"], "link", "set", self.dev["B"], "up")
        elif method == "blackhole":
            for h in "AB":
                sh("ip", "-n", self.ns["M"], "link", "set", self.dev["M" + h], "up")
        else:
            for h in "AB":
                sh("ip", "netns", "exec", self.ns[h], "tc", "qdisc", "del", "dev", self.dev[h],
                   "root", check=False)  # fmt: skip

    def free_port(self, host: str) -> int:
        code = f"import socket;s=socket.socket();s.bind(({self.ip[host]!r},0));print(s.getsockname()[1])"
        r = sh("ip", "netns", "exec", self.ns[host], sys.executable, "-c", code)
        return int(r.stdout.strip())

    def delete(self) -> None:
        for ns in self.made:
            sh("ip", "netns", "del", ns, check=False)
        self.made.clear()


class Procs:
    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.procs: dict[str, subprocess.Popen[bytes]] = {}

    def start(self, net: Net, host: str, spec: dict[str, Any]) -> None:
        name = spec["name"]
        spec = dict(spec, out=str(self.tmp / f"{name}.json"), ready=str(self.tmp / f"{name}.ready"))
        log = (self.tmp / f"{name}.log").open("wb")
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        env.pop("ZENOH_RUNTIME", None)
        if spec["variant"]["rxthreads"]:
            env["ZENOH_RUNTIME"] = f"(rx: (worker_threads: {spec['variant']['rxthreads']}))"
        self.procs[name] = subprocess.Popen(
            ["ip", "netns", "exec", net.ns[host], sys.executable, str(HERE), "--worker",
             json.dumps(spec)],
            stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True,
        )  # fmt: skip
        log.close()

    def wait_ready(self, timeout: float = 15.0) -> None:
        end = time.monotonic() + timeout
        for name, p in self.procs.items():
            while not (self.tmp / f"{name}.ready").exists():
                if p.poll() is not None:
                    raise RuntimeError(f"{name} exited: {(self.tmp / f'{name}.log').read_text()}")
                if time.monotonic() > end:
                    raise RuntimeError(f"{name} not ready")
                time.sleep(0.05)

    def stop(self) -> None:
        for p in self.procs.values():  # by pid: `ip netns exec` execs python in place
            if p.poll() is None:
                os.kill(p.pid, signal.SIGTERM)
        for p in self.procs.values():
            try:
                p.wait(timeout=25)  # a lingering close(2) can hold a worker ~10 s
            except subprocess.TimeoutExpired:
                os.kill(p.pid, signal.SIGKILL)
                p.wait()

    def results(self) -> dict[str, dict[str, Any]]:
        out = {}
        for name in self.procs:
            f = self.tmp / f"{name}.json"
            if f.exists():
                out[name] = json.loads(f.read_text())
            else:
                out[name] = {"name": name, "missing": True}
            out[name]["log"] = (self.tmp / f"{name}.log").read_text(errors="replace")
        return out


def specs(net: Net, v: dict[str, Any], ports: dict[str, int]) -> list[tuple[str, dict[str, Any]]]:
    proto = v["proto"]
    hub = f"{proto}/{net.ip['A']}:{ports['A']}"
    out = [("A", {"name": "hub", "mode": "router", "connect": [], "listen": [hub],
                  "subs": ["report/*", "estop"], "pubs": [], "query": True})]  # fmt: skip
    router = {"A": hub, "B": hub}
    if v["brouter"]:
        router["B"] = f"{proto}/{net.ip['B']}:{ports['B']}"
        out.append(("B", {"name": "bhub", "mode": "router", "connect": [hub],
                          "listen": [router["B"]], "subs": [], "pubs": [], "query": False}))  # fmt: skip
    for name, t in TOPOLOGY.items():
        mode = v["local"] if t["host"] == "A" else v["remote"]
        listen = [f"{proto}/{net.ip[t['host']]}:0"] if (mode == "peer" and v["listen"]) else []
        out.append((t["host"], {"name": name, "mode": mode, "connect": [router[t["host"]]],
                                "listen": listen,
                                "subs": t["subs"], "pubs": t["pubs"],
                                "query": t.get("query", False)}))  # fmt: skip
    for _, s in out:
        s["variant"] = v
        s["control"] = bool(v["control"])
    return out


def key_matches(expr: str, key: str) -> bool:
    if expr == "**":
        return True
    e, k = expr.split("/"), key.split("/")
    return len(e) == len(k) and all(a == "*" or a == b for a, b in zip(e, k, strict=True))


def analyse(res: dict[str, dict[str, Any]], cuts: list[dict[str, float]]) -> list[dict[str, Any]]:
    host = {n: TOPOLOGY[n]["host"] if n in TOPOLOGY else ("B" if n == "bhub" else "A") for n in res}
    publisher_of = {k: n for n, t in TOPOLOGY.items() for k, *_ in t["pubs"]}
    zid_name = {r.get("zid"): n for n, r in res.items()}
    wrong: list[tuple[float, str, str, str, str]] = []
    streams: dict[tuple[str, str], list[tuple[float, float, int]]] = {}
    for n, r in res.items():
        for t, sub, skey, payload in r.get("recv", []):
            parts = payload.split("|")
            pkey = parts[0] if len(parts) >= 4 else "?"
            key = skey[len(PREFIX) + 1 :] if skey.startswith(PREFIX + "/") else skey
            if pkey != key or not key_matches(sub, key):
                wrong.append((t, n, sub, key, pkey))
                continue
            seq, ts = int(parts[2]), float(parts[3])
            streams.setdefault((n, key), []).append((t, ts, seq))
    rows = []
    for i, c in enumerate(cuts):
        t_cut, t_heal, t_end = c["cut"], c["heal"], c["end"]
        row: dict[str, Any] = {"cut": i + 1, "len": round(t_heal - t_cut, 1), "method": c["method"]}
        # A-local traffic: the largest gap between arrivals during the cut (+2 s), the burst after
        # it (samples within 100 ms) and the largest latency.
        local = {}
        for (rcv, key), arr in streams.items():
            if (
                host.get(rcv) != "A"
                or key not in publisher_of
                or TOPOLOGY[publisher_of[key]]["host"] != "A"
            ):
                continue
            if rcv == "recorder" and key != "clock":
                continue
            w = sorted(a for a in arr if t_cut - 1.0 <= a[0] <= t_heal + 2.0)
            if len(w) < 2:
                local[(rcv, key)] = (99.0, 0, 0.0, t_cut)
                continue
            gaps = [(w[j + 1][0] - w[j][0], j) for j in range(len(w) - 1)]
            g, j = max(gaps)
            after = [a for a in w if w[j + 1][0] <= a[0] <= w[j + 1][0] + 0.1]
            lat = max(a[0] - a[1] for a in w)
            local[(rcv, key)] = (g, len(after), lat, w[j][0])
        worst = max(local.items(), key=lambda kv: kv[1][0]) if local else (("-", "-"), (0, 0, 0, 0))
        (wr, wk), (g, burst, lat, gstart) = worst
        row["A_gap_s"] = round(g, 2)
        row["gap_at_s"] = round(gstart - t_cut, 2)
        row["worst"] = f"{wk}->{wr}"
        row["burst"] = burst
        row["A_lat_s"] = round(max((x[2] for x in local.values()), default=0), 2)
        row["clock_gap"] = round(
            max((x[0] for (r, k), x in local.items() if k == "clock"), default=0), 2
        )
        # Put stalls on host A's publishing threads during this cut.
        stalls = [(d, n, k) for n, r in res.items() if host[n] == "A"
                  for t, k, d in r.get("puts", []) if t_cut - 1 <= t <= t_heal + 2]  # fmt: skip
        reps = [(d, n) for n, r in res.items() if host[n] == "A"
                for t, d in r.get("replies", []) if t_cut - 1 <= t <= t_heal + 2]  # fmt: skip
        s = max(stalls, default=(0.0, "-", "-"))
        row["put_max_s"] = round(s[0], 2)
        row["put_where"] = f"{s[1]}:{s[2]}" if s[0] else "-"
        rp = max(reps, default=(0.0, "-"))
        row["reply_max_s"] = round(rp[0], 2)
        # Cross-host resume after the heal: first arrival, and first sample sent after the heal.
        for tag, rcv, key in (("B>A", "arbiter", "votes/far"), ("A>B", "planner", "cmd/drive"),
                              ("clk>B", "far", "clock")):  # fmt: skip
            arr = sorted(streams.get((rcv, key), []))
            first = next((a[0] for a in arr if a[0] > t_heal), None)
            fresh = next((a[0] for a in arr if a[0] > t_heal and a[1] >= t_heal), None)
            row[f"{tag}_first"] = round(first - t_heal, 2) if first else None
            row[f"{tag}_fresh"] = round(fresh - t_heal, 2) if fresh else None
        # Transport closes seen on A during this cut window (by whom, about whom).
        closes = []
        for n, r in res.items():
            if host[n] != "A":
                continue
            for t, kind, zid, _w in r.get("events", []):
                if kind == "close" and t_cut <= t <= t_end:
                    closes.append((round(t - t_cut, 1), n, zid_name.get(zid, zid[:6])))
        row["A_closes"] = closes
        # Samples whose payload names another key than the one they arrived on (or that do not
        # match their subscription), from this cut to the end of its watch window.
        w = [x for x in wrong if t_cut <= x[0] <= t_end]
        row["wrong_key"] = len(w)
        row["wrong_from_heal_s"] = (
            (round(w[0][0] - t_heal, 2), round(w[-1][0] - t_heal, 2)) if w else None
        )
        kinds: dict[str, int] = {}
        for _t, n, _sub, key, pkey in w:
            k = f"{pkey} payload on {key} at {n}"
            kinds[k] = kinds.get(k, 0) + 1
        row["wrong_examples"] = sorted(kinds.items(), key=lambda kv: -kv[1])[:6]
        rows.append(row)
    return rows


def print_table(v: dict[str, Any], rows: list[dict[str, Any]], res: dict[str, Any]) -> None:
    diff = {k: val for k, val in v.items() if DEFAULTS[k] != val}
    print(f"\nvariant: {diff or 'damn defaults'}")
    cols = ["cut", "method", "len", "A_gap_s", "gap_at_s", "worst", "burst", "A_lat_s", "clock_gap",
            "put_max_s", "put_where", "reply_max_s", "B>A_first", "B>A_fresh", "A>B_first",
            "A>B_fresh", "clk>B_fresh", "wrong_key"]  # fmt: skip
    print(" ".join(f"{c:>10}" for c in cols))
    for r in rows:
        print(" ".join(f"{r.get(c)!s:>10}" for c in cols))
    for r in rows:
        closes = r["A_closes"]
        if closes:
            short = ", ".join(f"{t}s {n}x{z}" for t, n, z in closes[:12])
            print(
                f"  cut {r['cut']}: transports closed on A: {short}{' ...' if len(closes) > 12 else ''}"
            )
        if r["wrong_key"]:
            a, b = r["wrong_from_heal_s"]
            print(f"  cut {r['cut']}: WRONG KEY: {r['wrong_key']} samples, from {a} s to {b} s after the"
                  f" heal: {r['wrong_examples']}")  # fmt: skip
    errs: dict[tuple[str, str, str], int] = {}
    for n, r in res.items():  # Zenoh's own ERROR lines (and WARNs other than query timeouts)
        for line in re.sub(r"\x1b\[[0-9;]*m", "", r.get("log", "")).splitlines():
            m = re.match(r"\S+\s+(ERROR|WARN)\s+\S+ \S+ (\S+?): (.*)", line)
            if not m or re.search(
                r"final reply|unknown Query|unknown Request|Query not found", line
            ):
                continue
            msg = re.sub(r"[0-9a-f]{12,}", "<zid>", m.group(3))
            msg = re.sub(r"\d+\.\d+\.\d+\.\d+:\d+", "<addr>", msg)[:110]
            k = (n, m.group(1), f"{m.group(2)}: {msg}")
            errs[k] = errs.get(k, 0) + 1
    for (n, lvl, msg), cnt in sorted(errs.items())[:25]:
        print(f"  zenoh {lvl} x{cnt} in {n}: {msg}")
    for n, r in res.items():
        if r.get("missing"):
            print(f"  {n}: no result (killed?)")
        elif r.get("publisher_alive"):
            print(f"  {n}: publishing thread still blocked in put() at exit")


def probe(pid: int, out: Path) -> None:
    """Every thread's stack of ``pid`` (gdb), and the Zenoh threads caught in close(2)."""
    r = subprocess.run(["gdb", "-p", str(pid), "-batch", "-ex", "thread apply all bt 25"],
                       capture_output=True, text=True, timeout=60)  # fmt: skip
    out.write_text(r.stdout)
    for block in r.stdout.split("\nThread ")[1:]:
        head = block.splitlines()[0]
        if re.search(r"in (__GI___close|__close|__libc_close|close) \(", block):
            name = re.search(r'"([^"]+)"', head)
            frames = [m.group(1) for m in re.finditer(r"in (\S+)", block)][:12]
            drop = [f for f in frames if "drop" in f.lower() or "tcp" in f.lower()][:3]
            print(f"  probe: thread {name.group(1) if name else head[:40]} blocked in close(): "
                  f"{' <- '.join(f[:60] for f in drop)}")  # fmt: skip


def run(args: argparse.Namespace) -> list[dict[str, Any]]:
    v = parse_variant(args.variant)
    add_behaviors(args.behaviors)
    cuts_len = [float(x) for x in args.cut.split(",")]
    net = Net.create()
    tmp = Path(tempfile.mkdtemp(prefix="zlc-"))
    procs = Procs(tmp)
    cuts: list[dict[str, float]] = []
    try:
        ports = {h: net.free_port(h) for h in "AB"}
        if v["retries2"]:
            for h in "AB":
                sh("ip", "netns", "exec", net.ns[h], "sh", "-c",
                   f"echo {int(v['retries2'])} > /proc/sys/net/ipv4/tcp_retries2")  # fmt: skip
        sp = specs(net, v, ports)
        routers = [x for x in sp if x[1]["mode"] == "router"]
        for h, s in routers:
            procs.start(net, h, s)
            procs.wait_ready()
        for h, s in sp:
            if s["mode"] == "router":
                continue
            procs.start(net, h, s)
        procs.wait_ready()
        time.sleep(args.warmup)
        for length in cuts_len:
            c = {"cut": time.monotonic(), "method": args.method}
            net.cut(args.method)
            if args.probe:  # gdb backtraces of one process while the link is cut
                who, _, at = args.probe.partition("@")
                time.sleep(float(at))
                probe(procs.procs[who].pid, tmp / f"probe-{who}-{len(cuts)}.txt")
                time.sleep(max(0.0, c["cut"] + length - time.monotonic()))
            else:
                time.sleep(length)
            c["heal"] = time.monotonic()
            net.heal(args.method)
            time.sleep(args.after)
            c["end"] = time.monotonic()
            cuts.append(c)
    finally:
        procs.stop()
        net.delete()
    res = procs.results()
    (tmp / "cuts.json").write_text(json.dumps(cuts))
    rows = analyse(res, cuts)
    print_table(v, rows, res)
    if args.keep:
        print(f"  raw logs and results in {tmp}")
    else:
        for f in tmp.iterdir():
            f.unlink()
        tmp.rmdir()
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ap.add_argument("--cut", default="20", help="cut lengths in s, comma-separated: 5,20,34")
    ap.add_argument("--method", default="linkdown", choices=["linkdown", "blackhole", "qdrop"])
    ap.add_argument("--variant", default="damn", help="presets damn | fix, or key=value,... over "
                    "damn's defaults: "
                    + ", ".join(f"{k}={val}" for k, val in DEFAULTS.items()))  # fmt: skip
    ap.add_argument("--warmup", type=float, default=6.0)
    ap.add_argument("--after", type=float, default=14.0, help="s watched after each heal")
    ap.add_argument("--keep", action="store_true", help="keep the raw per-process results")
    ap.add_argument("--behaviors", type=int, default=8,
                    help="extra behavior processes on B (wrong keys need several)")  # fmt: skip
    ap.add_argument("--probe", help="NAME@S: gdb backtraces of process NAME S s into each cut")
    ap.add_argument("--json", help="append the result rows (JSON lines) to this file")
    args = ap.parse_args()
    if args.worker:
        worker(json.loads(args.worker))
        return
    if os.geteuid() != 0:
        raise SystemExit("needs root (network namespaces)")
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(1))  # run the finally: clean up namespaces
    rows = run(args)
    if args.json:
        with open(args.json, "a") as f:
            for r in rows:
                f.write(json.dumps({"variant": args.variant, **r}) + "\n")


if __name__ == "__main__":
    main()
