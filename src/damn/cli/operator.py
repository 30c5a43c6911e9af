"""The operator's commands: watch a running robot, and ask a recording why.

``damn view`` (the live bus in Foxglove), ``damn top`` (a live terminal view),
``damn plot F.mcap`` (pictures of a run); ``damn replay F.mcap --rearbitrate``
(in :mod:`damn.cli.bus`) calls :func:`rearbitrate_command` here.
See ``docs/operator.md``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Annotated, Any

import typer

from damn.cli.common import G, app, client_settings, fail, run_async


def _deployment(path: Path | None) -> Any:
    if path is None:
        return None
    from damn.deploy import DeploymentError, validate

    try:
        return validate(path, namespace=G.ns_given)
    except DeploymentError as e:
        fail(str(e))
    except FileNotFoundError:
        fail(f"--deployment {path}: no such file")


def _head_model(
    dep: Any, height: float | None, hfov: float | None, vfov: float | None, range_m: float | None
) -> Any:
    """The camera model: the options, else the deployment's field-of-regard arbiter (or the
    simulator's head), else the defaults of :class:`damn.camera.HeadModel`."""
    from damn.camera import HeadModel

    base: dict[str, float] = {}
    if dep is not None:
        for p in dep.process:
            cfg = p.params.get("config") or {}
            if str(p.params.get("core", "")).endswith(":RegardCore"):
                base = {
                    "height": cfg.get("height_m", 1.5),
                    "hfov": math.radians(cfg.get("hfov_deg", 60.0)),
                    "vfov": math.radians(cfg.get("vfov_deg", 40.0)),
                    "range_max": cfg.get("range_max_m", 25.0),
                    "mount_x": cfg.get("mount_x_m", 0.0),
                    "mount_y": cfg.get("mount_y_m", 0.0),
                }
                break
    given = {
        "height": height,
        "hfov": None if hfov is None else math.radians(hfov),
        "vfov": None if vfov is None else math.radians(vfov),
        "range_max": range_m,
    }
    base.update({k: float(v) for k, v in given.items() if v is not None})
    try:
        return HeadModel(**{k: float(v) for k, v in base.items()})
    except ValueError as e:
        fail(f"--camera-*: {e}")


def _turn_behaviors(dep: Any, turn: str) -> list[str]:
    """The behaviors voting to arbiter ``turn`` in a deployment (weight tables and modes)."""
    names: set[str] = set()
    for p in dep.process:
        t = p.params.get("turn")
        if p.entry.endswith(":ArbiterNode") and isinstance(t, dict):
            names.update((t.get("weights") or {}).keys())
    if dep.modes is not None:
        for table in dep.modes.table.values():
            names.update((table.get(turn) or {}).keys())
    return sorted(names)


def _declared_channels(dep: Any, path: Path | None) -> list[tuple[str, str]]:
    """Every (key, message type name) the deployment's enabled processes declare they
    publish (:meth:`damn.node.Node.wiring`, from their configuration alone, as
    ``damn.deploy.check_wiring`` builds them), in process order, once each."""
    from damn.deploy.spec import project_root
    from damn.messages import MESSAGE_TYPES
    from damn.node import make_node

    base = project_root(path) if path is not None else None
    out: dict[tuple[str, str], None] = {}
    for spec in dep.process:
        if not spec.enabled:
            continue
        node = make_node(spec.entry, spec.name, {"ns": dep.namespace, **spec.params}, base)
        for p in node.wiring().publishes:
            type_name = getattr(p.type, "__name__", "")
            if type_name in MESSAGE_TYPES and MESSAGE_TYPES[type_name] is p.type:
                out[(p.key, type_name)] = None
    return list(out)


@app.command()
def view(
    host: Annotated[
        str, typer.Option(help="Address the WebSocket server listens on.")
    ] = "127.0.0.1",
    port: Annotated[int, typer.Option(help="Its port (0: any free one).")] = 8765,
    deployment: Annotated[
        Path | None,
        typer.Option(
            help="Deployment file: the camera model, the channels advertised at start (its "
            "declared wiring) and, for --write-layout, the behaviors."
        ),
    ] = None,
    vehicle: Annotated[str, typer.Option(help="The vehicle state key: state/NAME.")] = "vehicle",
    head: Annotated[str, typer.Option(help="The camera head's state key: state/NAME.")] = "head",
    turn: Annotated[str | None, typer.Option(help="The turn arbiter drawn (default: any).")] = None,
    scene_hz: Annotated[float, typer.Option(help="Scene updates per second at most.")] = 10.0,
    arc_length: Annotated[float, typer.Option(help="Length of the drawn arcs (m).")] = 4.0,
    camera_height: Annotated[float | None, typer.Option(help="Camera height (m).")] = None,
    camera_hfov: Annotated[
        float | None, typer.Option(help="Horizontal field of view (deg).")
    ] = None,
    camera_vfov: Annotated[float | None, typer.Option(help="Vertical field of view (deg).")] = None,
    camera_range: Annotated[float | None, typer.Option(help="Useful range (m).")] = None,
    write_layout: Annotated[
        Path | None, typer.Option(help="Write the Foxglove layout for this namespace and exit.")
    ] = None,
) -> None:
    """Serve the live bus to Foxglove (WebSocket): every key, the scene, the vote curves."""
    from damn.extras import MissingExtraError

    if not 0 <= port <= 65535:
        fail(f"--port must be in 0..65535, got {port}")
    if not (math.isfinite(scene_hz) and scene_hz > 0):
        fail(f"--scene-hz must be > 0, got {scene_hz}")
    if not (math.isfinite(arc_length) and arc_length > 0):
        fail(f"--arc-length must be > 0 m, got {arc_length}")
    dep = _deployment(deployment)
    try:
        from damn.operator import view as v
    except MissingExtraError as e:
        fail(str(e))
    if write_layout is not None:
        arbiter = turn or "turn"
        behaviors = _turn_behaviors(dep, arbiter) if dep is not None else list(v.DEMO_BEHAVIORS)
        v.write_layout(write_layout, ns=G.ns, turn=arbiter, behaviors=behaviors)
        typer.echo(f"wrote {write_layout} (namespace {G.ns}, behaviors {', '.join(behaviors)})")
        return
    model = _head_model(dep, camera_height, camera_hfov, camera_vfov, camera_range)

    declared = (
        _declared_channels(dep, deployment) if dep is not None and dep.namespace == G.ns else []
    )

    async def main() -> None:
        from damn.transport import open_zenoh

        transport = open_zenoh(client_settings())
        try:
            lv = v.LiveView(
                transport,
                G.ns,
                host=host,
                port=port,
                vehicle=vehicle,
                head=head,
                head_model=model,
                turn=turn,
                scene_hz=scene_hz,
                arc_length_m=arc_length,
            )
            for key, type_name in declared:  # advertised before any client can subscribe
                lv.declare(key, type_name)
            try:  # binds the port now: a taken port is an error before anything runs
                await lv.start()
            except (OSError, RuntimeError) as e:
                fail(f"--port {port}: {e}")
            typer.echo(
                f"damn view: ws://{host}:{lv.port} (namespace {G.ns}; subprotocol "
                f"{' or '.join(v.SUBPROTOCOLS)}; {len(declared)} channels declared); in "
                "Foxglove: Open connection, Foxglove WebSocket; layout: docs/foxglove-layout.json",
                err=True,
            )
            await lv.run()
        finally:
            transport.close()

    run_async(main)  # Ctrl-C / SIGTERM: exit 0, quietly


@app.command()
def top(
    interval: Annotated[float, typer.Option(help="Seconds between redraws.")] = 1.0,
    once: Annotated[bool, typer.Option("--once", help="Print one picture and exit.")] = False,
) -> None:
    """A live terminal view: processes per host, arbiters' commands and behaviors, mode,
    e-stop and watchdog. `q` quits."""
    from damn.operator.top import run_top
    from damn.transport import open_zenoh

    if not (math.isfinite(interval) and interval > 0):
        fail(f"--interval must be > 0 s, got {interval}")

    async def main() -> None:
        transport = open_zenoh(client_settings())
        try:
            await run_top(transport, G.ns, interval=interval, once=once)
        finally:
            transport.close()

    run_async(main)


@app.command()
def plot(
    path: Annotated[Path, typer.Argument(help="MCAP recording (damn record).")],
    out: Annotated[Path, typer.Option("--out", "-o", help="PNG to write.")] = Path("out/run.png"),
    at: Annotated[
        list[float] | None,
        typer.Option(
            "--at", help="Draw the vote curves of the cycle at this time (s; repeatable)."
        ),
    ] = None,
    arbiter: Annotated[
        str | None, typer.Option(help="The turn arbiter (default: the one).")
    ] = None,
    vehicle: Annotated[str, typer.Option(help="The vehicle state key: state/NAME.")] = "vehicle",
) -> None:
    """Pictures of a run: trajectory, command and contributing behaviors over time, vote
    curves at chosen instants (s from the first arbiter cycle). A recording of several
    namespaces: the one of `damn --ns NAME plot`."""
    from damn.extras import MissingExtraError

    if not path.is_file():
        fail(f"{path}: no such file")
    try:
        from damn.operator.plot import load_run, render_run_png

        run = load_run(path, prefer_ns=G.ns, turn=arbiter, vehicle=vehicle)
        out.parent.mkdir(parents=True, exist_ok=True)
        render_run_png(run, out, at=list(at or []))
    except (ValueError, MissingExtraError) as e:
        fail(str(e))
    lo, hi = run.span
    typer.echo(f"wrote {out} ({len(run.reports)} cycles of '{run.turn}', {lo:.1f} .. {hi:.1f} s)")


def rearbitrate_command(
    path: Path,
    *,
    sets: list[str],
    strategy: str | None,
    deployment: Path | None,
    plot_path: Path | None,
    as_json: bool,
) -> None:
    """``damn replay F.mcap --rearbitrate``: exit 0 when every compared command came out
    bit-identical (or when asked a what-if), 1 when a plain re-decision differs."""
    from damn.extras import MissingExtraError
    from damn.operator.rearbitrate import parse_sets, rearbitrate

    if not path.is_file():
        fail(f"{path}: no such file")
    if deployment is not None and not deployment.is_file():
        fail(f"--deployment {deployment}: no such file")
    try:
        overrides = parse_sets(sets)
        result = rearbitrate(
            path, overrides=overrides, strategy=strategy, deployment=deployment, prefer_ns=G.ns
        )
    except (ValueError, MissingExtraError) as e:
        fail(str(e).splitlines()[0])
    if plot_path is not None:
        try:
            from damn.operator.plot import render_rearbitration_png

            plot_path.parent.mkdir(parents=True, exist_ok=True)
            render_rearbitration_png(result, plot_path)
        except MissingExtraError as e:
            fail(str(e))
    if as_json:
        typer.echo(json.dumps(result.as_dict(), indent=2))
    else:
        for line in result.lines():
            typer.echo(line)
        if plot_path is not None:
            typer.echo(f"plot: {plot_path}")
    what_if = bool(overrides) or strategy is not None
    if not what_if and not result.exact:
        raise typer.Exit(1)
