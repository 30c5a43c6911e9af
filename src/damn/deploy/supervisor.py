"""The supervisor behind ``damn up`` (layer 6): one host's pieces, composed.

One supervisor per host starts that host's processes of a deployment, restarts
them by policy with exponential backoff, streams their output prefixed by name
and keeps one log file per process (:mod:`damn.deploy.processes`). With a hub,
its first child is the host's Zenoh router (``damn.deploy.router``; the hub
host's is the deployment's hub, which the other routers join), and every other
child, and the supervisor itself, is a client of it (the settings:
:mod:`damn.deploy.links`).

Processes of one ``group`` (in the deployment file) run as nodes of one group
process (:mod:`damn.group`): the supervisor starts that process once, then each
node through its stdin, and reads each node's end from its stdout. Each node keeps
its row in ``damn ps`` (its name, role, state, restarts, health; the group's pid),
restarts by its own policy, and a swap moves it out to a process of its own
(:mod:`damn.deploy.swap`).

The supervisor also watches the arbiters' reports (vote ages in ``damn ps``),
asks its processes for their health, and remembers the latest e-stop (answered on
``estop/state`` for late bridges). Control: it answers queries on
``damn/<ns>/agent/<host>/ctl`` (:mod:`damn.deploy.ctl`); local commands find it
through its run file (:mod:`damn.deploy.runfiles`).
"""

from __future__ import annotations

import asyncio
import os
import sys
import time
from pathlib import Path
from typing import Any, TextIO

import msgspec

from damn.bus import Bus
from damn.control import PsRow, Swap
from damn.deploy import router
from damn.deploy.ctl import ControlServer, control, ctl_key, format_ps
from damn.deploy.links import ROUTER_WAIT_S, HostLinks, free_port
from damn.deploy.processes import Child, GroupProc, MemberProc, Proc, Processes, tail
from damn.deploy.runfiles import read_run_file, run_dir, running_namespaces, write_run_file
from damn.deploy.spec import Deployment, ProcessSpec
from damn.deploy.swap import Swapper
from damn.messages import ArbiterReport, EStop, NodeStatus, encode
from damn.node import load_entry
from damn.settings import AuthSettings, ZenohSettings
from damn.topics import Topics
from damn.transport import Transport, open_zenoh

__all__ = [
    "ROUTER_WAIT_S",
    "Child",
    "GroupProc",
    "MemberProc",
    "Proc",
    "Supervisor",
    "control",
    "ctl_key",
    "format_ps",
    "free_port",
    "read_run_file",
    "run_dir",
    "running_namespaces",
    "write_run_file",
]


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
        # [security] and [security.tls] are read now: a bad file stops `damn up` at once
        self.links = HostLinks(dep, host, hub_port=hub_port, root=root)
        self.processes = Processes(
            lambda spec, user: self.env_for(spec, user=user),
            log_dir=self.log_dir,
            echo=echo,
            root=root,
        )
        self.swapper = Swapper(self.processes, self.topics, root)
        self.control_server = ControlServer(self)
        self.transport: Transport | None = None
        self.bus: Bus | None = None
        self._stopping = False
        self._done = asyncio.Event()
        self.vote_ages: dict[str, float] = {}
        self.reports: dict[str, ArbiterReport] = {}  # latest report per arbiter
        self.health: dict[str, str] = {}  # process -> "ok" or "degraded: ..." (its status)
        self._bg: list[asyncio.Task[Any]] = []

    # ------------------------------------------------------------------ the pieces' state

    @property
    def children(self) -> dict[str, Child]:
        """The host's process slots, by name."""
        return self.processes.children

    @property
    def groups(self) -> dict[str, GroupProc]:
        """The running group processes, by group name."""
        return self.processes.groups

    @property
    def events(self) -> list[str]:
        """What the supervisor said (restarts, swaps, ...), oldest first."""
        return self.processes.events

    @property
    def hub_endpoint(self) -> str | None:
        return self.links.hub_endpoint

    @property
    def router_endpoint(self) -> str | None:
        return self.links.router_endpoint

    def auth_for(self, user: str) -> AuthSettings | None:
        """With ``[security]``: ``user``'s credentials (its password from the secret)."""
        return self.links.auth_for(user)

    def child_settings(self, user: str | None = None) -> ZenohSettings:
        """The Zenoh settings of this host's children (see :meth:`HostLinks.child_settings`)."""
        return self.links.child_settings(user)

    def say(self, text: str) -> None:
        """Record (and echo) one thing the supervisor did."""
        self.processes.say(text)

    # ------------------------------------------------------------------ router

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
        address, port = self.links.router_address()
        loop = asyncio.get_running_loop()
        end = loop.time() + timeout
        while True:
            try:
                conn = asyncio.open_connection(address, port)
                _, writer = await asyncio.wait_for(conn, 0.5)
                writer.close()
                return
            except (OSError, TimeoutError):
                pass
            if child.proc.returncode is not None or loop.time() > end:
                await self.processes.terminate(child.proc)
                raise RuntimeError(
                    f"the router of host {self.host!r} did not come up on "
                    f"{self.router_endpoint}:\n{tail(child.log_path, 20)}"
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

    def role_of(self, spec: ProcessSpec) -> str:
        """The role ``spec``'s entry declares (``?`` if it cannot be loaded)."""
        try:
            return str(getattr(load_entry(spec.entry, self.root), "role", "node"))
        except ValueError:
            return "?"

    def add_child(self, name: str) -> Child:
        """A slot for the deployment's process ``name`` (KeyError if it has none)."""
        spec = self.dep.by_name(name)
        child = self.children[name] = Child(spec=spec, role=self.role_of(spec))
        return child

    async def start_child(self, name: str) -> Child:
        """(Re)start the process of slot ``name``."""
        return await self.processes.start_child(name)

    async def stop_child(self, name: str) -> int | None:
        """Stop slot ``name``'s process for good (no restart); its exit code."""
        return await self.processes.stop_child(name)

    # ------------------------------------------------------------------ main loop

    async def start(self) -> None:
        """Start this host's router (with a hub), join the bus, start every process."""
        self.log_dir.mkdir(parents=True, exist_ok=True)
        router_settings = self.links.router_settings(run_dir())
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
        self.swapper.bus = self.bus
        self.transport.queryable(ctl_key(self.topics, self.host), self.control_server.answer)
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
                child.role = self.role_of(spec)

    async def _monitor(self) -> None:
        while not self._stopping:
            await self.processes.tend(time.monotonic())
            await asyncio.sleep(0.1)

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
                self.say(f"E-STOP engaged by {msg.source}: {msg.reason or 'no reason given'}")
            else:
                self.say(f"e-stop released by {msg.source}")

    def ps_rows(self) -> list[PsRow]:
        """One row per process: role, name, host, pid, uptime, restarts, state, vote age."""
        now = time.monotonic()
        return [
            PsRow(
                name=child.spec.name,
                role=child.role,
                host=self.host,
                pid=child.pid,
                state=child.state,
                uptime_s=round(now - child.started, 1) if child.pid else None,
                restarts=child.restarts_total,
                exit_code=child.exit_code,
                last_vote_age_s=self.vote_ages.get(child.spec.name),
                health=self.health.get(child.spec.name, "-") if child.pid else "-",
                log=str(child.log_path) if child.log_path else None,
                group=child.spec.group,
            )
            for child in self.children.values()
        ]

    def ps(self) -> list[dict[str, Any]]:
        """:meth:`ps_rows` as the JSON objects ``damn ps --json`` prints."""
        rows: list[dict[str, Any]] = msgspec.to_builtins(self.ps_rows())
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
        """Replace ``name`` atomically: start the new process under the same name, wait
        until it works (its role's readiness probe, :mod:`damn.deploy.readiness`), then
        retire the old one; a new one not ready within ``timeout`` is ended and the
        old one stays. ``params`` are merged into the running ones
        (``replace_params``: they replace them all). One swap per name at a time.
        The reply (:data:`~damn.control.SwapReply`) as the JSON object ``damn swap
        --json`` prints; :attr:`swapper` gives it typed."""
        req = Swap(
            name=name, entry=entry, params=params, timeout=timeout, replace_params=replace_params
        )
        out: dict[str, Any] = msgspec.to_builtins(await self.swapper.swap(req))
        return out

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
        await self.processes.terminate_all(last)
        if self.transport is not None:
            self.transport.close()
            self.transport = None
        if last is not None and last.proc is not None:
            await self.processes.terminate(last.proc)
        await self.processes.drain()
