"""The registry of command-space kinds (layer 1: no I/O, standard library only).

A command space's ``kind`` names what its options are: ``"curvature"`` (1/m,
positive turns left), ``"speed"`` (m/s), a camera head's ``"pan"`` / ``"tilt"``
(rad). The list is open: a package that brings a new command space registers
its kind once, at import, before it builds a space of that kind::

    from damn.kinds import register_kind

    register_kind("heading", unit="rad", doc="a boat's heading over ground, CCW from east")

Who checks what:

- building a :class:`~damn.spaces.CommandSpace` checks its kind here, so a typo
  in a behavior or an arbiter's configuration fails where it is made, naming the
  known kinds;
- the wire (:class:`~damn.messages.SpaceSpec`) checks only that a kind is a
  well-formed name (:func:`check_kind_name`), so a process that has not imported
  the plugin (a recorder, ``damn echo``, a viewer) still decodes, stores and
  shows its votes; an arbiter counts a vote only when the vote's axes are its
  own (the ``space`` status otherwise).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

__all__ = ["SpaceKind", "check_kind_name", "kind_info", "known_kinds", "register_kind"]

_NAME = re.compile(r"^[a-z][a-z0-9_.-]{0,63}$")


@dataclass(frozen=True, slots=True)
class SpaceKind:
    """What a kind's options are: its ``name``, the ``unit`` of its values (SI, e.g.
    ``"1/m"``, ``"m/s"``, ``"rad"``; ``""`` for a unitless one) and a line of ``doc``."""

    name: str
    unit: str = ""
    doc: str = ""


_KINDS: dict[str, SpaceKind] = {}


def check_kind_name(name: str) -> str:
    """``name`` if it is a well-formed kind name (lower case letters, digits, ``_ . -``,
    starting with a letter, at most 64 characters), else ValueError."""
    if not isinstance(name, str) or not _NAME.match(name):
        raise ValueError(
            f"command space kind {name!r} is not a name: lower case letters, digits, '_', "
            "'.', '-', starting with a letter, at most 64 characters"
        )
    return name


def register_kind(name: str, *, unit: str = "", doc: str = "") -> SpaceKind:
    """Make ``name`` a known command-space kind (at import of the package that brings it).

    Registering a kind again with the same unit is a no-op (a module imported twice);
    with another unit it is a ValueError: two packages disagree on what the kind means.
    """
    kind = SpaceKind(check_kind_name(name), unit, doc)
    old = _KINDS.get(name)
    if old is not None:
        if old.unit != unit:
            raise ValueError(
                f"command space kind {name!r} is registered already with unit {old.unit!r}, "
                f"not {unit!r}"
            )
        return old
    _KINDS[name] = kind
    return kind


def known_kinds() -> frozenset[str]:
    """The names of every registered kind (a snapshot)."""
    return frozenset(_KINDS)


def kind_info(name: str) -> SpaceKind:
    """The registered kind ``name``; ValueError naming the known kinds if it is not one."""
    try:
        return _KINDS[name]
    except KeyError:
        raise ValueError(
            f"unknown command space kind {name!r}; known: {sorted(_KINDS)} (a package that "
            "brings a new kind registers it with damn.kinds.register_kind)"
        ) from None


register_kind("curvature", unit="1/m", doc="steering curvature, 1/turn radius, positive left")
register_kind("speed", unit="m/s", doc="forward speed, negative reverses")
register_kind("pan", unit="rad", doc="a camera head's pan, positive left, vehicle frame")
register_kind("tilt", unit="rad", doc="a camera head's tilt, positive down")
