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
  ``record``, ``replay``, ``inspect``, ``export``.

This module exposes ``app`` and ``main`` (the console script ``damn``).
"""

from __future__ import annotations

from damn.cli import bus, deploy, mission
from damn.cli.common import app

__all__ = ["app", "bus", "deploy", "main", "mission"]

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
    """Console-script entry point."""
    app(prog_name="damn")


if __name__ == "__main__":  # pragma: no cover
    main()
