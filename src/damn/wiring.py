"""Declared wiring: what each node publishes and subscribes (layer 2).

Every :class:`~damn.node.Node` answers :meth:`~damn.node.Node.wiring` from its
configuration alone (``__init__`` is pure configuration), so a deployment can
be checked offline, before anything starts: :func:`check` matches every
vote publication with a subscriber of the same message type whose
``accepts`` says the votes' command space fits, and refuses two processes
publishing the same command key.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from damn.topics import keyexpr_matches


@dataclass(frozen=True)
class Port:
    """One key (publishers: concrete) or key expression (subscribers) and its type.

    A publisher of votes sets ``space`` (its command space: a ``CommandSpace``
    or anything with the attributes its arbiter compares); a subscriber may
    set ``accepts(space) -> reason | None``.
    """

    key: str
    type: Any
    accepts: Callable[[Any], str | None] | None = None
    space: Any = None
    names: tuple[str, ...] = ()  # a vote subscriber: the behaviors its weight table names


@dataclass
class Wiring:
    """A node's declared ports."""

    publishes: list[Port] = field(default_factory=list)
    subscribes: list[Port] = field(default_factory=list)


def _tail(key: str, prefix: str) -> str:
    return key[len(prefix) :] if key.startswith(prefix) else key


def votes_arbiter(key: str) -> str | None:
    """The arbiter of a ``.../votes/<arbiter>/...`` key or expression, else None."""
    if "/votes/" not in key:
        return None
    return key.split("/votes/", 1)[1].split("/", 1)[0]


def check(nodes: dict[str, Wiring], prefix: str = "") -> list[str]:
    """Problems in the wiring of ``nodes`` (process name -> its ports); empty: fine.

    - every ``.../votes/<arbiter>/<name>`` publication needs a subscriber of the
      same type whose ``accepts`` takes its space;
    - a ``.../cmd/<x>`` key has at most one publisher, and one read by a
      process (a bridge) has one.
    Keys are shown without ``prefix`` (e.g. ``damn/<ns>/``).
    """
    problems: list[str] = []
    commands: dict[str, str] = {}
    for name, w in nodes.items():
        for p in w.publishes:
            if "/cmd/" not in p.key:
                continue
            other = commands.get(p.key)
            if other is not None and other != name:
                problems.append(
                    f"{name!r} and {other!r} both publish {_tail(p.key, prefix)}: "
                    f"arbiter {p.key.rsplit('/', 1)[-1]!r} defined twice"
                )
            commands.setdefault(p.key, name)
    published = {p.key: name for name, w in nodes.items() for p in w.publishes}
    for name, w in nodes.items():
        for s in w.subscribes:
            if "/cmd/" in s.key and not any(keyexpr_matches(s.key, k) for k in published):
                problems.append(
                    f"{name!r} reads {_tail(s.key, prefix)}, which no process publishes "
                    f"(commands: {sorted(_tail(k, prefix) for k in published if '/cmd/' in k) or 'none'})"
                )
    voters = sorted(
        {a for w in nodes.values() for s in w.subscribes if (a := votes_arbiter(s.key))}
    )
    for name, w in nodes.items():
        for p in w.publishes:
            arbiter = votes_arbiter(p.key)
            if arbiter is None:
                continue
            subs = [
                (other, s)
                for other, ow in nodes.items()
                for s in ow.subscribes
                if keyexpr_matches(s.key, p.key)
            ]
            if not subs:
                problems.append(
                    f"behavior {name!r} votes for arbiter {arbiter!r}, which no process runs "
                    f"(arbiters: {voters or 'none'})"
                )
                continue
            typed = [(o, s) for o, s in subs if s.type is p.type]
            if not typed:
                kinds = sorted({getattr(s.type, "__name__", str(s.type)) for _, s in subs})
                problems.append(
                    f"behavior {name!r} sends {getattr(p.type, '__name__', p.type)} to arbiter "
                    f"{arbiter!r}, which reads {', '.join(kinds)}"
                )
                continue
            for _other, s in typed:
                reason = (
                    s.accepts(p.space) if s.accepts is not None and p.space is not None else None
                )
                if reason is not None:
                    problems.append(f"behavior {name!r} {reason}")
    return problems
