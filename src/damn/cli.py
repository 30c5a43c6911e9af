"""The ``damn`` command (layer 6).

Connection options come first and apply to every subcommand::

    damn --connect tcp/192.168.1.10:7447 --ns rover1 echo 'damn/rover1/cmd/**'

Without options, a command joins in peer mode with multicast scouting (one
laptop, no router), or with the settings in ``DAMN_ZENOH`` when set.
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import sys
import time
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Annotated, Any, TypeVar

import typer

from damn.settings import ZenohSettings
from damn.topics import Topics
from damn.version import __version__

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
        str | None, typer.Option("--ns", help="Namespace (default: DAMN_NS or 'default').")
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
        G.ns = ns or os.environ.get("DAMN_NS", "default")
        Topics(G.ns)
    except ValueError as e:
        fail(str(e))


def settings() -> ZenohSettings:
    return G.settings if G.settings is not None else ZenohSettings.from_env()


def run_async(main: Callable[[], Awaitable[T]]) -> T:
    """Run ``main`` on uvloop; Ctrl-C / SIGTERM end it quietly."""
    import uvloop

    async def wrapper() -> T:
        loop = asyncio.get_running_loop()
        task = asyncio.current_task()
        assert task is not None
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, task.cancel)
        return await main()

    try:
        return uvloop.run(wrapper())
    except (asyncio.CancelledError, KeyboardInterrupt):
        raise typer.Exit(0) from None


@app.command()
def version() -> None:
    """Print the versions of damn and of its wire schema."""
    from damn.messages import SCHEMA_VERSION

    typer.echo(f"damn {__version__} (wire schema v{SCHEMA_VERSION})")


def _parse_params(param: list[str] | None, params_json: str | None) -> dict[str, Any]:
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


@app.command()
def run(
    entry: Annotated[
        str, typer.Argument(help="module:Class or path/file.py:Class of a damn Node.")
    ],
    name: Annotated[str, typer.Option("--name", "-n", help="Process name (unique per role).")],
    param: Annotated[
        list[str] | None, typer.Option("--param", "-p", help="KEY=VALUE (value parsed as JSON).")
    ] = None,
    params: Annotated[str | None, typer.Option(help="All parameters as one JSON object.")] = None,
    sim_time: Annotated[
        bool, typer.Option("--sim-time", help="Follow the simulator's clock topic.")
    ] = False,
) -> None:
    """Run one node (behavior, arbiter, bridge, ...) as this process."""
    from damn.node import make_node, run_node

    values = _parse_params(param, params)
    values.setdefault("ns", G.ns)
    try:
        node = make_node(entry, name, values)
    except ValueError as e:
        fail(str(e))
    code = run_node(node, settings(), sim_time=sim_time or None)
    raise typer.Exit(code)


@app.command()
def echo(
    keyexpr: Annotated[
        str, typer.Argument(help="Key expression, e.g. 'damn/default/cmd/**'.")
    ] = "damn/**",
    count: Annotated[
        int, typer.Option("--count", "-c", help="Stop after N messages (0: never).")
    ] = 0,
    raw: Annotated[
        bool, typer.Option(help="Print float32 arrays as lists (default: summary).")
    ] = False,
) -> None:
    """Print damn messages live, decoded, one JSON object per line (like ``ros2 topic echo``)."""
    from damn.messages import ANY_CODEC, WireError, to_builtins
    from damn.transport import open_zenoh

    async def main() -> None:
        transport = open_zenoh(settings())
        try:
            sub = transport.subscribe(keyexpr, capacity=100_000)
            seen = 0
            while count == 0 or seen < count:
                key, data = await sub.inbox.recv()
                try:
                    msg = ANY_CODEC.decode(data)
                except WireError as e:
                    typer.echo(json.dumps({"key": key, "error": e.reason, "detail": e.detail}))
                    continue
                body = to_builtins(msg)
                if not raw:
                    body = _summarize(body)
                typer.echo(json.dumps({"key": key, **body}))
                seen += 1
        finally:
            transport.close()

    run_async(main)


def _summarize(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _summarize(v) for k, v in obj.items()}
    if isinstance(obj, list) and len(obj) > 8 and all(isinstance(x, float) for x in obj):
        peak = max(range(len(obj)), key=obj.__getitem__)
        return {"n": len(obj), "min": min(obj), "max": max(obj), "argmax": peak}
    if isinstance(obj, list):
        return [_summarize(v) for v in obj]
    return obj


@app.command()
def pub(
    key: Annotated[str, typer.Argument(help="Concrete key to publish on.")],
    message: Annotated[str, typer.Argument(help="The message as JSON, with its 'type' tag.")],
    repeat: Annotated[int, typer.Option(help="How many times to publish.")] = 1,
    rate: Annotated[float, typer.Option(help="Publications per second when repeating.")] = 10.0,
    delay: Annotated[
        float, typer.Option(help="Seconds to wait for routes before the first publication.")
    ] = 0.5,
) -> None:
    """Publish one damn message from JSON (arrays as lists of floats)."""
    from damn.messages import WireError, encode, from_builtins
    from damn.transport import open_zenoh

    try:
        obj = json.loads(message)
    except json.JSONDecodeError as e:
        fail(f"message is not JSON: {e}")
    try:
        msg = from_builtins(obj)
    except WireError as e:
        fail(f"message refused ({e.reason}): {e.detail}")
    data = encode(msg)

    async def main() -> None:
        transport = open_zenoh(settings())
        try:
            p = transport.publisher(key)
            await asyncio.sleep(delay)
            for i in range(repeat):
                p.put(data)
                if i + 1 < repeat:
                    await asyncio.sleep(1.0 / rate)
            await asyncio.sleep(0.1)  # let Zenoh flush before closing
        finally:
            transport.close()

    run_async(main)
    typer.echo(f"published {type(msg).__name__} on {key} x{repeat}", err=True)


@app.command()
def nodes(
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON.")] = False,
    timeout: Annotated[float, typer.Option(help="Seconds to wait for answers.")] = 1.5,
) -> None:
    """List live damn processes (from liveliness tokens): role, name, host, pid, uptime."""
    from damn.messages import Codec, NodeStatus, WireError
    from damn.transport import open_zenoh

    topics = Topics(G.ns)
    codec: Codec[NodeStatus] = Codec(NodeStatus)

    async def main() -> list[dict[str, Any]]:
        transport = open_zenoh(settings())
        try:
            await asyncio.sleep(min(0.5, timeout))  # let discovery run
            alive = await transport.alive(f"{topics.prefix}/alive/**", timeout=timeout)
            replies = await transport.query(topics.node_all(), timeout=timeout)
        finally:
            transport.close()
        status: dict[tuple[str, str], NodeStatus] = {}
        for _key, data in replies:
            try:
                st = codec.decode(data)
            except WireError:
                continue
            status[(st.role, st.name)] = st
        rows = []
        now = time.time_ns()
        for key in alive:
            parts = key.split("/")
            role, name = parts[-2], parts[-1]
            found = status.get((role, name))
            rows.append(
                {
                    "role": role,
                    "name": name,
                    "host": found.host if found else "?",
                    "pid": found.pid if found else None,
                    "uptime_s": round((now - found.started_ns) / 1e9, 1) if found else None,
                    "stats": found.stats if found else {},
                    "info": found.info if found else {},
                }
            )
        return rows

    rows = run_async(main)
    if as_json:
        typer.echo(json.dumps(rows, indent=2))
        return
    if not rows:
        typer.echo(f"no live damn processes in namespace {G.ns!r}")
        return
    typer.echo(f"{'ROLE':<10} {'NAME':<20} {'HOST':<16} {'PID':>7} {'UPTIME':>8}")
    for r in rows:
        up = f"{r['uptime_s']:.0f}s" if r["uptime_s"] is not None else "?"
        typer.echo(f"{r['role']:<10} {r['name']:<20} {r['host']:<16} {r['pid'] or '?':>7} {up:>8}")


@app.command()
def router(
    listen: Annotated[
        list[str] | None, typer.Option("--listen", "-l", help="Endpoints (default tcp/[::]:7447).")
    ] = None,
) -> None:
    """Run a Zenoh router in this process (no zenohd needed) for multi-machine setups."""
    from damn.transport import open_zenoh

    base = settings()
    eps = listen or base.listen or ["tcp/[::]:7447"]
    try:
        cfg = ZenohSettings.model_validate({**base.model_dump(), "mode": "router", "listen": eps})
    except ValueError as e:
        fail(str(e))

    async def main() -> None:
        transport = open_zenoh(cfg)
        typer.echo(f"router listening on {', '.join(eps)}; Ctrl-C to stop", err=True)
        try:
            await asyncio.Event().wait()
        finally:
            transport.close()

    run_async(main)


@app.command()
def figure3(
    bins: Annotated[int, typer.Option(help="Number of curvature bins over +-0.125 1/m.")] = 51,
    vote_width: Annotated[
        float, typer.Option(help="Width (1/m) of each behavior's vote bump.")
    ] = 0.055,
    smoothing: Annotated[float, typer.Option(help="Gaussian smoothing sigma, in bins.")] = 1.0,
    out: Annotated[Path | None, typer.Option(help="Write the four panels to this PNG.")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
) -> None:
    """Reproduce the paper's Figure 3 (command fusion), as numbers and a picture."""
    from damn.figure3 import compute_figure3, format_figure3, render_figure3_png

    try:
        result = compute_figure3(bins=bins, vote_width=vote_width, smoothing=smoothing)
    except ValueError as e:
        fail(str(e))
    if out is not None:
        render_figure3_png(result, out)
    if as_json:
        d = result.as_dict()
        if out is not None:
            d["png"] = str(out)
        typer.echo(json.dumps(d))
    else:
        typer.echo(format_figure3(result))
        if out is not None:
            typer.echo(f"wrote {out}")


# --------------------------------------------------------------------------- deployments


def _load(path: Path) -> Any:
    from damn.deploy import DeploymentError, validate

    try:
        return validate(path)
    except DeploymentError as e:
        fail(str(e))


@app.command()
def check(deployment: Annotated[Path, typer.Argument(help="Deployment TOML file.")]) -> None:
    """Validate a deployment offline: schema, then wiring (arbiters, spaces, weights)."""
    dep = _load(deployment)
    hosts = sorted({p.host for p in dep.process})
    typer.echo(
        f"{deployment}: ok — {len(dep.process)} processes on {', '.join(hosts)}, "
        f"namespace {dep.namespace!r}{', simulated time' if dep.sim_time else ''}"
    )


@app.command()
def up(
    deployment: Annotated[Path, typer.Argument(help="Deployment TOML file.")],
    host: Annotated[str, typer.Option(help="Which host's processes to run here.")] = "localhost",
    quiet: Annotated[bool, typer.Option(help="Do not stream process output.")] = False,
    reload: Annotated[
        bool, typer.Option(help="Hot-swap a behavior when its source file changes.")
    ] = False,
    logs: Annotated[Path | None, typer.Option(help="Log directory.")] = None,
    status_every: Annotated[
        float, typer.Option(help="Print the status table every N seconds (0: never).")
    ] = 10.0,
) -> None:
    """Start and supervise a deployment until Ctrl-C or `damn down`."""
    from damn.deploy import project_root
    from damn.deploy.supervisor import Supervisor, write_run_file

    dep = _load(deployment)
    if host not in dep.hosts:
        fail(f"--host {host!r} is not in the deployment's hosts ({sorted(dep.hosts)})")

    async def main() -> None:
        sup = Supervisor(
            dep,
            host=host,
            log_dir=logs,
            echo=None if quiet else sys.stdout,
            root=project_root(deployment),
        )
        try:
            await sup.start()
            run_file = write_run_file(sup, str(deployment))
            typer.echo(
                f"damn up: {len(sup.children)} processes of {dep.name!r} on {host} "
                f"(hub {sup.hub_endpoint or 'none'}); logs in {sup.log_dir}",
                err=True,
            )
            tasks = [asyncio.ensure_future(sup.wait())]
            if status_every > 0:
                tasks.append(asyncio.ensure_future(sup.print_status_every(status_every)))
            if reload:
                from damn.deploy.reload import watch_and_swap

                tasks.append(asyncio.ensure_future(watch_and_swap(sup)))
            await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
            for t in tasks:
                t.cancel()
        finally:
            await sup.shutdown()
            run_file_path = locals().get("run_file")
            if run_file_path is not None:
                run_file_path.unlink(missing_ok=True)
            typer.echo("damn up: all processes stopped", err=True)

    run_async(main)


def _ctl(request: dict[str, Any], host: str = "localhost", timeout: float = 30.0) -> dict[str, Any]:
    from damn.deploy.supervisor import control, read_run_file

    st = _client_settings()
    info = read_run_file(G.ns)
    if info is not None and not (settings().connect or os.environ.get("DAMN_ZENOH")):
        host = info.get("host", host)

    async def main() -> dict[str, Any]:
        return await control(st, G.ns, host, request, timeout=timeout)

    try:
        result = run_async(main)
    except LookupError as e:
        fail(f"{e}; pass --ns NAME for another namespace")
    if not result.get("ok"):
        fail(str(result.get("error")) + ("\n" + result["log"] if result.get("log") else ""), code=1)
    return result


@app.command()
def ps(
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON.")] = False,
    host: Annotated[str, typer.Option(help="Supervisor host.")] = "localhost",
) -> None:
    """The processes of a running deployment: role, name, host, pid, uptime, restarts, vote age."""
    rows = _ctl({"op": "ps"}, host)["rows"]
    if as_json:
        typer.echo(json.dumps(rows, indent=2))
        return
    from damn.deploy.supervisor import format_ps

    typer.echo(format_ps(rows))


@app.command()
def down(host: Annotated[str, typer.Option(help="Supervisor host.")] = "localhost") -> None:
    """Stop a running deployment (every process, then the supervisor)."""
    _ctl({"op": "down"}, host)
    typer.echo("stopping")


@app.command()
def logs(
    name: Annotated[str, typer.Argument(help="Process name.")],
    lines: Annotated[int, typer.Option("--lines", "-n", help="How many lines.")] = 100,
    host: Annotated[str, typer.Option(help="Supervisor host.")] = "localhost",
) -> None:
    """The last lines of one process's log."""
    typer.echo(_ctl({"op": "logs", "name": name, "lines": lines}, host)["text"])


@app.command()
def start(
    name: Annotated[str, typer.Argument(help="Process name (from the deployment).")],
    host: Annotated[str, typer.Option(help="Supervisor host.")] = "localhost",
) -> None:
    """Start one process of the running deployment."""
    r = _ctl({"op": "start", "name": name}, host)
    typer.echo(f"started {name} (pid {r['pid']})")


@app.command()
def stop(
    name: Annotated[str, typer.Argument(help="Process name.")],
    host: Annotated[str, typer.Option(help="Supervisor host.")] = "localhost",
) -> None:
    """Stop one process of the running deployment (it stays stopped)."""
    r = _ctl({"op": "stop", "name": name}, host)
    typer.echo(f"stopped {name} (exit code {r['exit_code']})")


@app.command()
def swap(
    name: Annotated[str, typer.Argument(help="Behavior to replace.")],
    entry: Annotated[str | None, typer.Option(help="New module:Class or file.py:Class.")] = None,
    params: Annotated[str | None, typer.Option(help="New parameters (JSON object).")] = None,
    host: Annotated[str, typer.Option(help="Supervisor host.")] = "localhost",
) -> None:
    """Replace a running behavior atomically: the new one counts before the old one goes."""
    req: dict[str, Any] = {"op": "swap", "name": name, "entry": entry}
    if params is not None:
        req["params"] = _parse_params(None, params)
    r = _ctl(req, host, timeout=40.0)
    typer.echo(f"swapped {name}: now pid {r['pid']} ({r['entry']}), counted by {r['arbiter']!r}")


@app.command()
def estop(
    release: Annotated[bool, typer.Option(help="Release a latched e-stop.")] = False,
    reason: Annotated[str, typer.Option(help="Why (recorded in the message).")] = "",
) -> None:
    """Engage (latched in every bridge) or release the emergency stop."""
    from damn.messages import EStop, encode
    from damn.transport import open_zenoh

    msg = EStop(
        engaged=not release,
        source=f"cli@{os.uname().nodename}",
        stamp_ns=time.time_ns(),
        reason=reason,
    )
    key = Topics(G.ns).estop

    async def main() -> None:
        transport = open_zenoh(_client_settings())
        try:
            p = transport.publisher(key, kind="command")
            for _ in range(10):  # e-stop is idempotent: repeat to survive a lossy link
                p.put(encode(msg))
                await asyncio.sleep(0.05)
        finally:
            transport.close()

    run_async(main)
    typer.echo(
        "e-stop released"
        if release
        else "E-STOP ENGAGED (latched; release with `damn estop --release`)"
    )


def _client_settings() -> ZenohSettings:
    """Settings for a short-lived client: the local deployment's hub when one runs."""
    from damn.deploy.supervisor import read_run_file

    st = settings()
    info = read_run_file(G.ns)
    if info is not None and info.get("hub") and not st.connect and not os.environ.get("DAMN_ZENOH"):
        return ZenohSettings(multicast_scouting=False, connect=[info["hub"]])
    return st


@app.command()
def demo(
    scenario: Annotated[
        str, typer.Option(help="Scenario name, TOML file, or gen:KIND:SEED.")
    ] = "default",
    seed: Annotated[int, typer.Option(help="Random seed (sensor noise).")] = 0,
    speedup: Annotated[float, typer.Option(help="Simulated seconds per wall second.")] = 4.0,
    strategy: Annotated[
        str | None, typer.Option(help="Turn arbitration: fusion, priority or average.")
    ] = None,
    headless: Annotated[bool, typer.Option(help="No live progress lines.")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print the summary as JSON.")] = False,
    out: Annotated[Path, typer.Option(help="Output directory.")] = Path("out/demo"),
    deployment: Annotated[Path, typer.Option(help="Deployment template.")] = Path(
        "deployments/demo.toml"
    ),
    show_logs: Annotated[bool, typer.Option(help="Stream every process's output.")] = False,
) -> None:
    """The simulated mission: simulator, behaviors, arbiters and bridge as processes over Zenoh."""
    from damn.demo import run_demo
    from damn.deploy import DeploymentError
    from damn.sim.world import ScenarioError

    if not deployment.exists():
        fail(
            f"{deployment} not found: run `damn demo` from the project's root (or pass --deployment)"
        )
    if strategy is not None and strategy not in ("fusion", "priority", "average"):
        fail(f"--strategy must be fusion, priority or average, got {strategy!r}")

    async def main() -> dict[str, Any]:
        return await run_demo(
            deployment,
            scenario=scenario,
            seed=seed,
            speedup=speedup,
            strategy=strategy,
            out_dir=out,
            echo_logs=show_logs,
            out=None if (headless or as_json) else sys.stdout,
        )

    try:
        summary = run_async(main)
    except (DeploymentError, ScenarioError, ValueError) as e:
        fail(str(e))
    if as_json:
        typer.echo(json.dumps(summary))
        return
    ok = summary["reached_goal"] and summary["collisions"] == 0
    typer.secho(
        f"\n{'MISSION COMPLETE' if ok else 'MISSION NOT COMPLETED'}: {summary['reason']}",
        fg=typer.colors.GREEN if ok else typer.colors.RED,
        bold=True,
    )
    for k in (
        "duration_s",
        "collisions",
        "min_clearance_m",
        "path_length_m",
        "path_ratio",
        "sign_flips",
    ):
        typer.echo(f"  {k:<18} {summary[k]}")
    typer.echo(f"  trajectory         {summary['trajectory_png']}")
    if "votes_png" in summary:
        typer.echo(f"  votes              {summary['votes_png']}")
    typer.echo(f"  summary            {summary['summary_json']}")


# --------------------------------------------------------------------------- recordings


@app.command()
def record(
    keyexpr: Annotated[str, typer.Argument(help="What to record, e.g. 'damn/demo/**'.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="MCAP file to write.")] = Path(
        "out/recording.mcap"
    ),
    duration: Annotated[float | None, typer.Option(help="Stop after this many seconds.")] = None,
    count: Annotated[int | None, typer.Option(help="Stop after this many messages.")] = None,
) -> None:
    """Record damn messages to an MCAP file (opens in Foxglove; replays bit-exact)."""
    from damn.record import RecordStats
    from damn.record import record as do_record
    from damn.transport import open_zenoh

    stats = RecordStats(path=out, keyexpr=keyexpr)
    out.parent.mkdir(parents=True, exist_ok=True)

    async def main() -> None:
        transport = open_zenoh(_client_settings())
        try:
            typer.echo(f"recording {keyexpr} to {out}; Ctrl-C to stop", err=True)
            await do_record(
                transport, keyexpr, out, duration_s=duration, max_messages=count, stats=stats
            )
        finally:
            transport.close()

    try:
        run_async(main)
    finally:
        typer.echo(json.dumps(stats.as_dict(), default=str), err=True)


@app.command()
def replay(
    path: Annotated[Path, typer.Argument(help="MCAP file written by `damn record`.")],
    speed: Annotated[float, typer.Option(help="Playback speed (0: as fast as possible).")] = 1.0,
    only: Annotated[str | None, typer.Option("--filter", help="Replay only matching keys.")] = None,
    into_ns: Annotated[
        str | None, typer.Option(help="Publish into this namespace instead of the recorded one.")
    ] = None,
    loop: Annotated[bool, typer.Option(help="Start again at the end, until Ctrl-C.")] = False,
) -> None:
    """Publish a recording again on its original keys and timing."""
    from damn.record import ns_remap
    from damn.record import replay as do_replay
    from damn.transport import open_zenoh

    if not path.exists():
        fail(f"{path}: no such file")

    async def main() -> Any:
        transport = open_zenoh(_client_settings())
        try:
            await asyncio.sleep(0.5)  # let routes come up before the first sample
            return await do_replay(
                transport,
                path,
                speed=speed,
                keyexpr_filter=only,
                loop=loop,
                remap=ns_remap(into_ns) if into_ns else None,
            )
        finally:
            transport.close()

    try:
        stats = run_async(main)
    except ValueError as e:
        fail(str(e))
    typer.echo(f"replayed {stats.messages} messages from {path}", err=True)


@app.command()
def inspect(path: Annotated[Path, typer.Argument(help="MCAP recording.")]) -> None:
    """Summarize a recording: keys, types, counts, rates, time span."""
    from damn.record import summarize

    try:
        typer.echo(json.dumps(summarize(path), indent=2, default=str))
    except (ValueError, FileNotFoundError) as e:
        fail(str(e))


@app.command()
def export(
    path: Annotated[Path, typer.Argument(help="MCAP recording.")],
    key: Annotated[str, typer.Option(help="The key to export.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="CSV file to write.")],
) -> None:
    """Export one key of a recording as CSV (numeric fields flattened)."""
    from damn.record import export_csv

    try:
        rows = export_csv(path, key, out)
    except (ValueError, FileNotFoundError, KeyError) as e:
        fail(str(e))
    typer.echo(f"wrote {rows} rows to {out}")


bench_app = typer.Typer(help="Benchmarks (figures in docs/).", no_args_is_help=True)
app.add_typer(bench_app, name="bench")


@bench_app.command("nav")
def bench_nav(
    quick: Annotated[bool, typer.Option(help="A few scenarios only.")] = False,
    out: Annotated[Path, typer.Option(help="Output directory.")] = Path("out/bench-nav"),
    deployment: Annotated[Path, typer.Option(help="Mission template.")] = Path(
        "deployments/demo.toml"
    ),
) -> None:
    """Navigation benchmark: fusion vs priority vs averaging over seeded scenarios."""
    from damn.navbench import bench_nav as run

    if not deployment.exists():
        fail(f"{deployment} not found: run from the project's root (or pass --deployment)")
    path = run(out, quick=quick, deployment=deployment)
    typer.echo(f"wrote {path}")


mode_app = typer.Typer(
    help="The mode manager: show or change the current mode.", no_args_is_help=True
)
weights_app = typer.Typer(
    help="Operator weight overrides (the mode manager applies them).", no_args_is_help=True
)
app.add_typer(mode_app, name="mode")
app.add_typer(weights_app, name="weights")


def _modes_ctl(request: dict[str, Any]) -> dict[str, Any]:
    async def main() -> list[tuple[str, bytes]]:
        from damn.transport import open_zenoh

        transport = open_zenoh(_client_settings())
        try:
            for _ in range(10):
                replies = await transport.query(
                    f"{Topics(G.ns).prefix}/modes/ctl", json.dumps(request).encode(), timeout=5
                )
                if replies:
                    return replies
                await asyncio.sleep(0.2)
            return []
        finally:
            transport.close()

    replies = run_async(main)
    if not replies:
        fail(f"no mode manager answers in namespace {G.ns!r}")
    result: dict[str, Any] = json.loads(replies[0][1])
    if not result.get("ok"):
        fail(str(result.get("error")), code=1)
    return result


@mode_app.command("show")
def mode_show() -> None:
    """Print the current mode and its weight tables."""
    r = _modes_ctl({"op": "show"})
    typer.echo(json.dumps({k: r[k] for k in ("mode", "version", "tables")}, indent=2))


@mode_app.command("set")
def mode_set(mode: Annotated[str, typer.Argument(help="Mode name.")]) -> None:
    """Switch to MODE (arbiters apply its tables at their next cycle)."""
    r = _modes_ctl({"op": "set_mode", "mode": mode})
    typer.echo(f"mode {r['mode']} (version {r['version']})")


@weights_app.command("set")
def weights_set(
    arbiter: Annotated[str, typer.Argument(help="Arbiter name, e.g. turn.")],
    behavior: Annotated[str, typer.Argument(help="Behavior name.")],
    value: Annotated[float, typer.Argument(help="Weight >= 0.")],
) -> None:
    """Override one behavior's weight in the current mode (exclusive groups are enforced)."""
    r = _modes_ctl({"op": "set_weight", "arbiter": arbiter, "behavior": behavior, "value": value})
    typer.echo(f"{arbiter}.{behavior} = {value:g} in mode {r['mode']} (version {r['version']})")


def main() -> None:
    """Console-script entry point."""
    app(prog_name="damn")


if __name__ == "__main__":  # pragma: no cover
    main()
