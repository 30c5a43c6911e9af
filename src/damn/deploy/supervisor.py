"""The supervisor behind ``damn up`` (layer 6).

One supervisor per host starts that host's processes of a deployment, each as a
direct child in its own process group (so nothing is orphaned: PID 1 here does
not reap), restarts them by policy with exponential backoff, streams their
output prefixed by name and keeps one log file per process. With a hub, its
first child is the host's Zenoh router (``damn.deploy.router``; the hub host's
is the deployment's hub, which the other routers join), and every other child,
and the supervisor itself, is a client of it.

Children are started with fork+exec (``asyncio.create_subprocess_exec``): no
Python code runs in the child before ``exec``, so the supervisor's open Zenoh
session is never duplicated into a child.

Processes of one ``group`` (in the deployment file) run as nodes of one group
process (:mod:`damn.group`): the supervisor starts that process once, then each
node through its stdin, and reads each node's end from its stdout. Each node keeps
its row in ``damn ps`` (its name, role, state, restarts, health; the group's pid),
restarts by its own policy, and a swap moves it out to a process of its own.

Control: the supervisor answers queries on ``damn/<ns>/agent/<host>/ctl`` with
JSON (``{"op": "ps" | "stop" | "start" | "swap" | "logs" | "down", ...}``);
``damn ps``, ``damn stop``, ``damn swap`` and friends are clients of it.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import signal
import socket
import sys
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

from damn.bus import Bus
from damn.deploy import router, security
from damn.deploy.spec import DEFAULT_CONNECT_RETRY_S, Deployment, ProcessSpec
from damn.gate import ENV_STANDBY
from damn.group import EVENT
from damn.messages import ArbiterReport, EStop, Handover, NodeStatus, encode
from damn.node import load_entry
from damn.settings import AuthSettings, ZenohSettings
from damn.topics import Topics
from damn.transport import Transport, open_zenoh

ROUTER_WAIT_S = 30.0
"""How long a host's processes (and ``damn up``) wait for the host's router to come up."""


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port on ``host`` that nothing listens on right now."""
    with socket.socket() as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def ctl_key(topics: Topics, host: str) -> str:
    return f"{topics.prefix}/agent/{host}/ctl"


class MemberProc:
    """A node of a group process, as the supervisor sees it: ``pid`` is the group's,
    ``returncode`` is set once the node ended (or the group process did)."""

    def __init__(self, group: GroupProc, name: str) -> None:
        self.group = group
        self.name = name
        self.pid = group.proc.pid
        self.returncode: int | None = None
        self._ended = asyncio.Event()

    def ended(self, code: int) -> None:
        if self.returncode is None:
            self.returncode = code
            self._ended.set()

    async def wait(self) -> int:
        await self._ended.wait()
        assert self.returncode is not None
        return self.returncode


@dataclass
class GroupProc:
    """One group process and its running nodes."""

    name: str
    proc: asyncio.subprocess.Process
    log_path: Path
    members: dict[str, MemberProc] = field(default_factory=dict)
    readers: list[asyncio.Task[None]] = field(default_factory=list)

    def event(self, line: str) -> None:
        """One event line of the group process (``exited``: that node ended)."""
        try:
            ev = json.loads(line)
            kind, name = ev["event"], ev["name"]
        except (ValueError, KeyError, TypeError):
            return
        if kind == "exited" and name in self.members:
            self.members.pop(name).ended(int(ev.get("code", 1)))

    def send(self, request: dict[str, Any]) -> bool:
        stdin = self.proc.stdin
        if stdin is None or stdin.is_closing() or self.proc.returncode is not None:
            return False
        stdin.write((json.dumps(request) + "\n").encode())
        return True

    def lost(self, code: int) -> None:
        """The group process ended: so did every node still in it."""
        for m in list(self.members.values()):
            m.ended(code)
        self.members.clear()


Proc = asyncio.subprocess.Process | MemberProc


@dataclass
class Child:
    """One supervised process (a process slot: restarts reuse it)."""

    spec: ProcessSpec
    role: str
    proc: Proc | None = None
    started: float = 0.0
    restarts: int = 0  # since the last healthy period: what max_restarts limits
    restarts_total: int = 0
    state: str = "pending"  # pending | running | restarting | exited | failed | stopped
    exit_code: int | None = None
    wanted: bool = True
    next_start: float = 0.0
    log_path: Path | None = None
    readers: list[asyncio.Task[None]] = field(default_factory=list)

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc is not None and self.proc.returncode is None else None


class Supervisor:
    """Starts, watches and stops one host's processes of a deployment."""

    def __init__(
        self,
        dep: Deployment,
        *,
        host: str = "localhost",
        log_dir: Path | None = None,
        echo: TextIO | None = sys.stdout,
        hub_port: int | None = None,
        extra_env: dict[str, str] | None = None,
        root: Path | None = None,
    ) -> None:
        self.dep = dep
        self.host = host
        self.topics = Topics(dep.namespace)
        self.log_dir = log_dir or Path("out") / dep.name / "logs"
        self.echo = echo
        self.extra_env = dict(extra_env or {})
        self.root = root  # added to children's PYTHONPATH (where behaviors/ and bridges/ live)
        self.children: dict[str, Child] = {}
        self.transport: Transport | None = None
        self.bus: Bus | None = None
        self.hub_endpoint: str | None = None
        self.router_endpoint: str | None = None  # this host's router (with a hub)
        self._hub_port = hub_port
        self._stopping = False
        self._done = asyncio.Event()
        self.vote_ages: dict[str, float] = {}
        self.reports: dict[str, ArbiterReport] = {}  # latest report per arbiter
        self.health: dict[str, str] = {}  # process -> "ok" or "degraded: ..." (its status)
        self._bg: list[asyncio.Task[Any]] = []
        self.on_line: Callable[[str, str], None] | None = None
        self.events: list[str] = []  # what the supervisor said (restarts, swaps, ...)
        self._inflight: set[Proc] = set()  # started by a swap, not yet adopted
        self._swapping: set[str] = set()  # names with a swap in progress
        self.groups: dict[str, GroupProc] = {}  # running group processes
        self._group_locks: dict[str, asyncio.Lock] = {}
        # [security]: the shared secret (read now: a bad file stops `damn up` at once)
        sec = dep.security
        self.secret = (
            security.read_secret(sec.secret_file)
            if sec is not None and sec.secret_file is not None
            else None
        )
        # [security.tls]: this host's certificate, key and the CA (checked now, too)
        self.tls = security.tls_settings(dep, host)
        self.scheme = "tls" if self.tls is not None else "tcp"

    # ------------------------------------------------------------------ zenoh

    def _hub(self) -> tuple[str, int] | None:
        if self.dep.hub is None:
            return None
        address = self.dep.hosts[self.dep.hub.host].address
        port = self.dep.hub.port or self._hub_port or 0
        return address, port

    def _link_settings(self, **update: Any) -> ZenohSettings:
        """The deployment's ``[zenoh]`` with the lease and reconnect period filled in."""
        base = self.dep.zenoh.model_dump()
        base["lease_s"] = self.dep.lease_s
        if base["connect_retry_s"] is None:
            base["connect_retry_s"] = DEFAULT_CONNECT_RETRY_S
        if self.tls is not None:
            base["tls"] = self.tls
        base.update(update)
        return ZenohSettings.model_validate(base)

    def auth_for(self, user: str) -> AuthSettings | None:
        """With ``[security]``: ``user``'s credentials (its password from the secret)."""
        if self.secret is None:
            return None
        return AuthSettings(user=user, password=security.password(self.secret, user))

    def child_settings(self, user: str | None = None) -> ZenohSettings:
        """The Zenoh settings every child of this host gets (in ``DAMN_ZENOH``); with
        ``[security]``, authenticated as ``user`` (default: this host's supervisor).

        With a hub, a child is a client of its own host's router only, so its traffic
        to the host's other processes never shares a link with another host (a link
        to an unreachable host stalls the receive threads of the process holding it,
        docs/reliability.md). Without one, the deployment's ``[zenoh]`` as written.
        """
        if self.router_endpoint is not None:
            return self._link_settings(
                mode="client",
                connect=[self.router_endpoint],
                listen=[],
                multicast_scouting=False,
                auth=self.auth_for(user or security.supervisor_user(self.host)),
                # started while the router comes up (or restarts): wait for it
                connect_timeout_s=ROUTER_WAIT_S,
            )
        base = self.dep.zenoh.model_dump()
        if not base["listen"]:
            base["listen"] = [f"tcp/{self.dep.hosts[self.host].address}:0"]
        return ZenohSettings.model_validate(base)

    def _router_settings(self) -> ZenohSettings | None:
        """The settings of this host's router (None without a hub); sets the endpoints."""
        hub = self._hub()
        if hub is None:
            return None
        hub_address, hub_port = hub
        host = self.dep.hosts[self.host]
        extra_connect = list(self.dep.zenoh.connect)
        if self.dep.hub is not None and self.dep.hub.host == self.host:
            if hub_port == 0:
                hub_port = free_port(hub_address)
            self.hub_endpoint = f"{self.scheme}/{hub_address}:{hub_port}"
            self.router_endpoint = self.hub_endpoint
            connect = extra_connect
        else:
            if hub_port == 0:
                raise ValueError("hub.port must be set when the hub runs on another host")
            self.hub_endpoint = f"{self.scheme}/{hub_address}:{hub_port}"
            port = host.router_port or free_port(host.address)
            self.router_endpoint = f"{self.scheme}/{host.address}:{port}"
            connect = [self.hub_endpoint, *extra_connect]  # this host's router joins the hub
        update: dict[str, Any] = {}
        if self.secret is not None:
            # Its users' dictionary (0600, in the run folder), its own credentials for the
            # other routers, and the access-control rules generated from the deployment.
            me = security.router_user(self.host)
            run_dir().mkdir(parents=True, exist_ok=True)
            path = run_dir() / f"{self.dep.namespace}.router@{self.host}.users"
            path.unlink(missing_ok=True)
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
            with os.fdopen(fd, "w") as f:
                f.write(security.dictionary(self.dep, self.host, self.secret))
            update["auth"] = AuthSettings(
                user=me, password=security.password(self.secret, me), dictionary_file=path
            )
            pubs = security.publishers(self.dep, self.root)
            update["extra"] = {
                **self.dep.zenoh.extra,
                "access_control": security.access_control(self.dep, self.host, pubs),
            }
        return self._link_settings(
            mode="router",
            listen=[self.router_endpoint],
            connect=connect,
            multicast_scouting=False,
            **update,
        )

    async def _start_router(self, settings: ZenohSettings) -> None:
        """Start this host's router process (:meth:`_wait_router` waits until it
        accepts connections)."""
        spec = ProcessSpec(
            name=router.NAME,
            entry=router.ENTRY,
            restart="always",
            max_restarts=1000,
            backoff_s=0.1,
            healthy_s=5.0,
            env={"DAMN_ZENOH": settings.to_env()},
        )
        self.children[spec.name] = Child(spec=spec, role="router")
        await self.start_child(spec.name)

    async def _wait_router(self, timeout: float = ROUTER_WAIT_S) -> None:
        """Until this host's router accepts connections; raise if it died or never did."""
        child = self.children[router.NAME]
        assert child.proc is not None
        assert self.router_endpoint is not None
        address, _, port = self.router_endpoint.split("/", 1)[1].rpartition(":")
        loop = asyncio.get_running_loop()
        end = loop.time() + timeout
        while True:
            try:
                conn = asyncio.open_connection(address.strip("[]"), int(port))
                _, writer = await asyncio.wait_for(conn, 0.5)
                writer.close()
                return
            except (OSError, TimeoutError):
                pass
            if child.proc.returncode is not None or loop.time() > end:
                await self._terminate(child.proc)
                raise RuntimeError(
                    f"the router of host {self.host!r} did not come up on "
                    f"{self.router_endpoint}:\n{_tail(child.log_path, 20)}"
                )
            await asyncio.sleep(0.05)

    # ------------------------------------------------------------------ children

    def env_for(self, spec: ProcessSpec | None, *, user: str | None = None) -> dict[str, str]:
        """A child's environment: ``spec``'s process, or (``spec`` None) the group process
        whose Zenoh user is ``user``."""
        env = dict(os.environ)
        env.update(
            DAMN_SUPERVISOR_PID=str(os.getpid()),  # children end when this process dies
            DAMN_ZENOH=self.child_settings(spec.name if spec else user).to_env(),
            DAMN_NS=self.dep.namespace,
            DAMN_SIM_TIME="1" if self.dep.sim_time else "0",
            PYTHONUNBUFFERED="1",
        )
        if self.root is not None:
            # The project root first, then where `damn up` was started, then the inherited path.
            paths = [str(self.root), os.getcwd(), os.environ.get("PYTHONPATH", "")]
            env["PYTHONPATH"] = os.pathsep.join(dict.fromkeys(p for p in paths if p))
        env.update(self.extra_env)
        if spec is not None:
            env.update(spec.env)
        return env

    def _role_of(self, spec: ProcessSpec) -> str:
        try:
            return str(getattr(load_entry(spec.entry, self.root), "role", "node"))
        except ValueError:
            return "?"

    async def _group(self, name: str) -> GroupProc:
        """The running process of group ``name``, started if it is not."""
        lock = self._group_locks.setdefault(name, asyncio.Lock())
        async with lock:
            group = self.groups.get(name)
            if group is not None and group.proc.returncode is None:
                return group
            proc = await asyncio.create_subprocess_exec(
                *[sys.executable, "-m", "damn.group", name],
                stdin=asyncio.subprocess.PIPE,
                stdout=asyncio.subprocess.PIPE,
                stderr=asyncio.subprocess.STDOUT,
                env=self.env_for(None, user=name),
                start_new_session=True,
                cwd=self.root,
            )
            group = GroupProc(name=name, proc=proc, log_path=self.log_dir / f"{name}.log")
            self.groups[name] = group
            assert proc.stdout is not None
            group.readers.append(asyncio.ensure_future(self._pump_group(group, proc.stdout)))
            self._say(f"group {name}: pid {proc.pid}")
            return group

    async def _pump_group(self, group: GroupProc, stream: asyncio.StreamReader) -> None:
        """The group's output to its log (and the console), its events to its members;
        at its end, every node still in it ended with the group's exit code."""
        with group.log_path.open("ab") as log:
            while True:
                line = await stream.readline()
                if not line:
                    break
                text = line.decode(errors="replace").rstrip()
                if text.startswith(EVENT):
                    group.event(text[len(EVENT) :])
                    continue
                log.write(line)
                log.flush()
                if self.on_line is not None:
                    self.on_line(group.name, text)
                elif self.echo is not None:
                    print(f"{group.name:>14} | {text}", file=self.echo, flush=True)
        code = await group.proc.wait()
        if group.members:
            self._say(f"group {group.name} exited with {code}: {', '.join(group.members)} with it")
        group.lost(code)

    async def _spawn(self, child: Child, extra_env: dict[str, str] | None = None) -> Proc:
        spec = child.spec
        if spec.group is not None and not extra_env:
            group = await self._group(spec.group)
            member = MemberProc(group, spec.name)
            group.members[spec.name] = member
            sent = group.send(
                {"op": "start", "name": spec.name, "entry": spec.entry, "params": spec.params}
            )
            if not sent:
                group.members.pop(spec.name, None)
                member.ended(group.proc.returncode or 1)
            child.log_path = group.log_path
            return member
        args = [
            sys.executable,
            "-m",
            "damn",
            "run",
            spec.entry,
            "--name",
            spec.name,
            "--params",
            json.dumps(spec.params),
        ]
        proc = await asyncio.create_subprocess_exec(
            *args,
            stdin=asyncio.subprocess.DEVNULL,
            stdout=asyncio.subprocess.PIPE,
            stderr=asyncio.subprocess.STDOUT,
            env={**self.env_for(spec), **(extra_env or {})},
            start_new_session=True,
            cwd=self.root,
        )
        assert proc.stdout is not None
        child.log_path = self.log_dir / f"{spec.name}.log"
        child.readers.append(
            asyncio.ensure_future(self._pump(spec.name, proc.stdout, child.log_path))
        )
        return proc

    async def _pump(self, name: str, stream: asyncio.StreamReader, path: Path) -> None:
        with path.open("ab") as log:
            while True:
                line = await stream.readline()
                if not line:
                    return
                log.write(line)
                log.flush()
                text = line.decode(errors="replace").rstrip()
                if self.on_line is not None:
                    self.on_line(name, text)
                elif self.echo is not None:
                    print(f"{name:>14} | {text}", file=self.echo, flush=True)

    async def start_child(self, name: str) -> Child:
        child = self.children[name]
        child.proc = await self._spawn(child)
        child.started = time.monotonic()
        child.state = "running"
        child.exit_code = None
        child.wanted = True
        return child

    async def _terminate(self, proc: Proc, grace: float = 5.0) -> int:
        if isinstance(proc, MemberProc):
            return await self._stop_member(proc, grace)
        if proc.returncode is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGTERM)
            try:
                await asyncio.wait_for(proc.wait(), grace)
            except TimeoutError:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGKILL)
                await proc.wait()
        # The group may hold grandchildren: end them too (same pgid as our child's pid).
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(proc.pid, signal.SIGKILL)
        return proc.returncode if proc.returncode is not None else -1

    async def _stop_member(self, member: MemberProc, grace: float) -> int:
        """End one node of a group (its teardown runs in the group process); a node
        that does not end within ``grace`` takes its group down with it."""
        if member.returncode is None and member.group.send({"op": "stop", "name": member.name}):
            try:
                return await asyncio.wait_for(member.wait(), grace)
            except TimeoutError:
                self._say(
                    f"{member.name} did not stop within {grace:g}s: "
                    f"ending its group {member.group.name}"
                )
                await self._terminate(member.group.proc)
        member.ended(-1)
        return await member.wait()

    async def stop_child(self, name: str) -> int | None:
        child = self.children[name]
        child.wanted = False
        child.state = "stopped"
        if child.proc is None:
            return None
        code = await self._terminate(child.proc)
        child.exit_code = code
        return code

    # ------------------------------------------------------------------ main loop

    async def start(self) -> None:
        """Start this host's router (with a hub), join the bus, start every process."""
        self.log_dir.mkdir(parents=True, exist_ok=True)
        router_settings = self._router_settings()
        # The router first, then the processes once it accepts connections: 20
        # interpreters started beside it competed with it for the CPU and delayed the
        # run file (written once start() returns) to 7-9 s on 2 cores. When no more
        # processes than cores start with it (a group), they start beside it: their
        # imports overlap the router's start-up, and their sessions wait for it.
        procs = self.dep.processes_on(self.host)
        count = len({p.group or f"process:{p.name}" for p in procs})  # OS processes
        beside = router_settings is not None and count + 1 <= (os.cpu_count() or 1)
        try:
            if router_settings is not None:
                await self._start_router(router_settings)
                if beside:
                    await self._start_processes(procs)
                await self._wait_router()
            self.transport = open_zenoh(self.child_settings())
            if not beside:
                await self._start_processes(procs)
        except BaseException:
            await self.shutdown()  # nothing started stays behind
            raise
        self.bus = Bus(self.transport)
        self.transport.queryable(ctl_key(self.topics, self.host), self._control)
        self._bg.append(asyncio.ensure_future(self._watch_reports()))
        self._bg.append(asyncio.ensure_future(self._watch_health()))
        self._bg.append(asyncio.ensure_future(self._hold_estop()))
        self._bg.append(asyncio.ensure_future(self._monitor()))

    async def _start_processes(self, procs: list[ProcessSpec]) -> None:
        """Start the host's processes; then look up their roles (importing each entry's
        module takes time the processes need not wait for)."""
        for spec in procs:
            self.children[spec.name] = Child(spec=spec, role="?")
            await self.start_child(spec.name)
        for spec in procs:
            child = self.children[spec.name]
            if child.role == "?":
                child.role = self._role_of(spec)

    async def _monitor(self) -> None:
        while not self._stopping:
            now = time.monotonic()
            for child in self.children.values():
                proc = child.proc
                if proc is None:
                    if child.state == "restarting" and now >= child.next_start:
                        await self.start_child(child.spec.name)
                    continue
                if (
                    proc.returncode is None
                    and child.restarts
                    and child.state == "running"
                    and now - child.started >= child.spec.healthy_s
                ):
                    self._say(
                        f"{child.spec.name} healthy for {child.spec.healthy_s:g}s: "
                        f"restart count reset (was {child.restarts})"
                    )
                    child.restarts = 0
                if proc.returncode is None or child.state != "running":
                    continue
                child.exit_code = proc.returncode
                policy = child.spec.restart
                again = child.wanted and (
                    policy == "always" or (policy == "on-failure" and proc.returncode != 0)
                )
                if again and child.restarts < child.spec.max_restarts:
                    delay = min(10.0, child.spec.backoff_s * 2**child.restarts)
                    child.restarts += 1
                    child.restarts_total += 1
                    child.state = "restarting"
                    child.next_start = now + delay
                    child.proc = None
                    self._say(
                        f"{child.spec.name} exited with {proc.returncode}; "
                        f"restart {child.restarts}/{child.spec.max_restarts} in {delay:.1f}s"
                    )
                else:
                    child.state = "exited" if proc.returncode == 0 else "failed"
                    self._say(f"{child.spec.name} exited with {proc.returncode} ({child.state})")
            await asyncio.sleep(0.1)

    def _say(self, text: str) -> None:
        self.events.append(text)
        if self.echo is not None:
            print(f"{'supervisor':>14} | {text}", file=self.echo, flush=True)

    async def _watch_reports(self) -> None:
        assert self.bus is not None
        sub = self.bus.subscribe(f"{self.topics.prefix}/report/*", ArbiterReport, delivery="latest")
        while True:
            _key, rep = await sub.recv()
            self.reports[rep.arbiter] = rep
            for b in rep.behaviors:
                self.vote_ages[b.name] = b.age_s

    async def _watch_health(self, every_s: float = 2.0) -> None:
        """Ask every process for its status now and then: ``damn ps`` shows its health."""
        assert self.bus is not None
        while True:
            await asyncio.sleep(every_s)
            statuses = await self.bus.query(
                f"{self.topics.prefix}/node/*/*", NodeStatus, timeout=1.0
            )
            mine = {(c.pid, c.spec.name) for c in self.children.values() if c.pid is not None}
            for st in statuses:
                if (st.pid, st.name) in mine:
                    self.health[st.name] = st.info.get("health", "ok")

    async def _hold_estop(self) -> None:
        """Remember the latest e-stop and answer it on ``estop/state`` for late bridges."""
        assert self.bus is not None
        assert self.transport is not None
        sub = self.bus.subscribe(self.topics.estop, EStop)
        latest: list[bytes] = []
        self.transport.queryable(
            self.topics.estop_state, lambda _k, _p: latest[-1] if latest else None
        )
        while True:
            _, msg = await sub.recv()
            latest[:] = [encode(msg)]
            if msg.engaged:
                self._say(f"E-STOP engaged by {msg.source}: {msg.reason or 'no reason given'}")
            else:
                self._say(f"e-stop released by {msg.source}")

    def ps(self) -> list[dict[str, Any]]:
        """One row per process: role, name, host, pid, uptime, restarts, state, vote age."""
        now = time.monotonic()
        rows = []
        for child in self.children.values():
            rows.append(
                {
                    "name": child.spec.name,
                    "role": child.role,
                    "host": self.host,
                    "pid": child.pid,
                    "state": child.state,
                    "uptime_s": round(now - child.started, 1) if child.pid else None,
                    "restarts": child.restarts_total,
                    "exit_code": child.exit_code,
                    "last_vote_age_s": self.vote_ages.get(child.spec.name),
                    "health": self.health.get(child.spec.name, "-") if child.pid else "-",
                    "log": str(child.log_path) if child.log_path else None,
                    "group": child.spec.group,
                }
            )
        return rows

    async def print_status_every(self, seconds: float, out: TextIO | None = None) -> None:
        """Forever: print the status table (``damn up``'s live view)."""
        stream = out or self.echo or sys.stdout
        while True:
            await asyncio.sleep(seconds)
            print(format_ps(self.ps()), file=stream, flush=True)

    async def swap(
        self,
        name: str,
        entry: str | None,
        params: dict[str, Any] | None,
        timeout: float = 20.0,
        *,
        replace_params: bool = False,
    ) -> dict[str, Any]:
        """Replace ``name`` atomically: start the new process under the same name,
        wait until an arbiter counts *its* votes (by instance), then retire the old.

        ``params`` are merged into the running ones (``replace_params``: they
        replace them all). The arbiter hands the name over only once the new
        process's votes are valid, so the old one counts until then; a new one
        that is not counted within ``timeout`` is ended and the old one stays.
        One swap per name at a time: a second is refused while one runs. The
        result says, from the arbiters' reports, at which cycle the new process
        was first counted and how many cycles went without a command or without
        the behavior during the swap.
        """
        if name in self._swapping:
            return {"ok": False, "error": f"a swap of {name!r} is already in progress"}
        self._swapping.add(name)
        try:
            return await self._swap(name, entry, params, timeout, replace_params)
        finally:
            self._swapping.discard(name)

    async def _swap(
        self,
        name: str,
        entry: str | None,
        params: dict[str, Any] | None,
        timeout: float,
        replace_params: bool,
    ) -> dict[str, Any]:
        old = self.children.get(name)
        if old is None:
            return {"ok": False, "error": f"no process named {name!r}"}
        if params is None:
            new_params = dict(old.spec.params)
        elif replace_params:
            new_params = dict(params)
        else:
            new_params = {**old.spec.params, **params}
        # A node of a group moves out to a process of its own: the replacement is a new
        # instance (host:pid), which the arbiters and bridges hand over to.
        spec = old.spec.model_copy(
            update={"entry": entry or old.spec.entry, "params": new_params, "group": None}
        )
        try:
            load_entry(spec.entry, self.root)
        except Exception as e:  # a broken module (SyntaxError...) must not reach a child
            return {"ok": False, "error": f"{spec.entry}: {type(e).__name__}: {e}"}
        if old.role == "arbiter":
            return await _swap_arbiter_body(self, name, old, spec, timeout)
        if old.role == "bridge":
            return await _swap_bridge_body(self, name, old, spec, timeout)
        if old.role != "behavior":
            return {
                "ok": False,
                "error": f"{name!r} is a {old.role}: behaviors, arbiters and bridges swap",
            }
        assert self.bus is not None
        watch = self.bus.subscribe(
            f"{self.topics.prefix}/report/*", ArbiterReport, capacity=1 << 16
        )
        try:
            return await self._swap_behavior(name, old, spec, timeout, watch)
        finally:
            watch.close()

    async def _bridges(self) -> list[NodeStatus]:
        """Every vehicle or head bridge's status (their ``following_instance``, counters)."""
        assert self.bus is not None
        return await self.bus.query(f"{self.topics.prefix}/node/bridge/*", NodeStatus, timeout=1.0)

    async def _swap_behavior(
        self, name: str, old: Child, spec: ProcessSpec, timeout: float, watch: Any
    ) -> dict[str, Any]:
        counted: list[str] = []
        seen: set[str] = set()
        reports: list[ArbiterReport] = []

        async def counts(_new: Child, instance: str) -> str | None:
            for _, rep in watch.drain():
                reports.append(rep)
                for b in [*rep.behaviors, *rep.candidates]:
                    if b.name == name:
                        seen.add(f"{b.instance}={b.status}")
                    if b.name == name and b.instance == instance and b.status == "valid":
                        counted.append(rep.arbiter)
            if counted:
                return None
            return (
                f"no arbiter counted its votes (waited for instance {instance}; "
                f"reports showed {sorted(seen) or 'nothing'})"
            )

        new, instance, error = await _replace(self, name, old, spec, timeout, counts, poll_s=0.02)
        if new is None:
            reports += [rep for _, rep in watch.drain()]
            return {"ok": False, **error, **_swap_proof(name, instance, reports)}
        # A few more cycles: the old process's departure must not leave the behavior out.
        loop = asyncio.get_running_loop()
        after = loop.time() + 2.0
        tail_cycles = 0
        while loop.time() < after and tail_cycles < 3:
            got = [rep for _, rep in watch.drain() if rep.arbiter == counted[0]]
            reports += got
            tail_cycles += len(got)
            await asyncio.sleep(0.02)
        self._say(f"swapped {name}: now pid {new.pid}, counted by {counted[0]}")
        return {
            "ok": True,
            "name": name,
            "pid": new.pid,
            "arbiter": counted[0],
            "entry": spec.entry,
            "params": spec.params,
            **_swap_proof(name, instance, reports),
        }

    async def _control(self, _key: str, payload: bytes) -> bytes:
        try:
            req = json.loads(payload or b"{}")
            op = req.get("op", "ps")
            if op == "ps":
                out: Any = {"ok": True, "rows": self.ps()}
            elif op == "time":  # `damn doctor`: this host's clock
                out = {"ok": True, "host": self.host, "time_ns": time.time_ns()}
            elif op == "stop":
                code = await self.stop_child(req["name"])
                out = {"ok": True, "exit_code": code}
            elif op == "start":
                name = req["name"]
                if name not in self.children:
                    spec = self.dep.by_name(name)
                    self.children[name] = Child(spec=spec, role=self._role_of(spec))
                child = await self.start_child(name)
                out = {"ok": True, "pid": child.pid}
            elif op == "swap":
                out = await self.swap(
                    req["name"],
                    req.get("entry"),
                    req.get("params"),
                    float(req.get("timeout", 20.0)),
                    replace_params=bool(req.get("replace_params", False)),
                )
            elif op == "logs":
                child = self.children[req["name"]]
                out = {
                    "ok": True,
                    "path": str(child.log_path),
                    "text": _tail(child.log_path, int(req.get("lines", 100))),
                }
            elif op == "down":
                asyncio.get_running_loop().call_soon(self._done.set)
                out = {"ok": True}
            else:
                out = {"ok": False, "error": f"unknown op {op!r}"}
        except KeyError as e:
            out = {"ok": False, "error": f"unknown process {e}"}
        except Exception as e:  # a bad request must never take the supervisor down
            out = {"ok": False, "error": f"{type(e).__name__}: {e}"}
        return json.dumps(out).encode()

    async def wait(self) -> None:
        """Until ``damn down`` (or :meth:`request_stop`)."""
        await self._done.wait()

    def request_stop(self) -> None:
        self._done.set()

    async def shutdown(self) -> None:
        """Stop every child (SIGTERM, then SIGKILL after a grace period), reap, close Zenoh."""
        self._stopping = True
        for task in self._bg:
            task.cancel()
        last = self.children.get(router.NAME)  # the bus goes last: others stop through it
        procs: list[Proc] = [
            c.proc
            for c in self.children.values()
            if isinstance(c.proc, asyncio.subprocess.Process) and c is not last
        ]
        procs += list(self._inflight)
        procs += [g.proc for g in self.groups.values()]  # each ends its nodes, bridges last
        for c in self.children.values():
            c.wanted = False
        await asyncio.gather(*(self._terminate(p) for p in procs), return_exceptions=True)
        if self.transport is not None:
            self.transport.close()
            self.transport = None
        if last is not None and last.proc is not None:
            await self._terminate(last.proc)
        for c in self.children.values():
            if c.state == "running":
                c.state = "stopped"
            for r in c.readers:
                with contextlib.suppress(asyncio.CancelledError, TimeoutError):
                    await asyncio.wait_for(r, 2)
        for g in self.groups.values():
            for r in g.readers:
                with contextlib.suppress(asyncio.CancelledError, TimeoutError):
                    await asyncio.wait_for(r, 2)
        if self.transport is not None:
            self.transport.close()
            self.transport = None


def format_ps(rows: list[dict[str, Any]]) -> str:
    """The status table of ``damn ps`` and ``damn up``, one process a line."""
    w = max([4, *(len(str(r["name"])) for r in rows)])
    g = max([5, *(len(str(r.get("group") or "-")) for r in rows)])
    lines = [
        f"{'NAME':<{w}} {'ROLE':<9} {'HOST':<10} {'PID':>7} {'GROUP':<{g}} {'STATE':<10} "
        f"{'UPTIME':>7} {'RESTARTS':>8} {'VOTE AGE':>8} HEALTH"
    ]
    for r in rows:
        up_s = f"{r['uptime_s']:.0f}s" if r["uptime_s"] is not None else "-"
        age = f"{r['last_vote_age_s']:.2f}s" if r["last_vote_age_s"] is not None else "-"
        lines.append(
            f"{r['name']:<{w}} {r['role']:<9} {r['host']:<10} {r['pid'] or '-':>7} "
            f"{r.get('group') or '-':<{g}} {r['state']:<10} {up_s:>7} {r['restarts']:>8} "
            f"{age:>8} {r.get('health', '-')}"
        )
    return "\n".join(lines)


def run_dir() -> Path:
    """Where running supervisors leave their run files (``DAMN_RUN_DIR``)."""
    return Path(os.environ.get("DAMN_RUN_DIR", f"/tmp/damn-{os.getuid()}"))


def write_run_file(sup: Supervisor, deployment_path: str) -> Path:
    """Tell local clients (`damn ps`, `damn down`) how to reach this supervisor."""
    d = run_dir()
    d.mkdir(parents=True, exist_ok=True)
    path = d / f"{sup.dep.namespace}.json"
    path.unlink(missing_ok=True)
    # 0600: with [security] it holds the credentials of local commands (cli@<host>).
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(
            json.dumps(
                {
                    "namespace": sup.dep.namespace,
                    "host": sup.host,
                    "hub": sup.hub_endpoint,
                    "router": sup.router_endpoint,  # this host's router: local commands connect here
                    "pid": os.getpid(),
                    "deployment": deployment_path,
                    "settings": json.loads(
                        sup.child_settings(security.cli_user(sup.host)).to_env()
                    ),
                }
            )
        )
    return path


def running_namespaces() -> list[str]:
    """The namespaces whose supervisor runs on this machine (live run files), sorted."""
    d = run_dir()
    if not d.is_dir():
        return []
    return sorted(p.stem for p in d.glob("*.json") if read_run_file(p.stem) is not None)


def read_run_file(ns: str) -> dict[str, Any] | None:
    """The run file of namespace ``ns`` if its supervisor is still alive."""
    path = run_dir() / f"{ns}.json"
    try:
        info: dict[str, Any] = json.loads(path.read_text())
        os.kill(int(info["pid"]), 0)
    except (OSError, ValueError, KeyError):
        return None
    return info


def _tail(path: Path | None, lines: int) -> str:
    if path is None or not path.exists():
        return ""
    return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])


async def control(
    settings: ZenohSettings, ns: str, host: str, request: dict[str, Any], timeout: float = 30.0
) -> dict[str, Any]:
    """Send one control request to the supervisor of ``host``; raise if nobody answers."""
    transport = open_zenoh(settings)
    try:
        key = ctl_key(Topics(ns), host)
        replies: list[tuple[str, bytes]] = []
        for _ in range(10):
            replies = await transport.query(key, json.dumps(request).encode(), timeout=timeout)
            if replies:
                break
            await asyncio.sleep(0.2)
    finally:
        transport.close()
    if not replies:
        raise LookupError(f"no supervisor answers on {key} (is `damn up` running?)")
    result: dict[str, Any] = json.loads(replies[0][1])
    return result


async def _replace(
    sup: Supervisor,
    name: str,
    old: Child,
    spec: ProcessSpec,
    timeout: float,
    ready: Callable[[Child, str], Awaitable[str | None]],
    *,
    env: dict[str, str] | None = None,
    poll_s: float = 0.05,
) -> tuple[Child | None, str, dict[str, str]]:
    """Start ``spec`` beside ``old`` and poll ``ready(new, instance)`` (None: ready; else
    what it still waits for) until it holds, then adopt the new process and retire the
    old one. If the new one exits or is not ready within ``timeout`` it is ended and
    the old one stays. Returns the new child (None on failure), its instance
    (``host:pid``) and, on failure, ``{"error": ..., "log": ...}``."""
    new = Child(spec=spec, role=old.role)
    new.proc = await sup._spawn(new, env)
    new.started = time.monotonic()
    sup._inflight.add(new.proc)
    instance = f"{socket.gethostname()}:{new.proc.pid}"
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout
    waiting = "it never answered"
    ok = False
    try:
        while loop.time() < end and new.proc.returncode is None:
            still = await ready(new, instance)
            if still is None:
                ok = True
                break
            waiting = still
            await asyncio.sleep(poll_s)
    except BaseException:  # cancelled mid-swap (shutdown): never leave the new one behind
        await asyncio.shield(sup._terminate(new.proc))
        raise
    finally:
        sup._inflight.discard(new.proc)
    if not ok:
        exited = new.proc.returncode
        await sup._terminate(new.proc)
        why = (
            f"the new process exited with {exited}"
            if exited is not None
            else f"{waiting}, within {timeout:.0f}s"
        )
        error = f"swap of {name!r} failed: {why}; the old one keeps running"
        return None, instance, {"error": error, "log": _tail(new.log_path, 15)}
    new.state = "running"
    sup.children[name] = new
    old.wanted = False
    if old.proc is not None:
        await sup._terminate(old.proc)
    return new, instance, {}


async def _swap_arbiter_body(
    sup: Supervisor, name: str, old: Child, spec: ProcessSpec, timeout: float
) -> dict[str, Any]:
    """An arbiter swap: both arbiters publish while the new one comes up; every bridge
    that followed the old one follows the new one from its first command (the
    ``instance`` field); then the old one goes. The bridges' watchdog never fires."""
    assert sup.bus is not None
    bus = sup.bus
    old_instance = f"{socket.gethostname()}:{old.pid}"
    before = {b.pid: b for b in await sup._bridges()}
    followers = [b.pid for b in before.values() if b.info.get("following_instance") == old_instance]

    async def followed(new: Child, instance: str) -> str | None:
        key = f"{sup.topics.prefix}/node/arbiter/{name}"
        mine = [st for st in await bus.query(key, NodeStatus, timeout=1.0) if st.pid == new.pid]
        commands = int(mine[0].info.get("commands", "0")) if mine else 0
        bridges = {b.pid: b for b in await sup._bridges()}
        switched = all(
            bridges[p].info.get("following_instance") == instance for p in followers if p in bridges
        )
        if commands > 0 and switched:
            return None
        return f"the new arbiter published {commands} commands and the bridges did not follow it"

    new, _instance, error = await _replace(sup, name, old, spec, timeout, followed)
    if new is None:
        return {"ok": False, **error}
    after = {b.pid: b for b in await sup._bridges()}
    stops = sum(
        int(after[p].info.get("stops_by_watchdog", "0"))
        - int(before[p].info.get("stops_by_watchdog", "0"))
        for p in after
        if p in before
    )
    sup._say(f"swapped arbiter {name}: now pid {new.pid}")
    return {
        "ok": True,
        "name": name,
        "pid": new.pid,
        "arbiter": name,
        "entry": spec.entry,
        "params": spec.params,
        "bridges_following": len(followers),
        "watchdog_stops": stops,
    }


async def _swap_bridge_body(
    sup: Supervisor, name: str, old: Child, spec: ProcessSpec, timeout: float
) -> dict[str, Any]:
    """A bridge swap: the replacement starts in standby (it reads commands and state but
    sends nothing); once it has both, a Handover makes it drive, starting its limits
    from the measured motion, and makes the old one stop sending without a last stop
    command; then the old one goes. The actuator gets a command every cycle."""
    assert sup.bus is not None

    async def status_of(pid: int | None) -> dict[str, str]:
        for st in await sup._bridges():
            if st.pid == pid and st.name == name:
                return st.info
        return {}

    before = await status_of(old.pid)
    pub = sup.bus.publisher(sup.topics.handover("bridge", name), Handover, kind="command")
    handed = False

    async def driving(new: Child, instance: str) -> str | None:
        nonlocal handed
        info = await status_of(new.pid)
        if handed and info.get("standby") == "0":
            return None
        fed = int(info.get("commands", "0")) > 0 or before.get("mode") != "driving"
        if info.get("standby") == "1" and fed and int(info.get("states", "0")) > 0:
            handed = True  # (again, until it is seen: a message may race the subscription)
            pub.publish(
                Handover(role="bridge", name=name, instance=instance, stamp_ns=time.time_ns())
            )
        return (
            f"the new bridge never became ready (standby {info.get('standby')}, "
            f"commands {info.get('commands')}, states {info.get('states')})"
        )

    try:
        new, _instance, error = await _replace(
            sup, name, old, spec, timeout, driving, env={ENV_STANDBY: "1"}
        )
    finally:
        pub.close()
    if new is None:
        return {"ok": False, **error}
    after = await status_of(new.pid)
    sup._say(f"swapped bridge {name}: now pid {new.pid}")
    return {
        "ok": True,
        "name": name,
        "pid": new.pid,
        "entry": spec.entry,
        "params": spec.params,
        "mode": after.get("mode"),
        "watchdog_stops": int(after.get("stops_by_watchdog", "0")),
    }


def _swap_proof(name: str, instance: str, reports: list[ArbiterReport]) -> dict[str, Any]:
    """From the reports seen during a swap, of the arbiters that know ``name``: how many
    cycles, how many without a command or without ``name`` counted, and the cycle at
    which ``instance`` (the new process) was first counted."""
    mine = [r for r in reports if any(b.name == name for b in [*r.behaviors, *r.candidates])]
    handover = next(
        (
            r.seq
            for r in mine
            if any(
                b.name == name and b.instance == instance and b.status == "valid"
                for b in r.behaviors
            )
        ),
        None,
    )
    return {
        "cycles": len(mine),
        "cycles_without_command": sum(1 for r in mine if r.status != "ok"),
        "cycles_without_behavior": sum(
            1 for r in mine if not any(b.name == name and b.status == "valid" for b in r.behaviors)
        ),
        "handover_cycle": handover,
    }
