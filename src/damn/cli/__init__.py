"""The ``damn`` command (layer 6).

Connection options come first and apply to every subcommand::

    damn --connect tcp/192.168.1.10:7447 --ns rover1 echo 'damn/rover1/cmd/**'

Without options, a command joins in peer mode with multicast scouting (one
laptop, no router), or with the settings in ``DAMN_ZENOH`` when set.

The commands live in one module per family, each registering on the shared
``app`` of :mod:`damn.cli.common` (which also holds the connection options and
the helpers):

- :mod:`damn.cli.mission`: ``run``, ``figure3``, ``figure4``, ``figure5``, ``demo``, ``bench``;
- :mod:`damn.cli.deploy`: ``check``, ``up``, ``down``, ``ps``, ``logs``,
  ``start``, ``stop``, ``swap``, ``estop``, ``mode``, ``weights``;
- :mod:`damn.cli.bus`: ``version``, ``echo``, ``pub``, ``nodes``, ``router``,
  ``record``, ``replay``, ``inspect``, ``export``;
- :mod:`damn.cli.operator`: ``view``, ``top``, ``plot`` (and ``replay --rearbitrate``).

This module exposes ``app`` and ``main`` (the console script ``damn``).
"""

from __future__ import annotations

import typer

from damn.cli import bus, deploy, mission, operator
from damn.cli.common import app
from damn.extras import MissingExtraError, extra_of

__all__ = ["app", "bus", "deploy", "main", "mission", "operator"]

# ``damn --help`` lists commands, then sub-apps, in this order; anything not
# named here follows in registration order.
_HELP_ORDER = (
    "version",
    "run",
    "echo",
    "pub",
    "nodes",
    "router",
    "figure3",
    "figure4",
    "figure5",
    "check",
    "up",
    "ps",
    "down",
    "logs",
    "start",
    "stop",
    "swap",
    "estop",
    "demo",
    "record",
    "replay",
    "inspect",
    "export",
    "view",
    "top",
    "plot",
    "bench",
    "mode",
    "weights",
)


def _help_position(name: str | None) -> int:
    return _HELP_ORDER.index(name) if name in _HELP_ORDER else len(_HELP_ORDER)


app.registered_commands.sort(
    key=lambda c: _help_position(c.name or (c.callback.__name__ if c.callback else None))
)
app.registered_groups.sort(key=lambda g: _help_position(g.name))


def main() -> None:
    """Console-script entry point: a missing extra is one line naming it, not a traceback."""
    try:
        app(prog_name="damn")
    except ModuleNotFoundError as e:
        found = extra_of(e.name)
        if found is None:
            raise
        error = e if isinstance(e, MissingExtraError) else MissingExtraError(*found)
        typer.secho(f"error: {error}", err=True, fg=typer.colors.RED)
        raise SystemExit(2) from None


if __name__ == "__main__":  # pragma: no cover
    main()
