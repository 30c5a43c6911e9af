"""Test categories, the unit-test guard, and shared fixtures (ports, a Zenoh hub, processes).

Every test is in exactly one category, a marker: ``integration``, ``netns`` or
``peers`` when it (or its module's ``pytestmark``) says so, else ``unit``. A unit
test runs in this process and talks to no network: one that opens a Zenoh
session, starts a process or sends on an IP socket (connect, sendto: loopback
too) fails, naming what it did; ptys and Unix sockets are fine.
"""

from __future__ import annotations

import asyncio
import multiprocessing.process
import os
import signal
import socket
import subprocess
import sys
import sysconfig
import traceback
from collections.abc import AsyncIterator, Callable, Generator, Iterator
from pathlib import Path
from typing import Any

import pytest

from damn.settings import ZenohSettings
from damn.transport import MemoryNetwork, MemoryTransport, Transport, open_zenoh, zenoh_session

ROOT = Path(__file__).resolve().parent.parent

CATEGORIES = ("unit", "integration", "netns", "peers")


@pytest.hookimpl(tryfirst=True)  # before -m selects on the markers
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Mark every test ``unit`` unless it has another category; refuse two categories."""
    mixed = []
    for item in items:
        found = [c for c in CATEGORIES if item.get_closest_marker(c) is not None]
        if not found:
            item.add_marker(pytest.mark.unit)
        elif len(found) > 1:
            mixed.append(f"  {item.nodeid}: {', '.join(found)}")
    if mixed:
        raise pytest.UsageError(
            f"a test takes exactly one of the markers {', '.join(CATEGORIES)}:\n" + "\n".join(mixed)
        )


class _UnitGuard:
    """Notes what a unit test must not do, while one runs (set-up, call, tear-down).

    It only notes (the call goes on, so no code path changes); the test fails at the
    end of the phase, naming what it did and where."""

    def __init__(self) -> None:
        self.test: str | None = None
        self.seen: list[str] = []

    def wrap(
        self, owner: Any, name: str, what: str, when: Callable[..., bool] | None = None
    ) -> None:
        original = getattr(owner, name, None)
        if original is None:
            return

        def guarded(*args: Any, **kwargs: Any) -> Any:
            if self.test is not None and (when is None or when(*args, **kwargs)):
                self.seen.append(f"{what} ({_caller()})")
            return original(*args, **kwargs)

        setattr(owner, name, guarded)

    def check(self, item: pytest.Item) -> None:
        seen, self.seen = self.seen, []
        if seen:
            raise AssertionError(
                f"{item.nodeid} is a unit test, but it {'; '.join(dict.fromkeys(seen))}: "
                "mark it integration (or netns, peers), see tests/conftest.py"
            )


_LIBRARIES = tuple(
    Path(sysconfig.get_paths()[k]).resolve() for k in ("stdlib", "platstdlib", "purelib", "platlib")
)


def _caller() -> str:
    """The innermost frame outside Python's and the installed libraries' files and this
    one: the test's or the project's code that did it, as path:line."""
    for frame in reversed(traceback.extract_stack()[:-2]):
        path = Path(frame.filename).resolve()
        if frame.filename.startswith("<") or path == Path(__file__).resolve():
            continue
        if not any(path.is_relative_to(lib) for lib in _LIBRARIES):
            shown = path.relative_to(Path.cwd()) if path.is_relative_to(Path.cwd()) else path
            return f"{shown}:{frame.lineno}"
    return "in a library"


def _ip(sock: socket.socket, *args: Any) -> bool:
    return sock.family in (socket.AF_INET, socket.AF_INET6)


_GUARD = _UnitGuard()


def _warm_caches() -> None:
    """Build what a fresh machine builds on first use, before any test runs: matplotlib's
    font cache (its first import may run ``fc-list``), so no unit test is charged for it."""
    try:
        import matplotlib.font_manager  # noqa: F401  (the import builds the cache)
    except ImportError:  # the viz extra is not installed: its tests say so
        return


def pytest_configure(config: pytest.Config) -> None:
    _warm_caches()
    g = _GUARD
    g.wrap(zenoh_session.zenoh, "open", "opened a Zenoh session")
    g.wrap(subprocess.Popen, "_execute_child", "started a process")
    for name in ("fork", "forkpty", "posix_spawn", "posix_spawnp", "system"):
        g.wrap(os, name, "started a process")
    g.wrap(multiprocessing.process.BaseProcess, "start", "started a process")
    for name in ("connect", "connect_ex", "sendto"):
        g.wrap(socket.socket, name, "sent on an IP socket", _ip)


@pytest.hookimpl(wrapper=True)
def pytest_runtest_protocol(
    item: pytest.Item, nextitem: pytest.Item | None
) -> Generator[None, object, object]:
    unit = item.get_closest_marker("unit") is not None
    _GUARD.test, _GUARD.seen = (item.nodeid if unit else None), []
    try:
        return (yield)
    finally:
        _GUARD.test = None


@pytest.hookimpl(wrapper=True)
def pytest_runtest_setup(item: pytest.Item) -> Generator[None, object, object]:
    try:
        return (yield)
    finally:
        _GUARD.check(item)


@pytest.hookimpl(wrapper=True)
def pytest_runtest_call(item: pytest.Item) -> Generator[None, object, object]:
    try:
        return (yield)
    finally:
        _GUARD.check(item)


@pytest.hookimpl(wrapper=True)
def pytest_runtest_teardown(
    item: pytest.Item, nextitem: pytest.Item | None
) -> Generator[None, object, object]:
    try:
        return (yield)
    finally:
        _GUARD.check(item)


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def port() -> int:
    return free_port()


@pytest.fixture(params=["memory", pytest.param("zenoh", marks=pytest.mark.integration)])
async def transports(
    request: pytest.FixtureRequest, port: int
) -> AsyncIterator[Callable[[], Transport]]:
    """A factory of connected transports: in-memory, or Zenoh sessions on loopback."""
    made: list[Transport] = []
    if request.param == "memory":
        net = MemoryNetwork()

        def make() -> Transport:
            t = MemoryTransport(net)
            made.append(t)
            return t
    else:
        hub = open_zenoh(ZenohSettings.loopback(port, hub=True))
        made.append(hub)

        def make() -> Transport:
            t = open_zenoh(ZenohSettings.loopback(port))
            made.append(t)
            return t

    yield make
    for t in reversed(made):
        t.close()


def child_env(settings: ZenohSettings, ns: str = "test", **extra: str) -> dict[str, str]:
    """Environment for a child damn process on loopback."""
    env = dict(os.environ)
    env["DAMN_ZENOH"] = settings.to_env()
    env["DAMN_NS"] = ns
    env["PYTHONUNBUFFERED"] = "1"
    env.update(extra)
    return env


def terminate(proc: subprocess.Popen[bytes], timeout: float = 10.0) -> None:
    """End a process this test started, by its pid: SIGTERM, then SIGKILL if it has not
    exited within ``timeout``; reaped either way."""
    if proc.poll() is not None:
        return
    os.kill(proc.pid, signal.SIGTERM)
    try:
        proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=timeout)


class Procs:
    """Processes a test started; all are killed (by pid) and reaped at the end."""

    def __init__(self) -> None:
        self.procs: list[subprocess.Popen[bytes]] = []

    def start(self, args: list[str], env: dict[str, str], **kw: object) -> subprocess.Popen[bytes]:
        p = subprocess.Popen(
            [sys.executable, *args],
            env=env,
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            start_new_session=True,
            **kw,  # type: ignore[call-overload]
        )
        self.procs.append(p)
        return p

    def stop_all(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.kill()
        for p in self.procs:
            p.wait(timeout=10)
            if p.stdout is not None:
                p.stdout.close()


@pytest.fixture
def procs() -> Iterator[Procs]:
    ps = Procs()
    yield ps
    ps.stop_all()


async def wait_for(
    cond: Callable[[], bool], timeout: float = 10.0, what: str = "condition"
) -> None:
    """Poll ``cond`` until it holds; fail the test after ``timeout`` seconds."""
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout
    while not cond():
        if loop.time() > end:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.01)
