"""The bus commands: look at and drive the Zenoh bus, record and replay it.

``damn version``; live traffic: ``echo``, ``pub``, ``nodes`` (live processes),
``router`` (a Zenoh router in this process), ``engage`` (re-engage MAVLink bridges
after a pilot took over); recordings (MCAP): ``record``, ``replay``, ``inspect``,
``export``.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import time
from pathlib import Path
from typing import Annotated, Any

import typer

from damn.cli.common import (
    G,
    app,
    client_settings,
    explicit_connection,
    fail,
    run_async,
    settings,
)
from damn.clock import NS
from damn.settings import ZenohSettings
from damn.topics import Topics, carried_by, check_name
from damn.version import __version__


@app.command()
def version() -> None:
    """Print the versions of damn and of its wire schema."""
    from damn.messages import SCHEMA_VERSION

    typer.echo(f"damn {__version__} (wire schema v{SCHEMA_VERSION})")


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
        transport = open_zenoh(client_settings())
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
    key: Annotated[
        str, typer.Argument(help="Concrete key to publish on (without damn/: in the namespace).")
    ],
    message: Annotated[str, typer.Argument(help="The message as JSON, with its 'type' tag.")],
    repeat: Annotated[int, typer.Option(help="How many times to publish.")] = 1,
    rate: Annotated[float, typer.Option(help="Publications per second when repeating.")] = 10.0,
    delay: Annotated[
        float, typer.Option(help="Seconds to wait for routes before the first publication.")
    ] = 0.5,
) -> None:
    """Publish one damn message from JSON (arrays as lists of floats).

    A key without the ``damn/`` prefix is taken in the namespace (``estop`` is
    ``damn/<ns>/estop``)."""
    from damn.messages import WireError, encode, from_builtins
    from damn.topics import ROOT
    from damn.transport import open_zenoh

    if repeat < 1:
        fail(f"--repeat must be >= 1, got {repeat}")
    if not rate > 0:
        fail(f"--rate must be > 0 per second, got {rate}")
    if not delay >= 0:
        fail(f"--delay must be >= 0 s, got {delay}")
    if not key.startswith(f"{ROOT}/"):
        key = f"{Topics(G.ns).prefix}/{key}"
    chunks = key.split("/")
    if any(not c or any(ch in c for ch in "*?#$ ") for c in chunks):
        fail(f"key {key!r} must be concrete: no empty chunk, no '*', '?', '#', '$' or space")

    try:
        obj = json.loads(message)
    except json.JSONDecodeError as e:
        fail(f"message is not JSON: {e}")
    if not isinstance(obj, dict):
        fail("message must be a JSON object with its 'type' tag")
    carried = carried_by(key)
    if carried is not None and obj.get("type") not in carried:
        fail(f"key {key} carries {', '.join(carried)}, not {obj.get('type')!r}")
    filled = with_header(obj, os.uname().nodename)
    try:
        msg = from_builtins(filled)
    except WireError as e:
        fail(f"message refused ({e.reason}): {e.detail}")

    def nth(i: int) -> bytes:
        """The i-th publication: a fresh stamp and the next seq where the CLI set them."""
        if i == 0:
            return encode(msg)
        again = (
            {**filled, "seq": filled["seq"] + i} if "seq" not in obj and "seq" in filled else filled
        )
        if "stamp_ns" not in obj and "stamp_ns" in filled:
            again = {**again, "stamp_ns": time.time_ns()}
        return encode(from_builtins(again))

    async def main() -> None:
        transport = open_zenoh(client_settings())
        try:
            p = transport.publisher(key)
            await asyncio.sleep(delay)
            for i in range(repeat):
                p.put(nth(i))
                if i + 1 < repeat:
                    await asyncio.sleep(1.0 / rate)
            await asyncio.sleep(0.1)  # let Zenoh flush before closing
        finally:
            transport.close()

    run_async(main)
    typer.echo(f"published {type(msg).__name__} on {key} x{repeat}", err=True)


def with_header(obj: dict[str, Any], host: str) -> dict[str, Any]:
    """``obj`` with the header fields its type has and it leaves out: ``stamp_ns`` now,
    ``seq`` 1, ``source`` ``cli@<host>``."""
    import msgspec

    from damn.messages import MESSAGE_TYPES

    cls = MESSAGE_TYPES.get(str(obj.get("type")))
    if cls is None:
        return obj
    names = {f.name for f in msgspec.structs.fields(cls)}
    fill = {"stamp_ns": time.time_ns(), "seq": 1, "source": f"cli@{host}"}
    return {**{k: v for k, v in fill.items() if k in names}, **obj}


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
        transport = open_zenoh(client_settings())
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
                    "uptime_s": round((now - found.started_ns) / NS, 1) if found else None,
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
def engage(
    name: Annotated[str, typer.Argument(help="The bridge to re-engage (default: all).")] = "*",
    reason: Annotated[str, typer.Option(help="Who or why (in the bridge's log).")] = "",
) -> None:
    """Re-engage MAVLink bridges after a pilot took over: they send moving setpoints again
    once the vehicle is in GUIDED (PX4: OFFBOARD) and armed. Exit 1 if none answered."""
    from damn.messages import Codec, NodeStatus, WireError
    from damn.transport import open_zenoh

    if name != "*":
        try:
            check_name(name, "bridge name")
        except ValueError as e:
            fail(str(e))
    key = f"{Topics(G.ns).prefix}/engage/bridge/{name}"
    who = f"cli@{os.uname().nodename}" + (f": {reason}" if reason else "")
    codec: Codec[NodeStatus] = Codec(NodeStatus)

    async def main() -> list[NodeStatus]:
        transport = open_zenoh(client_settings())
        try:
            for _ in range(3):  # a fresh session may not have routes yet: ask again
                replies = await transport.query(key, who.encode(), timeout=1.0)
                out = []
                for _key, data in replies:
                    with contextlib.suppress(WireError):
                        out.append(codec.decode(data))
                if out:
                    return out
            return []
        finally:
            transport.close()

    statuses = run_async(main)
    if not statuses:
        fail(f"no MAVLink bridge {name!r} answered in namespace {G.ns!r}", code=1)
    for st in sorted(statuses, key=lambda s: s.name):
        info = st.info
        moving = info.get("driver.moving_allowed") == "1"
        typer.echo(
            f"{st.name}: engaged; "
            + ("moving setpoints allowed" if moving else f"waiting: {info.get('driver.hold', '')}")
            + f" (vehicle mode {info.get('driver.vehicle_mode')}, "
            f"armed {info.get('driver.vehicle_armed')})"
        )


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
def record(
    keyexpr: Annotated[str, typer.Argument(help="What to record, e.g. 'damn/demo/**'.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="MCAP file to write.")] = Path(
        "out/recording.mcap"
    ),
    duration: Annotated[float | None, typer.Option(help="Stop after this many seconds.")] = None,
    count: Annotated[int | None, typer.Option(help="Stop after this many messages.")] = None,
) -> None:
    """Record damn messages to an MCAP file (opens in Foxglove; replays bit-exact).

    Started before ``damn up``, it waits for the namespace to come up (its run file),
    then records. Exit 1 if it recorded nothing."""
    from damn.deploy.runfiles import read_run_file, wait_run_file
    from damn.record import RecordStats
    from damn.record import record as do_record
    from damn.transport import open_zenoh

    stats = RecordStats(path=out, keyexpr=keyexpr)
    out.parent.mkdir(parents=True, exist_ok=True)
    ns = key_namespace(keyexpr) or G.ns
    wait = not explicit_connection() and read_run_file(ns) is None

    async def main() -> None:
        if wait:
            typer.echo(f"waiting for namespace {ns} to come up (`damn up`)", err=True)
            await wait_run_file(ns)
        transport = open_zenoh(client_settings(ns))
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
    if stats.messages == 0:
        fail(f"recorded nothing on {keyexpr} (namespace {ns!r}): is anything publishing?", code=1)


def key_namespace(keyexpr: str) -> str | None:
    """The namespace a key expression names (``damn/demo/**``: ``demo``), if one."""
    parts = keyexpr.split("/")
    if len(parts) < 2 or parts[0] != "damn":
        return None
    try:
        return check_name(parts[1], "namespace")
    except ValueError:  # a wildcard: no one namespace
        return None


@app.command()
def replay(
    path: Annotated[Path, typer.Argument(help="MCAP file written by `damn record`.")],
    speed: Annotated[float, typer.Option(help="Playback speed (0: as fast as possible).")] = 1.0,
    only: Annotated[str | None, typer.Option("--filter", help="Replay only matching keys.")] = None,
    into_ns: Annotated[
        str | None, typer.Option(help="Publish into this namespace instead of the recorded one.")
    ] = None,
    loop: Annotated[bool, typer.Option(help="Start again at the end, until Ctrl-C.")] = False,
    rearbitrate: Annotated[
        bool,
        typer.Option(
            help="Publish nothing: re-decide the recorded cycles offline and compare the "
            "commands with the recorded ones (docs/operator.md)."
        ),
    ] = False,
    set_: Annotated[
        list[str] | None,
        typer.Option(
            "--set", help="With --rearbitrate: ARBITER.KEY=VALUE, e.g. turn.weights.avoid=0.5."
        ),
    ] = None,
    strategy: Annotated[
        str | None, typer.Option(help="With --rearbitrate: the turn arbiters' strategy.")
    ] = None,
    deployment: Annotated[
        Path | None, typer.Option(help="With --rearbitrate: the arbiters' configuration.")
    ] = None,
    plot: Annotated[
        Path | None, typer.Option(help="With --rearbitrate: PNG of recorded vs re-decided.")
    ] = None,
    as_json: Annotated[
        bool, typer.Option("--json", help="With --rearbitrate: print JSON.")
    ] = False,
) -> None:
    """Publish a recording again on its original keys and timing (or, with
    --rearbitrate, decide its cycles again offline)."""
    from damn.record import ns_remap
    from damn.record import replay as do_replay
    from damn.transport import open_zenoh

    if not path.exists():
        fail(f"{path}: no such file")
    if rearbitrate:
        from damn.cli.operator import rearbitrate_command

        rearbitrate_command(
            path,
            sets=list(set_ or []),
            strategy=strategy,
            deployment=deployment,
            plot_path=plot,
            as_json=as_json,
        )
        return
    given = [
        n
        for n, v in (
            ("--set", set_),
            ("--strategy", strategy),
            ("--deployment", deployment),
            ("--plot", plot),
            ("--json", as_json or None),
        )
        if v
    ]
    if given:
        fail(f"{given[0]} needs --rearbitrate")

    async def main() -> Any:
        transport = open_zenoh(client_settings())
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
