"""The node runtime: one process, one bus session (layer 4).

Lifecycle of a :class:`Node` (``py_trees`` style, each hook says *when*):

1. ``__init__`` — pure configuration; no bus, no I/O ("no robot around").
2. ``setup()`` — called once after the node joined the bus (its liveliness
   token ``damn/<ns>/alive/<role>/<name>`` is declared and, on simulated time,
   the first clock tick arrived). Declare publishers and subscriptions here.
3. ``run()`` — the node's main coroutine; returning ends the process.
4. ``teardown()`` — called once on the way out (SIGTERM, SIGINT, ``run``
   returned or raised), before the session closes.

:func:`run_node` is the synchronous entry point of a process: uvloop, signal
handlers for graceful shutdown, and the Zenoh session. :func:`serve` is the
async core, usable with any transport (tests pass a memory transport).
"""

from __future__ import annotations

import asyncio
import contextlib
import importlib
import importlib.util
import logging
import os
import signal
import socket
import sys
from collections.abc import AsyncIterator, Awaitable, Callable, Coroutine
from pathlib import Path
from typing import Any, ClassVar

import msgspec

from damn.bus import Bus, Statistics
from damn.clock import Clock, Rate, SimClock, SystemClock
from damn.messages import ClockTick, NodeStatus
from damn.settings import ZenohSettings
from damn.topics import Topics, check_name
from damn.transport.base import Transport
from damn.wiring import Wiring

log = logging.getLogger("damn.node")

ENV_NS = "DAMN_NS"
ENV_SUPERVISOR_PID = "DAMN_SUPERVISOR_PID"
"""Set by the supervisor for its children: the pid of their parent, the supervisor."""
ENV_SIM_TIME = "DAMN_SIM_TIME"


class Node:
    """Base class of every damn process (behaviors, arbiters, bridges, ...)."""

    role: ClassVar[str] = "node"
    #: True for the process that *publishes* the simulated clock (it never follows it).
    clock_source: ClassVar[bool] = False
    #: How long it keeps running after its supervisor died (the host's router: > 0).
    linger_s: ClassVar[float] = 0.0

    def __init__(self, name: str, *, ns: str | None = None) -> None:
        self.name = check_name(name)
        self.ns = check_name(ns if ns is not None else os.environ.get(ENV_NS, "default"), "ns")
        self.topics = Topics(self.ns)
        self.log = logging.getLogger(f"damn.{self.role}.{self.name}")
        self.stats = Statistics()
        # Which process this is ("host:pid"): votes and commands carry it, so a receiver
        # tells two processes of the same name apart (a hot swap).
        self.instance = f"{socket.gethostname()}:{os.getpid()}"
        self._bus: Bus | None = None
        self._clock: Clock | None = None
        self._tasks: set[asyncio.Task[Any]] = set()
        self._failure: BaseException | None = None
        self._failed = asyncio.Event()
        self.up = asyncio.Event()  # set once the node joined the bus and ran setup()
        self.rates: list[Rate] = []
        self.started_ns = 0

    # ------------------------------------------------------------------ runtime-provided

    @property
    def bus(self) -> Bus:
        """The node's bus (available from ``setup`` on)."""
        if self._bus is None:
            raise RuntimeError(f"{self.name}: bus not available before setup()")
        return self._bus

    @property
    def clock(self) -> Clock:
        """The node's clock: system time, or the simulator's on simulated time."""
        if self._clock is None:
            raise RuntimeError(f"{self.name}: clock not available before setup()")
        return self._clock

    @property
    def failure(self) -> BaseException | None:
        """The exception that ended one of this node's tasks, if any (it ends the node)."""
        return self._failure

    def spawn(
        self, coro: Coroutine[Any, Any, Any], *, name: str | None = None
    ) -> asyncio.Task[Any]:
        """Run ``coro`` as a task owned by this node (cancelled at shutdown).

        An exception in the task ends the node (it is logged and re-raised by
        :func:`serve`), so failures are never silent.
        """
        task = asyncio.get_running_loop().create_task(coro, name=name)
        self._tasks.add(task)
        task.add_done_callback(self._task_done)
        return task

    def _task_done(self, task: asyncio.Task[Any]) -> None:
        self._tasks.discard(task)
        if not task.cancelled() and task.exception() is not None:
            self._failure = task.exception()
            self._failed.set()

    async def every(self, hz: float, fn: Callable[[], Awaitable[None] | None]) -> None:
        """Call ``fn`` at ``hz`` on the node's clock, forever, without drift."""
        rate = Rate(self.clock, hz)
        self.rates.append(rate)
        while True:
            await rate.tick()
            result = fn()
            if result is not None:
                await result

    def status(self) -> NodeStatus:
        """This process as a NodeStatus (answered on ``damn/<ns>/node/<role>/<name>``)."""
        stats = self.stats.as_dict()
        if self.rates:
            stats["loop_overruns"] = sum(r.stats.overruns for r in self.rates)
            stats["loop_lag_max_us"] = int(max(r.stats.max_lag_s for r in self.rates) * 1e6)
        return NodeStatus(
            name=self.name,
            role=self.role,
            host=socket.gethostname(),
            pid=os.getpid(),
            started_ns=self.started_ns,
            stats=stats,
            info={**self.info(), "health": self.health()},
        )

    # ------------------------------------------------------------------ hooks

    def info(self) -> dict[str, str]:
        """Extra key/values for this node's status (override to add)."""
        return {}

    def health(self) -> str:
        """``ok``, or ``degraded: <why>`` (e.g. a message of the wrong type on a key)."""
        why = self.stats.degraded
        return f"degraded: {why}" if why else "ok"

    def wiring(self) -> Wiring:
        """What this node publishes and subscribes, from its configuration alone
        (called before ``setup``, offline, by ``damn check``; override to declare)."""
        return Wiring()

    async def setup(self) -> None:
        """Called once after joining the bus, before :meth:`run`."""

    async def run(self) -> None:
        """The main coroutine; the default waits until shutdown."""
        await asyncio.Event().wait()

    async def teardown(self) -> None:
        """Called once on shutdown, before the session closes."""

    def supervisor_lost(self) -> None:
        """Called when the supervisor that started this process died (the node then
        shuts down: no orphan keeps running). Bridges override it to stop first."""
        self.log.error("the supervisor died: shutting down")


@contextlib.asynccontextmanager
async def open_node(
    node: Node, transport: Transport, *, clock: Clock | None = None
) -> AsyncIterator[Node]:
    """Bring ``node`` up on ``transport`` and yield it; take it down on exit.

    Gives the node its bus and clock (following the simulated clock when
    ``clock`` is a :class:`SimClock`), declares its status queryable and its
    liveliness token, and calls ``setup``; on exit cancels its tasks, calls
    ``teardown`` and undeclares what it declared. The node's ``run`` is not
    called: :func:`serve` does that, and :class:`damn.testing.Lockstep` calls
    the node's cycle methods itself. The transport is not closed here.
    """
    node._bus = Bus(transport, node.stats)
    node._clock = clock if clock is not None else SystemClock()
    token = None
    status_q = None
    clock_sub = None
    try:
        if isinstance(node._clock, SimClock):
            sim = node._clock
            clock_sub = node.bus.subscribe(node.topics.clock, ClockTick, delivery="latest")
            _, first = await clock_sub.recv()
            sim.set(first.stamp_ns)

            async def follow() -> None:
                while True:
                    _, tick = await clock_sub.recv()
                    sim.set(tick.stamp_ns)

            node.spawn(follow(), name="sim-clock")
        node.started_ns = node.clock.now_ns()
        status_enc = msgspec.msgpack.Encoder()
        status_q = transport.queryable(
            node.topics.node(node.role, node.name),
            lambda _key, _payload: status_enc.encode(node.status()),
        )
        # The token last: whoever sees it alive can already query the status.
        token = transport.declare_token(node.topics.alive(node.role, node.name))
        await node.setup()
        node.log.info(
            "%s %r up in namespace %r (pid %d%s)",
            node.role,
            node.name,
            node.ns,
            os.getpid(),
            ", simulated time" if isinstance(node._clock, SimClock) else "",
        )
        node.up.set()
        yield node
    finally:
        for task in list(node._tasks):
            task.cancel()
        if node._tasks:
            await asyncio.gather(*node._tasks, return_exceptions=True)
        try:
            await node.teardown()
        finally:
            if status_q is not None:
                status_q.close()
            if token is not None:
                token.close()
                node.log.info("%s %r stopped", node.role, node.name)
            if clock_sub is not None:
                clock_sub.close()


async def serve(node: Node, transport: Transport, *, clock: Clock | None = None) -> None:
    """Run ``node`` on ``transport`` until ``run`` returns or the task is cancelled.

    :func:`open_node`, then the node's ``run``; a failure of ``run`` or of a
    task the node spawned ends it and is re-raised. The transport is not closed here.
    """
    async with open_node(node, transport, clock=clock):
        main = asyncio.ensure_future(node.run())
        failed = asyncio.ensure_future(node._failed.wait())
        try:
            await asyncio.wait({main, failed}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            failed.cancel()
            if not main.done():
                main.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await main
        if main.done() and not main.cancelled():
            main.result()  # re-raise run()'s exception
        if node._failure is not None:
            raise node._failure


async def reparented(supervisor_pid: int, period_s: float = 0.1) -> None:
    """Return once the supervisor that started this process is gone: this process was
    reparented (its parent pid changed). Local, so a network cut between hosts never
    looks like a supervisor's death."""
    while os.getppid() == supervisor_pid:  # noqa: ASYNC110  no event tells a process it was reparented: getppid() is polled
        await asyncio.sleep(period_s)


async def _watch_supervisor(node: Node, supervisor_pid: int, period_s: float = 0.1) -> None:
    """Return once the supervisor is gone (:func:`reparented`); the node's
    :meth:`Node.supervisor_lost` runs first, then it lingers :attr:`Node.linger_s`."""
    await reparented(supervisor_pid, period_s)
    node.supervisor_lost()
    await asyncio.sleep(node.linger_s)


def stop_on_signals(task: asyncio.Task[Any], what: str = "") -> None:
    """SIGTERM and SIGINT cancel ``task``, once: a second signal (Ctrl-C twice, or
    ``timeout`` signalling both the process and its group) must not cancel the
    shutdown that the first one started, which would leave children running."""
    loop = asyncio.get_running_loop()
    cancelled = False

    def stop() -> None:
        nonlocal cancelled
        if cancelled:
            log.warning("%sstopping already: wait for the shutdown to finish", what)
            return
        cancelled = True
        task.cancel()

    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop)


def configure_logging() -> None:
    """Log to stderr with the level in ``DAMN_LOG`` (default INFO)."""
    level = os.environ.get("DAMN_LOG", "INFO").upper()
    logging.basicConfig(
        level=getattr(logging, level, logging.INFO),
        format="%(asctime)s %(levelname)-7s %(name)s: %(message)s",
        stream=sys.stderr,
    )


def process_settings(
    settings: ZenohSettings | None, sim_time: bool | None
) -> tuple[ZenohSettings, bool]:
    """A damn process's start: logging configured; ``settings`` (default ``DAMN_ZENOH``)
    and ``sim_time`` (default ``DAMN_SIM_TIME=1``) resolved."""
    configure_logging()
    if settings is None:
        settings = ZenohSettings.from_env()
    if sim_time is None:
        sim_time = os.environ.get(ENV_SIM_TIME, "") == "1"
    return settings, sim_time


def run_node(
    node: Node,
    settings: ZenohSettings | None = None,
    *,
    sim_time: bool | None = None,
) -> int:
    """Run ``node`` as this process's main, over Zenoh. Returns an exit code.

    SIGTERM and SIGINT cancel the node, which runs ``teardown`` and closes the
    Zenoh session before returning 0. ``settings`` default to ``DAMN_ZENOH``;
    ``sim_time`` defaults to ``DAMN_SIM_TIME=1``.
    """
    import uvloop

    from damn.transport import open_zenoh

    settings, sim_time = process_settings(settings, sim_time)

    async def main() -> None:
        loop = asyncio.get_running_loop()
        task = asyncio.current_task()
        assert task is not None
        stop_on_signals(task, f"{node.role} {node.name}: ")
        transport = open_zenoh(settings)
        watch = None
        if os.environ.get(ENV_SUPERVISOR_PID, "").isdigit():
            watch = loop.create_task(_watch_supervisor(node, int(os.environ[ENV_SUPERVISOR_PID])))
            watch.add_done_callback(lambda t: None if t.cancelled() else task.cancel())
        try:
            follow = sim_time and not node.clock_source
            await serve(node, transport, clock=SimClock() if follow else None)
        finally:
            if watch is not None:
                watch.cancel()
            transport.close()

    try:
        uvloop.run(main())
    except asyncio.CancelledError:
        pass
    except KeyboardInterrupt:
        pass
    except ConnectionError as e:  # nobody at the endpoint in client mode: one line
        log.error("%s %s: %s", node.role, node.name, e)
        return 2
    except Exception:
        log.exception("%s %s failed", node.role, node.name)
        return 1
    return 0


def load_entry(entry: str, base: Path | None = None) -> Any:
    """Resolve ``package.module:Name`` or ``path/to/file.py:Name`` to the object.

    Modules are looked up from the working directory too (where a project's
    ``behaviors/`` live); a relative file path is taken from ``base`` if given.
    """
    if ":" not in entry:
        raise ValueError(f"entry {entry!r} must be 'module:Name' or 'path/file.py:Name'")
    target, _, attr = entry.rpartition(":")
    cwd = os.getcwd()
    if cwd not in sys.path:
        sys.path.append(cwd)
    if target.endswith(".py"):
        path = Path(target)
        if base is not None and not path.is_absolute():
            path = base / path
        if not path.is_file():
            raise ValueError(f"entry file {target!r} does not exist")
        mod_name = f"_damn_entry_{path.stem}"
        spec = importlib.util.spec_from_file_location(mod_name, path)
        if spec is None or spec.loader is None:
            raise ValueError(f"cannot load {target!r}")
        module = importlib.util.module_from_spec(spec)
        sys.modules[mod_name] = module
        spec.loader.exec_module(module)
    else:
        try:
            module = importlib.import_module(target)
        except ImportError as e:
            raise ValueError(f"cannot import {target!r}: {e}") from e
    try:
        return getattr(module, attr)
    except AttributeError:
        raise ValueError(f"{target!r} has no attribute {attr!r}") from None


def check_params(cls: type, params: dict[str, Any]) -> None:
    """Check ``params`` against the type hints of the constructors of ``cls`` and its
    bases (lax: ``"2"`` is an int); raise ValueError naming the first bad one, e.g.
    ``rate_hz: Input should be a valid number (got 'fast')``. Hints that cannot be
    resolved or checked are left to the constructor."""
    import typing

    from pydantic import TypeAdapter, ValidationError

    hints: dict[str, Any] = {}
    for klass in reversed(cls.__mro__):
        init = klass.__dict__.get("__init__")
        if init is None:
            continue
        try:
            hints.update(typing.get_type_hints(init))
        except Exception:  # names only importable for type checkers: skip this class
            continue
    for name, value in params.items():
        hint = hints.get(name)
        if hint is None or hint is Any:
            continue
        try:
            adapter: TypeAdapter[Any] = TypeAdapter(hint)
        except Exception:  # a type pydantic cannot describe: the constructor checks it
            continue
        try:
            adapter.validate_python(value)
        except ValidationError as e:
            raise ValueError(f"{name}: {e.errors()[0]['msg']} (got {value!r})") from None


def make_node(
    entry: str, name: str, params: dict[str, Any] | None = None, base: Path | None = None
) -> Node:
    """Instantiate the Node class named by ``entry`` with ``name`` and ``params``
    (a relative ``file.py:Class`` entry is taken from ``base`` if given)."""
    cls = load_entry(entry, base)
    if not (isinstance(cls, type) and issubclass(cls, Node)):
        raise ValueError(f"{entry!r} is not a damn Node subclass")
    check_params(cls, params or {})
    try:
        return cls(name, **(params or {}))
    except TypeError as e:
        raise ValueError(f"bad parameters for {entry}: {e}") from e
