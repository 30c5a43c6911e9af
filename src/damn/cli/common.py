"""What every ``damn`` command shares: the app, the connection options, the helpers.

The Typer ``app`` and its callback (``--connect``, ``--listen``, ``--mode``,
``--no-multicast``, ``--ns``), which fills the global settings ``G``; and the
helpers the command modules use: ``fail`` (a clear error, no traceback),
``settings`` and ``client_settings`` (which Zenoh settings to open),
``run_async`` (uvloop, quiet on Ctrl-C) and ``parse_params`` (``--param`` /
``--params``).
"""

from __future__ import annotations

import asyncio
import json
import os
from collections.abc import Awaitable, Callable
from typing import Annotated, Any, TypeVar

import typer
from pydantic import ValidationError

from damn.settings import ZenohSettings
from damn.topics import Topics

app = typer.Typer(
    name="damn",
    help="DAMN: behaviors vote, arbiters fuse, the vehicle drives.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

T = TypeVar("T")


class _Globals:
    settings: ZenohSettings | None = None
    ns: str = "default"
    # The namespace the user asked for (--ns, else DAMN_NS), None when neither: it
    # replaces a deployment file's own namespace (check, up, demo, ...).
    ns_given: str | None = None


G = _Globals()


def fail(message: str, code: int = 2) -> None:
    """Print a clear error and exit (never a traceback for user mistakes)."""
    typer.secho(f"error: {message}", err=True, fg=typer.colors.RED)
    raise typer.Exit(code)


@app.callback()
def _main(
    connect: Annotated[
        list[str] | None,
        typer.Option("--connect", "-e", help="Endpoint to connect to (repeatable)."),
    ] = None,
    listen: Annotated[
        list[str] | None, typer.Option("--listen", "-l", help="Endpoint to listen on (repeatable).")
    ] = None,
    mode: Annotated[str | None, typer.Option(help="Zenoh mode: peer, client or router.")] = None,
    no_multicast: Annotated[
        bool, typer.Option("--no-multicast", help="Turn multicast scouting off.")
    ] = False,
    ns: Annotated[
        str | None,
        typer.Option(
            "--ns",
            help="Namespace (default: DAMN_NS, else the one deployment running here, else "
            "'default'); with a deployment file (check, up, demo), it replaces the file's.",
        ),
    ] = None,
) -> None:
    base = ZenohSettings.from_env()
    update: dict[str, Any] = {}
    if connect:
        update["connect"] = connect
    if listen:
        update["listen"] = listen
    if mode:
        update["mode"] = mode
    if no_multicast:
        update["multicast_scouting"] = False
    try:
        G.settings = ZenohSettings.model_validate({**base.model_dump(), **update})
    except ValidationError as e:  # one line naming the option, no documentation URL
        fail(
            "; ".join(
                f"--{'.'.join(str(x) for x in err['loc'][:1])}: {err['msg']}" for err in e.errors()
            )
        )
    try:
        G.ns_given = ns or os.environ.get("DAMN_NS") or None
        G.ns = G.ns_given or _local_namespace() or "default"
        Topics(G.ns)
    except ValueError as e:
        fail(str(e))


def _local_namespace() -> str | None:
    """The namespace of the one deployment `damn up` runs on this machine, if exactly one
    does (so `damn ps` after `damn up deployments/demo.toml` finds ``demo``)."""
    from damn.deploy.supervisor import running_namespaces

    running = running_namespaces()
    return running[0] if len(running) == 1 else None


def settings() -> ZenohSettings:
    return G.settings if G.settings is not None else ZenohSettings.from_env()


def explicit_connection() -> bool:
    """Whether the user said where to connect (``--connect`` or ``DAMN_ZENOH``): then no
    run file decides it."""
    return bool(settings().connect or os.environ.get("DAMN_ZENOH"))


def client_settings(ns: str | None = None) -> ZenohSettings:
    """Settings for a short-lived client: a client of this host's router when a
    deployment of namespace ``ns`` (default: ``--ns``) runs here (so it works while
    other hosts are unreachable)."""
    from damn.deploy.supervisor import read_run_file

    st = settings()
    info = read_run_file(ns or G.ns)
    router = info and (info.get("router") or info.get("hub"))
    if router and not explicit_connection():
        # With [security], the run file (0600) carries this host's cli@<host> credentials
        # and, with [security.tls], the host's certificate files.
        saved = (info.get("settings") or {}) if info else {}
        return ZenohSettings.model_validate(
            {
                "mode": "client",
                "multicast_scouting": False,
                "connect": [router],
                "auth": saved.get("auth"),
                "tls": saved.get("tls"),
            }
        )
    return st


def run_async(main: Callable[[], Awaitable[T]]) -> T:
    """Run ``main`` on uvloop; Ctrl-C / SIGTERM end it quietly."""
    import uvloop

    async def wrapper() -> T:
        from damn.node import stop_on_signals

        task = asyncio.current_task()
        assert task is not None
        stop_on_signals(task)  # once: a second Ctrl-C must not cut `damn up`'s shutdown short
        return await main()

    try:
        return uvloop.run(wrapper())
    except (asyncio.CancelledError, KeyboardInterrupt):
        raise typer.Exit(0) from None
    except ConnectionError as e:  # no router at --connect, in client mode: one line
        fail(str(e))
        raise  # unreachable: fail() exits


def parse_params(param: list[str] | None, params_json: str | None) -> dict[str, Any]:
    out: dict[str, Any] = {}
    if params_json:
        try:
            loaded = json.loads(params_json)
        except json.JSONDecodeError as e:
            fail(f"--params is not JSON: {e}")
        if not isinstance(loaded, dict):
            fail("--params must be a JSON object")
        out.update(loaded)
    for item in param or []:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            fail(f"--param {item!r} must be KEY=VALUE")
        try:
            out[key] = json.loads(raw)
        except json.JSONDecodeError:
            out[key] = raw
    return out


def unknown(what: str, name: str, known: list[str]) -> None:
    """Exit 2 with one line: ``name`` is no known ``what``, and the closest known one."""
    import difflib

    close = difflib.get_close_matches(name, known, n=1, cutoff=0.5)
    hint = f"; did you mean {close[0]!r}?" if close else ""
    fail(f"unknown {what} {name!r} (known: {', '.join(sorted(known)) or 'none'}){hint}")


def require_namespace() -> None:
    """Exit 2 if no namespace was given and several deployments run here: a command
    that asks a running deployment must not guess (it would ask ``default``)."""
    from damn.deploy.supervisor import running_namespaces

    if G.ns_given:
        return
    running = running_namespaces()
    if len(running) > 1:
        fail(f"{len(running)} deployments run here ({', '.join(running)}): pass --ns NAME")
