"""Several nodes in one process, on one Zenoh session (a deployment's ``group``).

ROS 2's component containers are the model: the nodes of a group share one
interpreter (one import of numpy, msgspec and Zenoh, one event loop) and one
Zenoh session, and each keeps its own name, lifecycle (``setup``, ``run``,
``teardown``), liveliness token, status queryable, statistics and health. A
node whose ``run`` (or a task it spawned) raises ends alone: the others go on,
and the failure is logged and reported with the node's name.

The supervisor drives a group process through its standard streams (local, so it
works whatever the network does):

- stdin, one JSON object a line (:data:`damn.control.GroupRequest`): ``{"op":
  "start", "name": ..., "entry": ..., "params": {...}}`` starts a node, ``{"op":
  "stop", "name": ...}`` ends one (its ``teardown`` runs; a bridge commands a stop);
- stdout, one line per event, after :data:`EVENT` (:data:`damn.control.AnyGroupEvent`):
  ``{"event": "started", "name": ...}`` once the node is up, ``{"event": "exited",
  "name": ..., "code": 0|1|2, "error": "..."}`` once it ended (0: stopped or ``run``
  returned; 1: it failed; 2: it could not reach the bus).

End of stdin, or the supervisor's death (this process reparented), is the
supervisor lost: every node's :meth:`Node.supervisor_lost` runs (bridges first),
then the group ends. SIGTERM ends every node and then the process.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import sys
from typing import Any, TextIO

from damn.clock import SimClock
from damn.control import (
    GROUP,
    START_ATTEMPT,
    AnyGroupEvent,
    ControlError,
    Dispatch,
    GroupRequest,
    NodeExited,
    NodeStarted,
    StartAttempt,
    StartNode,
    StopNode,
    encode,
)
from damn.node import (
    ENV_SUPERVISOR_PID,
    Node,
    make_node,
    process_settings,
    reparented,
    serve,
    stop_on_signals,
)
from damn.settings import ZenohSettings
from damn.transport.base import Transport

log = logging.getLogger("damn.group")

EVENT = "@damn-group "
"""The prefix of an event line on a group process's stdout."""


class Group:
    """The nodes of one group process, on one transport (tests pass a memory one)."""

    def __init__(
        self,
        name: str,
        transport: Transport,
        *,
        sim_time: bool = False,
        events: TextIO | None = None,
    ) -> None:
        self.name = name
        self.transport = transport
        self.sim_time = sim_time
        self.events = events if events is not None else sys.stdout
        self.nodes: dict[str, Node] = {}
        self.tasks: dict[str, asyncio.Task[None]] = {}
        self._requests: Dispatch[GroupRequest, asyncio.Task[None] | None] = Dispatch(
            GROUP, {StartNode: self._start_node, StopNode: self._stop_node}
        )

    def emit(self, event: AnyGroupEvent) -> None:
        """Write one event line for the supervisor (after :data:`EVENT`)."""
        line = encode(event).decode()
        try:
            self.events.write(f"{EVENT}{line}\n")
            self.events.flush()
        except (OSError, ValueError):  # nobody reads any more (the supervisor died)
            pass

    def start(self, name: str, entry: str, params: dict[str, Any] | None = None) -> bool:
        """Start node ``name`` of class ``entry``; False (and an ``exited`` event) if it
        cannot be made or one of that name runs already."""
        if name in self.tasks:
            self.emit(NodeExited(name=name, code=1, error=f"{name!r} runs already in this group"))
            return False
        try:
            node = make_node(entry, name, params or {})
        except Exception as e:  # a bad entry or parameters end this node, not the group
            log.error("%s: cannot start %r: %s", self.name, name, e)
            self.emit(NodeExited(name=name, code=1, error=str(e)))
            return False
        self.nodes[name] = node
        self.tasks[name] = asyncio.get_running_loop().create_task(
            self._serve(node), name=f"node:{name}"
        )
        return True

    async def _serve(self, node: Node) -> None:
        code, error = 0, ""
        follow = self.sim_time and not node.clock_source
        up = asyncio.get_running_loop().create_task(self._announce(node))
        try:
            await serve(node, self.transport, clock=SimClock() if follow else None)
        except asyncio.CancelledError:
            pass  # stopped (by the supervisor, or the group ends)
        except ConnectionError as e:
            code, error = 2, str(e)
            node.log.error("%s %r: %s", node.role, node.name, e)
        except Exception as e:
            code, error = 1, f"{type(e).__name__}: {e}"
            node.log.exception("%s %r failed (group %s)", node.role, node.name, self.name)
        finally:
            up.cancel()
            self.tasks.pop(node.name, None)
            self.nodes.pop(node.name, None)
            self.emit(NodeExited(name=node.name, code=code, error=error))

    async def _announce(self, node: Node) -> None:
        await node.up.wait()
        self.emit(NodeStarted(name=node.name, role=node.role))

    async def stop(self, name: str) -> None:
        """End node ``name`` (its teardown runs) and wait until it has."""
        task = self.tasks.get(name)
        if task is None:
            return
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task

    async def stop_all(self) -> None:
        """End every node: the bridges last (they command the stop on their way out
        while the arbiters and behaviors are already gone)."""
        others = [n for n, node in self.nodes.items() if node.role != "bridge"]
        await asyncio.gather(*(self.stop(n) for n in others), return_exceptions=True)
        await asyncio.gather(*(self.stop(n) for n in list(self.tasks)), return_exceptions=True)

    def supervisor_lost(self) -> None:
        """The supervisor died: every node hears it, bridges first (they stop the vehicle)."""
        nodes = sorted(self.nodes.values(), key=lambda n: n.role != "bridge")
        for node in nodes:
            with contextlib.suppress(Exception):
                node.supervisor_lost()

    def request(self, line: str) -> asyncio.Task[None] | None:
        """Carry out one stdin request line (:data:`~damn.control.GroupRequest`); a bad
        one is logged and changes nothing, and a bad start request whose name can be
        read ends that node (an ``exited`` event), so the supervisor does not wait."""
        try:
            return self._requests(line)
        except ControlError as e:
            log.error("%s: bad request %r: %s", self.name, line[:200], e)
        try:
            attempt = START_ATTEMPT.decode(line)
        except ControlError:
            return None
        if isinstance(attempt, StartAttempt):
            self.emit(NodeExited(name=attempt.name, code=1, error="bad start request"))
        return None

    def _start_node(self, req: StartNode) -> None:
        self.start(req.name, req.entry, req.params or {})

    def _stop_node(self, req: StopNode) -> asyncio.Task[None]:
        return asyncio.get_running_loop().create_task(self.stop(req.name))


async def _stdin_lines() -> asyncio.StreamReader:
    loop = asyncio.get_running_loop()
    reader = asyncio.StreamReader()
    await loop.connect_read_pipe(lambda: asyncio.StreamReaderProtocol(reader), sys.stdin)
    return reader


async def _follow_requests(group: Group, reader: asyncio.StreamReader) -> None:
    """Until stdin ends (the supervisor closed it or died)."""
    pending: set[asyncio.Task[None]] = set()
    while True:
        line = await reader.readline()
        if not line:
            return
        task = group.request(line.decode(errors="replace").strip())
        if task is not None:
            pending.add(task)
            task.add_done_callback(pending.discard)


def run_group(
    name: str, settings: ZenohSettings | None = None, *, sim_time: bool | None = None
) -> int:
    """Run a group process: one Zenoh session, the nodes the supervisor starts on stdin."""
    import uvloop

    from damn.transport import open_zenoh

    settings, sim_time = process_settings(settings, sim_time)

    async def main() -> None:
        loop = asyncio.get_running_loop()
        me = asyncio.current_task()
        assert me is not None
        stop_on_signals(me, f"group {name}: ")
        transport = open_zenoh(settings)
        group = Group(name, transport, sim_time=bool(sim_time))
        waits = [loop.create_task(_follow_requests(group, await _stdin_lines()))]
        if os.environ.get(ENV_SUPERVISOR_PID, "").isdigit():
            waits.append(loop.create_task(reparented(int(os.environ[ENV_SUPERVISOR_PID]))))
        log.info("group %r up (pid %d)", name, os.getpid())
        try:
            await asyncio.wait(waits, return_when=asyncio.FIRST_COMPLETED)
            log.error("group %r: the supervisor died: shutting down", name)
            group.supervisor_lost()
        finally:
            for w in waits:
                w.cancel()
            await group.stop_all()
            transport.close()
            log.info("group %r stopped", name)

    try:
        uvloop.run(main())
    except (asyncio.CancelledError, KeyboardInterrupt):
        pass
    except ConnectionError as e:
        log.error("group %s: %s", name, e)
        return 2
    except Exception:
        log.exception("group %s failed", name)
        return 1
    return 0


if __name__ == "__main__":  # python -m damn.group NAME (what the supervisor starts)
    if len(sys.argv) != 2:
        sys.exit("usage: python -m damn.group NAME")
    sys.exit(run_group(sys.argv[1]))
