"""One host's supervised processes: spawning, log pumping, groups, restarts (layer 6).

:class:`Processes` holds the host's process slots (:class:`Child`, one per
deployment process; a restart reuses the slot) and starts each either as a direct
child in its own process group (so nothing is orphaned: PID 1 here does not
reap), or as a node of its group's process (:class:`GroupProc`, driven through
its stdin; :class:`MemberProc` stands for the node). Every child's output goes to
its own log file and, prefixed by its name, to the console.

Children are started with fork+exec (``asyncio.create_subprocess_exec``): no
Python code runs in the child before ``exec``, so the supervisor's open Zenoh
session is never duplicated into a child.

:meth:`Processes.tend` applies each slot's restart policy (exponential backoff,
``max_restarts`` since the last healthy period); the supervisor calls it every
0.1 s.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

from damn.control import (
    GROUP_EVENTS,
    ControlError,
    GroupRequest,
    NodeExited,
    StartNode,
    StopNode,
    encode,
)
from damn.deploy.spec import ProcessSpec
from damn.group import EVENT

EnvFor = Callable[[ProcessSpec | None, str | None], dict[str, str]]
"""A child's environment: for a process's spec, or (spec None) for the group process
whose Zenoh user is the second argument."""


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
        """One event line of the group process (:class:`~damn.control.NodeExited`: that
        node ended); a line that is no event is ignored."""
        try:
            ev = GROUP_EVENTS.decode(line)
        except ControlError:
            return
        if isinstance(ev, NodeExited) and ev.name in self.members:
            self.members.pop(ev.name).ended(ev.code)

    def send(self, request: GroupRequest) -> bool:
        """Write one request line to the group's stdin; False if it is gone."""
        stdin = self.proc.stdin
        if stdin is None or stdin.is_closing() or self.proc.returncode is not None:
            return False
        stdin.write(encode(request) + b"\n")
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


def tail(path: Path | None, lines: int) -> str:
    """The last ``lines`` lines of a log file ("" if there is none)."""
    if path is None or not path.exists():
        return ""
    return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])


class Processes:
    """Starts, restarts and stops one host's processes; says what it did in ``events``."""

    def __init__(
        self,
        env_for: EnvFor,
        *,
        log_dir: Path,
        echo: TextIO | None,
        root: Path | None,
    ) -> None:
        self.env_for = env_for
        self.log_dir = log_dir
        self.echo = echo
        self.root = root  # the children's working directory
        self.children: dict[str, Child] = {}
        self.groups: dict[str, GroupProc] = {}  # running group processes
        self.inflight: set[Proc] = set()  # started by a swap, not yet adopted
        self.events: list[str] = []  # what the supervisor said (restarts, swaps, ...)
        self.on_line: Callable[[str, str], None] | None = None
        self._group_locks: dict[str, asyncio.Lock] = {}

    def say(self, text: str) -> None:
        """Record (and echo) one thing the supervisor did."""
        self.events.append(text)
        if self.echo is not None:
            print(f"{'supervisor':>14} | {text}", file=self.echo, flush=True)

    def _line(self, name: str, text: str) -> None:
        if self.on_line is not None:
            self.on_line(name, text)
        elif self.echo is not None:
            print(f"{name:>14} | {text}", file=self.echo, flush=True)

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
                env=self.env_for(None, name),
                start_new_session=True,
                cwd=self.root,
            )
            group = GroupProc(name=name, proc=proc, log_path=self.log_dir / f"{name}.log")
            self.groups[name] = group
            assert proc.stdout is not None
            group.readers.append(asyncio.ensure_future(self._pump_group(group, proc.stdout)))
            self.say(f"group {name}: pid {proc.pid}")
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
                self._line(group.name, text)
        code = await group.proc.wait()
        if group.members:
            self.say(f"group {group.name} exited with {code}: {', '.join(group.members)} with it")
        group.lost(code)

    async def spawn(self, child: Child, extra_env: dict[str, str] | None = None) -> Proc:
        """Start ``child``'s process (a node of its group unless ``extra_env`` is given:
        a swap's replacement always runs in a process of its own)."""
        spec = child.spec
        if spec.group is not None and not extra_env:
            group = await self._group(spec.group)
            member = MemberProc(group, spec.name)
            group.members[spec.name] = member
            sent = group.send(StartNode(name=spec.name, entry=spec.entry, params=spec.params))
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
            env={**self.env_for(spec, None), **(extra_env or {})},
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
                self._line(name, line.decode(errors="replace").rstrip())

    async def start_child(self, name: str) -> Child:
        """(Re)start the process of slot ``name``."""
        child = self.children[name]
        child.proc = await self.spawn(child)
        child.started = time.monotonic()
        child.state = "running"
        child.exit_code = None
        child.wanted = True
        return child

    async def terminate(self, proc: Proc, grace: float = 5.0) -> int:
        """End ``proc`` (SIGTERM to its process group, SIGKILL after ``grace`` s); its code."""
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
        if member.returncode is None and member.group.send(StopNode(name=member.name)):
            try:
                return await asyncio.wait_for(member.wait(), grace)
            except TimeoutError:
                self.say(
                    f"{member.name} did not stop within {grace:g}s: "
                    f"ending its group {member.group.name}"
                )
                await self.terminate(member.group.proc)
        member.ended(-1)
        return await member.wait()

    async def stop_child(self, name: str) -> int | None:
        """Stop slot ``name``'s process for good (no restart); its exit code."""
        child = self.children[name]
        child.wanted = False
        child.state = "stopped"
        if child.proc is None:
            return None
        code = await self.terminate(child.proc)
        child.exit_code = code
        return code

    async def tend(self, now: float) -> None:
        """One pass of the restart policy at ``now`` (monotonic s): start what is due,
        reset the restart count of what ran ``healthy_s``, decide about what ended."""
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
                self.say(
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
                self.say(
                    f"{child.spec.name} exited with {proc.returncode}; "
                    f"restart {child.restarts}/{child.spec.max_restarts} in {delay:.1f}s"
                )
            else:
                child.state = "exited" if proc.returncode == 0 else "failed"
                self.say(f"{child.spec.name} exited with {proc.returncode} ({child.state})")

    async def terminate_all(self, last: Child | None) -> None:
        """End every process (``last``: not that one, the caller ends it after), the
        swaps' replacements and the group processes; nothing restarts them."""
        procs: list[Proc] = [
            c.proc
            for c in self.children.values()
            if isinstance(c.proc, asyncio.subprocess.Process) and c is not last
        ]
        procs += list(self.inflight)
        procs += [g.proc for g in self.groups.values()]  # each ends its nodes, bridges last
        for c in self.children.values():
            c.wanted = False
        await asyncio.gather(*(self.terminate(p) for p in procs), return_exceptions=True)

    async def drain(self) -> None:
        """After the processes ended: mark them stopped and let their log pumps finish."""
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
