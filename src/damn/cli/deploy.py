"""The deployment commands: validate, supervise and steer a running deployment.

``damn check`` (offline validation), ``damn up`` (start and supervise), the
supervisor's controls (``down``, ``ps``, ``logs``, ``start``, ``stop``,
``swap``), ``damn estop``, and the mode manager's sub-apps ``damn mode``
(``show``, ``set``) and ``damn weights`` (``set``).
"""

from __future__ import annotations

import asyncio
import json
import os
import sys
import time
from pathlib import Path
from typing import Annotated, Any

import typer

from damn.cli.common import (
    G,
    app,
    client_settings,
    fail,
    parse_params,
    require_namespace,
    run_async,
    unknown,
)
from damn.topics import Topics

HOST_HELP = "Supervisor host (default: the one running here, else localhost)."


def _load(path: Path) -> Any:
    from damn.deploy import DeploymentError, validate

    try:
        return validate(path, namespace=G.ns_given)  # --ns / DAMN_NS replace the file's
    except DeploymentError as e:
        fail(str(e))


@app.command()
def check(deployment: Annotated[Path, typer.Argument(help="Deployment TOML file.")]) -> None:
    """Validate a deployment offline: schema, then wiring (arbiters, spaces, weights)."""
    dep = _load(deployment)
    hosts = sorted({p.host for p in dep.process})
    given = " (from --ns/DAMN_NS, replacing the file's)" if G.ns_given else ""
    typer.echo(
        f"{deployment}: ok — {len(dep.process)} processes on {', '.join(hosts)}, "
        f"namespace {dep.namespace!r}{given}{', simulated time' if dep.sim_time else ''}"
    )


@app.command()
def certs(
    deployment: Annotated[Path, typer.Argument(help="Deployment TOML file.")],
    host: Annotated[
        list[str] | None,
        typer.Option("--host", help="Only this host's certificate (repeatable)."),
    ] = None,
    force: Annotated[
        bool, typer.Option("--force", help="Write over existing host files (same CA).")
    ] = False,
    new_ca: Annotated[
        bool, typer.Option("--new-ca", help="A new CA (every host's files must be new too).")
    ] = False,
) -> None:
    """Write the deployment's CA and each host's certificate and key, at the paths
    of the file's security.tls table; then copy the CA and its own two files to each host."""
    from damn.deploy import DeploymentError
    from damn.extras import extra

    with extra("certs", "damn certs"):
        from damn.deploy.certs import write_certs
    dep = _load(deployment)
    try:
        w = write_certs(dep, host, force=force, new_ca=new_ca)
    except DeploymentError as e:
        fail(str(e))
    typer.echo(f"CA: {w.ca} (its key {w.ca_key}: keep it off the hosts)")
    for h, (cert, key) in w.hosts.items():
        typer.echo(f"host {h} ({dep.hosts[h].address}): {w.ca}, {cert}, {key}")


@app.command()
def doctor(
    deployment: Annotated[Path, typer.Argument(help="Deployment TOML file.")],
    offline: Annotated[
        bool, typer.Option("--offline", help="Only the settings; ask no host.")
    ] = False,
) -> None:
    """Check a deployment's settings against each other, then ask every host's supervisor
    for its clock (offset against the arbiters' future tolerance). Exit 1 on a failure."""
    from damn.deploy import doctor as doc

    dep = _load(deployment)
    nodes = doc.build(dep, deployment)
    findings = doc.offline(dep, nodes)
    if not offline:
        tolerance = doc.future_tolerance(nodes)
        findings += run_async(lambda: doc.live(dep, client_settings(), tolerance))
    for f in findings:
        typer.echo(f"{f.level:>4}  {f.text}")
    if any(f.level == "fail" for f in findings):
        raise typer.Exit(1)


@app.command()
def up(
    deployment: Annotated[Path, typer.Argument(help="Deployment TOML file.")],
    host: Annotated[str, typer.Option(help="Which host's processes to run here.")] = "localhost",
    quiet: Annotated[bool, typer.Option(help="Do not stream process output.")] = False,
    reload: Annotated[
        bool, typer.Option(help="Hot-swap a behavior when its source file changes.")
    ] = False,
    logs: Annotated[
        Path | None,
        typer.Option(help="Log directory (default out/NAME/logs; with --ns NS, out/NS/logs)."),
    ] = None,
    status_every: Annotated[
        float, typer.Option(help="Print the status table every N seconds (0: never).")
    ] = 10.0,
    group: Annotated[
        str | None,
        typer.Option(help="Run every process that is in no group as a node of this group."),
    ] = None,
) -> None:
    """Start and supervise a deployment until Ctrl-C or `damn down`."""
    from damn.deploy import DeploymentError, project_root
    from damn.deploy.supervisor import Supervisor, read_run_file, write_run_file

    dep = _load(deployment)
    if group is not None:
        try:
            dep = dep.grouped(group)
        except DeploymentError as e:
            fail(str(e))
    if host not in dep.hosts:
        fail(f"--host {host!r} is not in the deployment's hosts ({sorted(dep.hosts)})")
    running = read_run_file(dep.namespace)
    if running is not None and running.get("host") == host:
        fail(
            f"namespace {dep.namespace!r} is already running on {host}: supervisor pid "
            f"{running.get('pid')} ({running.get('deployment')}); "
            f"`damn --ns {dep.namespace} down` first"
        )

    async def main() -> None:
        sup = Supervisor(
            dep,
            host=host,
            # A namespace given (--ns): its own logs, out/NS/logs, beside the file's.
            log_dir=logs or (Path("out") / dep.namespace / "logs" if G.ns_given else None),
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


def _ctl(request: dict[str, Any], host: str | None = None, timeout: float = 30.0) -> dict[str, Any]:
    """Send ``request`` to the supervisor of ``host`` (default: the one running on this
    machine, else ``localhost``)."""
    from damn.deploy.supervisor import control, read_run_file

    require_namespace()
    st = client_settings()
    if host is None:
        info = read_run_file(G.ns)
        host = str(info.get("host", "localhost")) if info is not None else "localhost"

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
    host: Annotated[str | None, typer.Option(help=HOST_HELP)] = None,
) -> None:
    """The processes of a running deployment: role, name, host, pid, uptime, restarts, vote age."""
    rows = _ctl({"op": "ps"}, host)["rows"]
    if as_json:
        typer.echo(json.dumps(rows, indent=2))
        return
    from damn.deploy.supervisor import format_ps

    typer.echo(format_ps(rows))


@app.command()
def down(host: Annotated[str | None, typer.Option(help=HOST_HELP)] = None) -> None:
    """Stop a running deployment (every process, then the supervisor)."""
    _ctl({"op": "down"}, host)
    typer.echo("stopping")


@app.command()
def logs(
    name: Annotated[str, typer.Argument(help="Process name.")],
    lines: Annotated[int, typer.Option("--lines", "-n", help="How many lines.")] = 100,
    host: Annotated[str | None, typer.Option(help=HOST_HELP)] = None,
) -> None:
    """The last lines of one process's log."""
    typer.echo(_ctl({"op": "logs", "name": name, "lines": lines}, host)["text"])


@app.command()
def start(
    name: Annotated[str, typer.Argument(help="Process name (from the deployment).")],
    host: Annotated[str | None, typer.Option(help=HOST_HELP)] = None,
) -> None:
    """Start one process of the running deployment."""
    r = _ctl({"op": "start", "name": name}, host)
    typer.echo(f"started {name} (pid {r['pid']})")


@app.command()
def stop(
    name: Annotated[str, typer.Argument(help="Process name.")],
    host: Annotated[str | None, typer.Option(help=HOST_HELP)] = None,
) -> None:
    """Stop one process of the running deployment (it stays stopped)."""
    r = _ctl({"op": "stop", "name": name}, host)
    typer.echo(f"stopped {name} (exit code {r['exit_code']})")


@app.command()
def swap(
    name: Annotated[str, typer.Argument(help="Behavior, arbiter or bridge to replace.")],
    entry: Annotated[str | None, typer.Option(help="New module:Class or file.py:Class.")] = None,
    params: Annotated[
        str | None,
        typer.Option(help="Parameters to change (JSON object), merged into the running ones."),
    ] = None,
    replace_params: Annotated[
        bool, typer.Option("--replace-params", help="--params replace all the parameters.")
    ] = False,
    timeout: Annotated[
        float, typer.Option(help="Seconds for the new one to be counted, else it is stopped.")
    ] = 20.0,
    as_json: Annotated[bool, typer.Option("--json", help="Print the result as JSON.")] = False,
    host: Annotated[str | None, typer.Option(help=HOST_HELP)] = None,
) -> None:
    """Replace a running behavior, arbiter or bridge atomically: the new one works before the
    old one goes."""
    if not timeout > 0:
        fail(f"--timeout must be > 0 s, got {timeout}")
    req: dict[str, Any] = {"op": "swap", "name": name, "entry": entry, "timeout": timeout}
    if params is not None:
        req["params"] = parse_params(None, params)
        req["replace_params"] = replace_params
    r = _ctl(req, host, timeout=timeout + 20.0)
    if as_json:
        typer.echo(json.dumps(r, indent=2))
        return
    if "mode" in r:  # a bridge
        typer.echo(
            f"swapped bridge {name}: now pid {r['pid']} ({r['entry']}), {r['mode']}, "
            f"{r['watchdog_stops']} watchdog stops"
        )
        return
    if "watchdog_stops" in r:  # an arbiter: what the bridges saw
        typer.echo(
            f"swapped arbiter {name}: now pid {r['pid']} ({r['entry']}); "
            f"{r['bridges_following']} bridges follow it, {r['watchdog_stops']} watchdog stops"
        )
        return
    if r.get("status", "valid") != "valid":  # zero_weight or unknown: weight 0 in this mode
        typer.echo(
            f"swapped {name}: now pid {r['pid']} ({r['entry']}); {r['arbiter']!r} receives its "
            f"votes, with weight 0 in the current mode ({r['cycles_without_command']} cycles "
            f"without a command of {r['cycles']} during the swap)"
        )
        return
    typer.echo(
        f"swapped {name}: now pid {r['pid']} ({r['entry']}), counted by {r['arbiter']!r} "
        f"from cycle {r['handover_cycle']}; {r['cycles_without_command']} cycles without a "
        f"command and {r['cycles_without_behavior']} without {name} (of {r['cycles']} "
        "during the swap)"
    )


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

    async def main() -> tuple[int, int]:
        from damn.bus import Bus
        from damn.messages import NodeStatus

        transport = open_zenoh(client_settings())
        try:
            p = transport.publisher(key, kind="command")
            want = "0" if release else "1"
            bus = Bus(transport)
            confirmed = total = 0
            for _ in range(20):  # e-stop is idempotent: repeat to survive a lossy link
                p.put(encode(msg))
                await asyncio.sleep(0.05)
                bridges = await bus.query(
                    f"{Topics(G.ns).prefix}/node/bridge/*", NodeStatus, timeout=0.5
                )
                total = len(bridges)
                confirmed = sum(1 for b in bridges if b.info.get("latched") == want)
                if total and confirmed == total:
                    break
            return confirmed, total
        finally:
            transport.close()

    confirmed, total = run_async(main)
    what = "e-stop released" if release else "E-STOP ENGAGED"
    if not confirmed:
        fail(
            f"{what} was sent, but no bridge confirmed it ({total} answered in namespace "
            f"{G.ns!r}): check that the vehicle is stopped",
            code=1,
        )
    typer.echo(
        f"{what}: {confirmed} of {total} bridges confirmed"
        + ("" if release else " (latched; release with `damn estop --release`)")
    )
    if confirmed < total:
        raise typer.Exit(1)


mode_app = typer.Typer(
    help="The mode manager: show or change the current mode.", no_args_is_help=True
)
weights_app = typer.Typer(
    help="Operator weight overrides (the mode manager applies them).", no_args_is_help=True
)
app.add_typer(mode_app, name="mode")
app.add_typer(weights_app, name="weights")


def _modes_ctl(request: dict[str, Any]) -> dict[str, Any]:
    require_namespace()

    async def main() -> list[tuple[str, bytes]]:
        from damn.transport import open_zenoh

        transport = open_zenoh(client_settings())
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


def _running_modes() -> Any:
    """The ``[modes]`` of the deployment running here (None: none, or not known here)."""
    from damn.deploy import DeploymentError, load_deployment
    from damn.deploy.supervisor import read_run_file

    info = read_run_file(G.ns)
    if info is None or not info.get("deployment"):
        return None
    try:
        return load_deployment(info["deployment"]).modes
    except (DeploymentError, OSError):
        return None


def _running_behaviors() -> list[str]:
    """The behaviors of the running deployment: the supervisor's processes of role
    behavior and every behavior in a mode table."""
    from damn.deploy.supervisor import control, read_run_file

    names: set[str] = set()
    modes = _running_modes()
    if modes is not None:
        names.update(b for t in modes.table.values() for w in t.values() for b in w)
    info = read_run_file(G.ns)
    if info is not None:
        st, host = client_settings(), str(info.get("host", "localhost"))
        try:
            r = run_async(lambda: control(st, G.ns, host, {"op": "ps"}, timeout=1.0))
        except LookupError:
            r = {}
        names.update(row["name"] for row in r.get("rows", []) if row.get("role") == "behavior")
    return sorted(names)


@mode_app.command("set")
def mode_set(mode: Annotated[str, typer.Argument(help="Mode name.")]) -> None:
    """Switch to MODE (arbiters apply its tables at their next cycle)."""
    require_namespace()
    modes = _running_modes()
    if modes is not None and mode not in modes.table:
        unknown("mode", mode, list(modes.table))
    r = _modes_ctl({"op": "set_mode", "mode": mode})
    typer.echo(f"mode {r['mode']} (version {r['version']})")


@weights_app.command("set")
def weights_set(
    arbiter: Annotated[str, typer.Argument(help="Arbiter name, e.g. turn.")],
    behavior: Annotated[str, typer.Argument(help="Behavior name.")],
    value: Annotated[float, typer.Argument(help="Weight >= 0.")],
) -> None:
    """Override one behavior's weight in the current mode (exclusive groups are enforced)."""
    require_namespace()
    modes = _running_modes()
    if modes is not None:
        arbiters = sorted({a for t in modes.table.values() for a in t})
        if arbiter not in arbiters:
            unknown("arbiter", arbiter, arbiters)
    behaviors = _running_behaviors()
    if behaviors and behavior not in behaviors:
        unknown("behavior", behavior, behaviors)
    r = _modes_ctl({"op": "set_weight", "arbiter": arbiter, "behavior": behavior, "value": value})
    typer.echo(f"{arbiter}.{behavior} = {value:g} in mode {r['mode']} (version {r['version']})")
