"""The mission commands: run one node, reproduce Figure 3, fly the demo, benchmark.

``damn run`` (one node as this process), ``damn figure4`` (field-of-regard voting),
``damn figure5`` (the map-based path arbiter),
``damn figure3`` (the paper's command
fusion figure), ``damn demo`` (the simulated mission over Zenoh) and the
``damn bench`` sub-app (``damn bench nav``, imported only when it runs).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated, Any

import typer

from damn.cli.common import G, app, fail, parse_params, run_async, settings
from damn.extras import require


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

    values = parse_params(param, params)
    values.setdefault("ns", G.ns)
    try:
        node = make_node(entry, name, values)
    except ValueError as e:
        fail(str(e))
    code = run_node(node, settings(), sim_time=sim_time or None)
    raise typer.Exit(code)


@app.command(hidden=True)
def group(
    name: Annotated[str, typer.Argument(help="The group's name (from the deployment file).")],
) -> None:
    """Run a group process: several nodes on one Zenoh session, started by the
    supervisor through stdin (see damn.group)."""
    from damn.group import run_group

    raise typer.Exit(run_group(name, settings()))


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
    _figure(result, format_figure3, render_figure3_png, out, as_json)


def _figure(result: Any, fmt: Any, render: Any, out: Path | None, as_json: bool) -> None:
    """Print a figure's result (text or one JSON object) and draw it to ``out``."""
    if out is not None:
        render(result, out)
    if as_json:
        d = result.as_dict()
        if out is not None:
            d["png"] = str(out)
        typer.echo(json.dumps(d))
    else:
        typer.echo(fmt(result))
        if out is not None:
            typer.echo(f"wrote {out}")


@app.command()
def figure4(
    out: Annotated[Path | None, typer.Option(help="Write the picture to this PNG.")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
) -> None:
    """The paper's Figure 4 (field-of-regard voting): a scene, the choice, a picture."""
    from damn.figure4 import compute_figure4, format_figure4, render_figure4_png

    _figure(compute_figure4(), format_figure4, render_figure4_png, out, as_json)


@app.command()
def figure5(
    out: Annotated[Path | None, typer.Option(help="Write the picture to this PNG.")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
) -> None:
    """The paper's Figure 5 (map-based path arbiter): a scene, the choice, a picture."""
    from damn.figure5 import compute_figure5, format_figure5, render_figure5_png

    _figure(compute_figure5(), format_figure5, render_figure5_png, out, as_json)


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
    out: Annotated[
        Path | None,
        typer.Option(help="Output directory (default out/demo; with --ns NS, out/NS)."),
    ] = None,
    deployment: Annotated[Path, typer.Option(help="Deployment template.")] = Path(
        "deployments/demo.toml"
    ),
    show_logs: Annotated[bool, typer.Option(help="Stream every process's output.")] = False,
    group: Annotated[
        str | None, typer.Option(help="Run every node in this one group process.")
    ] = None,
    list_scenarios: Annotated[
        bool, typer.Option("--list", help="List the scenarios and generator families; exit.")
    ] = False,
) -> None:
    """The simulated mission: simulator, behaviors, arbiters and bridge as processes over Zenoh."""
    if list_scenarios:
        from damn.sim.files import scenario_catalog

        for name, description in scenario_catalog():
            typer.echo(f"{name:<22} {description.split('. ', 1)[0].rstrip('.')}")
        return
    require("viz", "the demo's pictures")  # before the mission, not after it
    from damn.demo import demo_out_dir, run_demo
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
            out_dir=out if out is not None else demo_out_dir(G.ns_given),
            echo_logs=show_logs,
            out=None if (headless or as_json) else sys.stdout,
            group=group,
            namespace=G.ns_given,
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
        "recoveries",
    ):
        typer.echo(f"  {k:<18} {summary[k]}")
    if len(summary["modes"]) > 1:
        typer.echo(f"  {'modes':<18} {' -> '.join(summary['modes'])}")
    if "route_seen" in summary:  # the camera head: the arbiter's, a fixed forward one, a sweep
        seen, at, area = (summary[k] for k in ("route_seen", "obstacles_seen_at_m", "area_seen_m2"))
        typer.echo("  camera             route seen ahead / obstacles first seen at / area")
        for cam in seen:
            typer.echo(
                f"    {cam:<16} {100 * seen[cam]:5.1f} % / {at[cam]:5.1f} m / {area[cam]:6.0f} m²"
            )
    typer.echo(f"  trajectory         {summary['trajectory_png']}")
    if "votes_png" in summary:
        typer.echo(f"  votes              {summary['votes_png']}")
    typer.echo(f"  summary            {summary['summary_json']}")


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
    require("viz", "the benchmark's plots")
    import importlib

    from damn.deploy import add_project_paths

    if not deployment.exists():
        fail(f"{deployment} not found: run from the project's root (or pass --deployment)")
    add_project_paths(deployment)
    try:  # the benchmark lives with the project (benchmarks/navbench.py), not in the library
        navbench = importlib.import_module("benchmarks.navbench")
    except ImportError as e:
        fail(f"the navigation benchmark is the project's benchmarks/navbench.py: {e}")
    path = navbench.bench_nav(out, quick=quick, deployment=deployment)
    typer.echo(f"wrote {path}")
