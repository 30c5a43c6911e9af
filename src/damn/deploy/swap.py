"""Hot swap: replace a running process so that the new one works before the old goes
(layer 6).

One protocol for every role (:meth:`Swapper.swap`): start the replacement under
the same name beside the old process, poll the role's readiness probe (a row of
:data:`damn.deploy.readiness.READINESS`) until it holds, then adopt the new
process and retire the old one. If the new one exits, or is not ready within the
timeout, it is ended and the old one keeps running. A role without a row (a
sensor, the mode manager, the router) is refused before anything starts.

A node of a group moves out to a process of its own: the replacement is a new
instance (``host:pid``), which the arbiters and bridges hand over to.
"""

from __future__ import annotations

import asyncio
import difflib
import socket
import time
from pathlib import Path
from typing import Any

from damn.bus import Bus
from damn.control import Refused, Swap, SwapFailed, SwapReply
from damn.deploy.entrycheck import check_entry
from damn.deploy.processes import Child, Processes, tail
from damn.deploy.readiness import READINESS, Readiness
from damn.deploy.spec import ProcessSpec
from damn.messages import NodeStatus
from damn.topics import Topics


def replacement_spec(
    old: ProcessSpec, entry: str | None, params: dict[str, Any] | None, replace_params: bool
) -> ProcessSpec:
    """The replacement of ``old``: ``entry`` (default: the same), ``params`` merged into
    the running ones (``replace_params``: replacing them; None: the same), no group."""
    if params is None:
        new_params = dict(old.params)
    elif replace_params:
        new_params = dict(params)
    else:
        new_params = {**old.params, **params}
    return old.model_copy(update={"entry": entry or old.entry, "params": new_params, "group": None})


class Swapper:
    """Swaps one host's processes, one swap per name at a time."""

    def __init__(self, procs: Processes, topics: Topics, root: Path | None) -> None:
        self.procs = procs
        self.topics = topics
        self.root = root
        self.bus: Bus | None = None  # set once the supervisor joined the bus
        self.swapping: set[str] = set()  # names with a swap in progress

    def require_bus(self) -> Bus:
        assert self.bus is not None, "a swap needs the bus: Supervisor.start() first"
        return self.bus

    async def query(self, key: str) -> list[NodeStatus]:
        """The statuses answering ``key``."""
        return await self.require_bus().query(key, NodeStatus, timeout=1.0)

    async def bridges(self) -> list[NodeStatus]:
        """Every vehicle or head bridge's status (their ``following_instance``, counters)."""
        return await self.require_bus().query(
            f"{self.topics.prefix}/node/bridge/*", NodeStatus, timeout=1.0
        )

    async def check(self, spec: ProcessSpec) -> str | None:
        """None if ``spec``'s entry imports in a checker process (with the environment
        its process would get), else why not: nothing is started for a broken module."""
        return await check_entry(spec.entry, self.root, self.procs.env_for(spec, None))

    async def swap(self, req: Swap, *, checked: bool = False) -> SwapReply:
        """Carry out ``req`` (see the module); the reply says how it went. A second
        swap of a name is refused while one runs. ``checked``: the caller already
        checked that the entry imports (:meth:`check`)."""
        if req.name in self.swapping:
            return Refused(error=f"a swap of {req.name!r} is already in progress")
        self.swapping.add(req.name)
        try:
            return await self._swap(req, checked)
        finally:
            self.swapping.discard(req.name)

    async def _swap(self, req: Swap, checked: bool) -> SwapReply:
        name = req.name
        old = self.procs.children.get(name)
        if old is None:
            close = difflib.get_close_matches(name, list(self.procs.children), n=1, cutoff=0.5)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            return Refused(error=f"no process named {name!r}{hint}")
        opener = READINESS.get(old.role)
        if opener is None:
            return Refused(error=f"{name!r} is a {old.role}: behaviors, arbiters and bridges swap")
        spec = replacement_spec(old.spec, req.entry, req.params, req.replace_params)
        broken = None if checked else await self.check(spec)
        if broken is not None:  # a broken module (SyntaxError...) must not reach a child
            return Refused(error=broken)
        probe = await opener(self, name, old)
        try:
            return await self._replace(name, old, spec, req.timeout, probe)
        finally:
            probe.close()

    async def _replace(
        self, name: str, old: Child, spec: ProcessSpec, timeout: float, probe: Readiness
    ) -> SwapReply:
        """Start ``spec`` beside ``old`` and poll ``probe`` until it holds, then adopt the
        new process and retire the old one; else end the new one, the old one stays."""
        procs = self.procs
        new = Child(spec=spec, role=old.role)
        new.proc = await procs.spawn(new, probe.env or None)
        new.started = time.monotonic()
        procs.inflight.add(new.proc)
        instance = f"{socket.gethostname()}:{new.proc.pid}"
        loop = asyncio.get_running_loop()
        end = loop.time() + timeout
        waiting = "it never answered"
        ok = False
        try:
            while loop.time() < end and new.proc.returncode is None:
                still = await probe.ready(new, instance)
                if still is None:
                    ok = True
                    break
                waiting = still
                await asyncio.sleep(probe.poll_s)
        except BaseException:  # cancelled mid-swap (shutdown): never leave the new one behind
            await asyncio.shield(procs.terminate(new.proc))
            raise
        finally:
            procs.inflight.discard(new.proc)
        if not ok:
            exited = new.proc.returncode
            await procs.terminate(new.proc)
            why = (
                f"the new process exited with {exited}"
                if exited is not None
                else f"{waiting}, within {timeout:.0f}s"
            )
            error = f"swap of {name!r} failed: {why}; the old one keeps running"
            log = tail(new.log_path, 15)
            proof = probe.failed(instance)
            if proof is None:
                return SwapFailed(error=error, log=log)
            return SwapFailed(
                error=error,
                log=log,
                cycles=proof.cycles,
                cycles_without_command=proof.cycles_without_command,
                cycles_without_behavior=proof.cycles_without_behavior,
                handover_cycle=proof.handover_cycle,
            )
        new.state = "running"
        procs.children[name] = new
        old.wanted = False
        if old.proc is not None:
            await procs.terminate(old.proc)
        reply, said = await probe.done(new, instance)
        procs.say(said)
        return reply
