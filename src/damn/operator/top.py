"""``damn top``: a live terminal view of a running deployment (layer 6; rich).

Every ``interval`` seconds a :class:`TopMonitor` asks the bus:

- every supervisor (``agent/*/ctl``, ``{"op": "ps"}``, what ``damn ps`` shows):
  each process's host, state, pid, uptime and restarts;
- every process (``node/*/*``, NodeStatus): its health, and its message rates
  (``msgs_in`` / ``msgs_out`` between two answers); a bridge's gate mode
  (``driving``, ``watchdog_stop``, ``estop``...), e-stop latch and watchdog
  stops;

and it follows ``report/*`` (each arbiter's newest cycle: command, and per
behavior weight, vote age, validity and contribution to the chosen option),
``mode`` and ``estop``. :func:`render` draws a :class:`Snapshot` with rich;
``damn top`` redraws it until ``q`` or Ctrl-C (``--once``: one picture, then exit).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import sys
import time
from dataclasses import dataclass, field
from typing import Any

from rich.console import Group, RenderableType
from rich.panel import Panel
from rich.table import Table
from rich.text import Text

from damn.bus import Bus
from damn.clock import NS
from damn.messages import ArbiterReport, EStop, ModeState, NodeStatus
from damn.operator.scene import contributions
from damn.topics import Topics
from damn.transport.base import Transport

__all__ = ["Process", "Snapshot", "TopMonitor", "render"]


@dataclass
class Process:
    """One process as ``damn top`` shows it."""

    name: str
    role: str
    host: str
    pid: int | None
    state: str
    uptime_s: float | None
    restarts: int | None
    health: str
    in_hz: float | None = None
    out_hz: float | None = None
    info: dict[str, str] = field(default_factory=dict)

    @property
    def gate(self) -> bool:
        """A bridge (its status has a safety gate's mode)."""
        return "latched" in self.info and "mode" in self.info


@dataclass
class Snapshot:
    """What the bus said at one moment."""

    ns: str
    wall_ns: int
    processes: list[Process] = field(default_factory=list)
    supervisors: list[str] = field(default_factory=list)  # hosts that answered
    reports: dict[str, ArbiterReport] = field(default_factory=dict)
    report_age_s: dict[str, float] = field(default_factory=dict)  # wall s since received
    mode: ModeState | None = None
    estop: EStop | None = None


class TopMonitor:
    """Gathers :class:`Snapshot` s of namespace ``ns`` (create inside a running loop)."""

    def __init__(self, transport: Transport, ns: str, *, timeout: float = 1.0) -> None:
        self.transport = transport
        self.bus = Bus(transport)
        self.topics = Topics(ns)
        self.ns = ns
        self.timeout = timeout
        t = self.topics
        self._reports = self.bus.subscribe(f"{t.prefix}/report/*", ArbiterReport, delivery="latest")
        self._mode = self.bus.subscribe(t.mode, ModeState, delivery="latest")
        self._estop = self.bus.subscribe(t.estop, EStop, delivery="fifo")
        self.reports: dict[str, tuple[ArbiterReport, float]] = {}
        self.mode: ModeState | None = None
        self.estop: EStop | None = None
        self._counts: dict[tuple[str, str, int], tuple[float, int, int]] = {}

    def close(self) -> None:
        for s in (self._reports, self._mode, self._estop):
            s.close()

    def _drain(self) -> None:
        now = time.monotonic()
        for _, rep in self._reports.drain():
            self.reports[rep.arbiter] = (rep, now)
        for _, ms in self._mode.drain():
            self.mode = ms
        for _, es in self._estop.drain():
            if self.estop is None or es.stamp_ns >= self.estop.stamp_ns:
                self.estop = es

    async def snapshot(self) -> Snapshot:
        """Ask the supervisors and the processes (in parallel), take what arrived."""
        t = self.topics
        ps_t = asyncio.ensure_future(self._ask_supervisors())
        node_t = asyncio.ensure_future(
            self.bus.query(t.node_all(), NodeStatus, timeout=self.timeout)
        )
        # The supervisor remembers the latest e-stop (answered on estop/state): asked every
        # time, it also covers one sent before we started or a sample we missed.
        estop_t = asyncio.ensure_future(self.bus.query(t.estop_state, EStop, timeout=self.timeout))
        ps_replies = await ps_t
        statuses = await node_t
        for es in await estop_t:
            if self.estop is None or es.stamp_ns >= self.estop.stamp_ns:
                self.estop = es
        self._drain()
        snap = Snapshot(self.ns, time.time_ns(), mode=self.mode, estop=self.estop)
        rows: list[dict[str, Any]] = []
        for key, data in ps_replies:
            try:
                reply = json.loads(data)
            except ValueError:
                continue
            if reply.get("ok"):
                snap.supervisors.append(key.split("/")[-2])
                rows.extend(reply.get("rows", []))
        by_pid: dict[tuple[str, int | None], NodeStatus] = {
            (st.name, st.pid): st for st in statuses
        }
        now = time.monotonic()
        seen: set[tuple[str, int | None]] = set()
        for r in rows:
            st = by_pid.get((r["name"], r.get("pid")))
            snap.processes.append(self._process(r, st, now))
            seen.add((r["name"], r.get("pid")))
        for st in statuses:  # processes no supervisor here knows (`damn run`, other hosts)
            if (st.name, st.pid) not in seen:
                row = {
                    "name": st.name,
                    "role": st.role,
                    "host": st.host,
                    "pid": st.pid,
                    "state": "live",
                    "uptime_s": round((time.time_ns() - st.started_ns) / NS, 1),
                    "restarts": None,
                }
                snap.processes.append(self._process(row, st, now))
        snap.processes.sort(key=lambda p: (p.host, p.role, p.name))
        wall = time.monotonic()
        snap.reports = {a: rep for a, (rep, _) in sorted(self.reports.items())}
        snap.report_age_s = {a: wall - got for a, (_, got) in self.reports.items()}
        return snap

    async def _ask_supervisors(self) -> list[tuple[str, bytes]]:
        request = json.dumps({"op": "ps"}).encode()
        try:
            return await self.transport.query(
                f"{self.topics.prefix}/agent/*/ctl", request, timeout=self.timeout
            )
        except Exception:  # nobody answers: no supervisor (processes started by hand)
            return []

    def _process(self, row: dict[str, Any], st: NodeStatus | None, now: float) -> Process:
        p = Process(
            name=str(row["name"]),
            role=str(row.get("role", "?")),
            host=str(row.get("host", "?")),
            pid=row.get("pid"),
            state=str(row.get("state", "?")),
            uptime_s=row.get("uptime_s"),
            restarts=row.get("restarts"),
            health=str(row.get("health") or "-"),
        )
        if st is None:
            return p
        p.host = st.host or p.host
        p.health = st.info.get("health", p.health)
        p.info = dict(st.info)
        key = (st.name, st.role, st.pid)
        msgs_in, msgs_out = st.stats.get("msgs_in", 0), st.stats.get("msgs_out", 0)
        prev = self._counts.get(key)
        if prev is not None and now > prev[0]:
            dt = now - prev[0]
            p.in_hz = max(0.0, (msgs_in - prev[1]) / dt)
            p.out_hz = max(0.0, (msgs_out - prev[2]) / dt)
        self._counts[key] = (now, msgs_in, msgs_out)
        return p


# --------------------------------------------------------------------------- drawing


def _num(v: float | None, fmt: str, none: str = "-") -> str:
    return none if v is None else format(v, fmt)


_STATUS_STYLE = {"valid": "green", "stale": "yellow", "pose": "yellow", "future": "magenta"}


def _header(s: Snapshot) -> Text:
    t = Text()
    t.append(f"damn top  namespace {s.ns}", style="bold")
    t.append("   mode ")
    if s.mode is not None:
        t.append(s.mode.mode, style="bold cyan")
        t.append(f" (table v{s.mode.version})")
    else:
        t.append("-")
    t.append("   e-stop ")
    latched = [p.name for p in s.processes if p.gate and p.info.get("latched") == "1"]
    if s.estop is not None and s.estop.engaged:
        t.append(f"ENGAGED by {s.estop.source}", style="bold white on red")
        if s.estop.reason:
            t.append(f" ({s.estop.reason})")
    elif latched:
        t.append(f"LATCHED in {', '.join(latched)}", style="bold white on red")
    else:
        t.append("released", style="green")
    t.append(f"   {time.strftime('%H:%M:%S', time.localtime(s.wall_ns / NS))}")
    if not s.supervisors:
        t.append("   (no supervisor answered: processes from their status only)", style="dim")
    return t


def _gates(s: Snapshot) -> Table | None:
    gates = [p for p in s.processes if p.gate]
    if not gates:
        return None
    tab = Table(title="bridges: safety gate", title_justify="left", expand=False, pad_edge=False)
    for col in ("BRIDGE", "GATE", "E-STOP", "WATCHDOG STOPS", "WHY"):
        tab.add_column(col)
    for p in gates:
        mode = p.info.get("mode", "?")
        style = {"driving": "green", "watchdog_stop": "bold yellow", "estop": "bold red"}.get(
            mode, ""
        )
        latched = p.info.get("latched") == "1"
        tab.add_row(
            p.name,
            Text(mode, style=style),
            Text("LATCHED", style="bold red") if latched else Text("no", style="green"),
            p.info.get("stops_by_watchdog", "-"),
            p.info.get("mode_reason", ""),
        )
    return tab


def _processes(s: Snapshot) -> Table:
    tab = Table(title="processes", title_justify="left", pad_edge=False)
    for col, just in (
        ("HOST", "left"),
        ("NAME", "left"),
        ("ROLE", "left"),
        ("PID", "right"),
        ("STATE", "left"),
        ("UP", "right"),
        ("RESTARTS", "right"),
        ("IN/s", "right"),
        ("OUT/s", "right"),
        ("HEALTH", "left"),
    ):
        tab.add_column(col, justify=just)  # type: ignore[arg-type]
    host = None
    for p in s.processes:
        if host is not None and p.host != host:
            tab.add_section()
        state_style = {"running": "green", "live": "green", "failed": "bold red"}.get(
            p.state, "yellow"
        )
        tab.add_row(
            p.host if p.host != host else "",
            p.name,
            p.role,
            str(p.pid) if p.pid else "-",
            Text(p.state, style=state_style),
            _num(p.uptime_s, ".0f") + ("s" if p.uptime_s is not None else ""),
            "-" if p.restarts is None else str(p.restarts),
            _num(p.in_hz, ".0f"),
            _num(p.out_hz, ".0f"),
            Text(p.health, style="green" if p.health == "ok" else "yellow"),
        )
        host = p.host
    return tab


def _command(rep: ArbiterReport) -> str:
    if rep.decision:
        return "  ".join(f"{k} {v:+.3f}" for k, v in rep.decision.items())
    if rep.command is not None:
        return f"{rep.command:+.3f}"
    return "none"


def _arbiter(name: str, rep: ArbiterReport, age_s: float | None) -> Table:
    shares = contributions(rep)
    title = Text(f"arbiter {name}", style="bold")
    title.append(f"  {rep.strategy}  cycle {rep.seq}  {rep.status}  command {_command(rep)}")
    title.append(f"  mode {rep.mode or '(configured)'}")
    if age_s is not None and age_s > 2.0:
        title.append(f"  (last report {age_s:.0f}s ago)", style="bold yellow")
    tab = Table(title=title, title_justify="left", pad_edge=False)
    for col in ("BEHAVIOR", "WEIGHT", "VOTE AGE", "STATUS", "CONTRIBUTION"):
        tab.add_column(col, justify="left" if col in ("BEHAVIOR", "STATUS") else "right")
    for b in rep.behaviors:
        c = shares.get(b.name)
        share = "-" if c is None else f"{c:+.3f}"
        if (
            c is None
            and b.status == "valid"
            and b.max_speed is not None
            and rep.command is not None
        ):
            # min of max: the behavior whose limit is the command holds it there
            share = "sets the limit" if abs(b.max_speed - rep.command) < 1e-9 else "above"
        tab.add_row(
            b.name,
            f"{b.weight:g}",
            f"{b.age_s:.2f}s",
            Text(b.status, style=_STATUS_STYLE.get(b.status, "dim")),
            share,
        )
    for b in rep.candidates:
        tab.add_row(
            f"{b.name} (new {b.instance})", f"{b.weight:g}", f"{b.age_s:.2f}s", b.status, "-"
        )
    return tab


def render(s: Snapshot) -> RenderableType:
    """One picture of a snapshot: the header, the bridges' gates, the processes by host,
    then per arbiter its command and behaviors."""
    parts: list[RenderableType] = [Panel(_header(s), padding=(0, 1))]
    gates = _gates(s)
    if gates is not None:
        parts.append(gates)
    order = {"curvature": 0, "speed": 1}
    ranked = sorted(
        s.reports.items(),
        key=lambda kv: (order.get(kv[1].space.kind if kv[1].space else "", 2), kv[0]),
    )
    arbiters = [_arbiter(a, rep, s.report_age_s.get(a)) for a, rep in ranked]
    grid = Table.grid(padding=(0, 3))
    grid.add_column()
    grid.add_column()
    grid.add_row(_processes(s), Group(*arbiters) if arbiters else Text("no arbiter reports yet"))
    parts.append(grid)
    return Group(*parts)


# --------------------------------------------------------------------------- the command


async def run_top(
    transport: Transport, ns: str, *, interval: float = 1.0, once: bool = False
) -> None:
    """``damn top``: redraw every ``interval`` s until ``q``, Ctrl-C or cancellation."""
    from rich.console import Console
    from rich.live import Live

    mon = TopMonitor(transport, ns, timeout=min(1.0, max(0.2, interval)))
    console = Console()
    try:
        # A first pair of answers for the rates, then what the reports said meanwhile.
        await mon.snapshot()
        await asyncio.sleep(min(interval, 0.5))
        if once:
            console.print(render(await mon.snapshot()))
            return
        quit_ = asyncio.Event()
        with (
            _keys(quit_),
            Live(
                render(await mon.snapshot()), console=console, screen=True, auto_refresh=False
            ) as live,
        ):
            while not quit_.is_set():
                with contextlib.suppress(TimeoutError):  # not wait_for: see damn.record
                    async with asyncio.timeout(interval):
                        await quit_.wait()
                if quit_.is_set():
                    break
                live.update(render(await mon.snapshot()), refresh=True)
    finally:
        mon.close()


@contextlib.contextmanager
def _keys(quit_: asyncio.Event) -> Any:
    """``q`` on a terminal's standard input sets ``quit_`` (cbreak mode while it runs)."""
    fd = sys.stdin.fileno() if sys.stdin is not None else -1
    if fd < 0 or not os.isatty(fd):
        yield
        return
    import termios
    import tty

    old = termios.tcgetattr(fd)
    loop = asyncio.get_running_loop()

    def readable() -> None:
        data = os.read(fd, 64)
        if not data or b"q" in data or b"Q" in data:
            quit_.set()

    tty.setcbreak(fd)
    loop.add_reader(fd, readable)
    try:
        yield
    finally:
        loop.remove_reader(fd)
        termios.tcsetattr(fd, termios.TCSADRAIN, old)
