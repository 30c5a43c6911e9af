"""Scenario files: reading (:func:`load_scenario`) and writing (:func:`save_scenario`) TOML.

A scenario is named by a TOML path, the bare name of a bundled scenario
(:mod:`damn.scenarios`) or ``gen:<kind>:<seed>`` (:func:`~damn.sim.generate.generate_scenario`).
The schema is :class:`~damn.sim.scenario.Scenario`.
"""

from __future__ import annotations

import difflib
import json
import os
import tomllib
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from damn.scenarios import list_scenarios, scenario_path
from damn.sim.generate import HARD_KINDS, SCENARIO_KINDS, generate_scenario
from damn.sim.scenario import Scenario

__all__ = [
    "ScenarioError",
    "UnknownScenario",
    "load_scenario",
    "save_scenario",
    "scenario_catalog",
    "scenario_to_toml",
]

GEN_FORM = "gen:FAMILY:SEED"
"""How a generated scenario is named: a family of :data:`SCENARIO_KINDS` or
:data:`HARD_KINDS` and an integer seed (``gen:clutter:3``)."""


class ScenarioError(ValueError):
    """A scenario file could not be read or is invalid; the message names file and field."""


class UnknownScenario(ScenarioError, FileNotFoundError):
    """No scenario has that name (nor is there such a file): the message names the
    known ones and, for a typo, the closest. Still a ``FileNotFoundError``, as before."""


def unknown_scenario(name: str) -> UnknownScenario:
    """The error for a name that is no bundled scenario, no ``gen:`` spec and no file."""
    names = list_scenarios()
    close = difflib.get_close_matches(name.removesuffix(".toml"), names, n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    families = ", ".join(SCENARIO_KINDS + HARD_KINDS)
    return UnknownScenario(
        f"unknown scenario {name!r}{hint}; known: {', '.join(names)}; "
        f"or {GEN_FORM} with FAMILY one of {families}; or a .toml file"
    )


def scenario_catalog() -> list[tuple[str, str]]:
    """``(name, description)`` of every bundled scenario, then ``(gen:FAMILY:SEED, what
    that family generates)`` of every generator family (its seed-0 scenario's
    description): what ``damn demo --list`` prints."""
    rows = [(name, load_scenario(name).description) for name in list_scenarios()]
    for kind in SCENARIO_KINDS + HARD_KINDS:
        rows.append((f"gen:{kind}:SEED", generate_scenario(kind, 0).description))
    return rows


def load_scenario(path_or_name: str | os.PathLike[str]) -> Scenario:
    """Load a scenario from a TOML file, or a bundled scenario by bare name.

    A :class:`~pathlib.Path`, or a string ending in ``.toml`` or containing a path
    separator, is read as a file; any other string (``"default"``) is resolved with
    :func:`damn.scenarios.scenario_path`. A missing top-level ``name`` defaults to the
    file stem. Raises :class:`ScenarioError` for malformed TOML or invalid content (the
    message lists each offending field), :class:`UnknownScenario` (a ``ScenarioError``
    and a ``FileNotFoundError``) when nothing is found.
    ``gen:<kind>:<seed>`` generates one with :func:`generate_scenario` instead.

    ``extends = "<name or path>"`` at the top starts from that scenario: a table
    (``[start]``, ``[vehicle]``, ...) updates the base's key by key, any other key
    (``goal``, ``[[circles]]``, ...) replaces it; a relative path is taken from the
    file's directory.
    """
    data = _scenario_data(path_or_name, ())
    source = data.pop("_source", str(path_or_name))
    try:
        return Scenario.model_validate(data)
    except ValidationError as exc:
        raise ScenarioError(f"{source}: {exc}") from exc


def _scenario_data(path_or_name: str | os.PathLike[str], seen: tuple[Path, ...]) -> dict[str, Any]:
    """The TOML data of a scenario, ``extends`` resolved; ``_source`` names the file."""
    if isinstance(path_or_name, str) and path_or_name.startswith("gen:"):
        _, kind, seed = [*path_or_name.split(":"), "0"][:3]
        close = difflib.get_close_matches(kind, SCENARIO_KINDS + HARD_KINDS, n=1)
        hint = f" (did you mean 'gen:{close[0]}:{seed}'?)" if close and close[0] != kind else ""
        try:
            return generate_scenario(kind, int(seed)).model_dump()
        except ValueError as exc:
            raise ScenarioError(f"{path_or_name}: {exc}{hint}; the form is {GEN_FORM}") from None
    if isinstance(path_or_name, str) and not (
        path_or_name.endswith(".toml") or "/" in path_or_name or os.sep in path_or_name
    ):
        try:
            path = scenario_path(path_or_name)
        except (FileNotFoundError, ValueError):
            raise unknown_scenario(path_or_name) from None
    else:
        path = Path(path_or_name)
    try:
        with path.open("rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError:
        raise UnknownScenario(f"{path}: no such scenario file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{path}: invalid TOML: {exc}") from exc
    data.setdefault("name", path.stem)
    base = data.pop("extends", None)
    if base is not None:
        if not isinstance(base, str):
            raise ScenarioError(f"{path}: extends must be a scenario name or path, got {base!r}")
        if path.resolve() in seen:
            raise ScenarioError(f"{path}: extends itself (via {[str(p) for p in seen]})")
        if base.endswith(".toml") or "/" in base:
            base = str(path.parent / base)
        merged = _scenario_data(base, (*seen, path.resolve()))
        merged.pop("_source", None)
        for key, value in data.items():
            old = merged.get(key)
            merged[key] = (
                {**old, **value} if isinstance(old, dict) and isinstance(value, dict) else value
            )
        data = merged
    data["_source"] = str(path)
    return data


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, str):
        # JSON string escapes are a subset of TOML basic-string escapes.
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def scenario_to_toml(scenario: Scenario) -> str:
    """Serialize ``scenario`` to TOML text that :func:`load_scenario` reads back equal."""
    data = scenario.model_dump()
    lines: list[str] = []
    tables = ("start", "vehicle", "sensor", "road")
    arrays = ("circles", "polygons")
    for key, value in data.items():
        if key not in tables and key not in arrays:
            lines.append(f"{key} = {_toml_value(value)}")
    for key in tables:
        if data[key] is None:
            continue
        lines.append("")
        lines.append(f"[{key}]")
        for k, v in data[key].items():
            lines.append(f"{k} = {_toml_value(v)}")
    for key in arrays:
        for item in data[key]:
            lines.append("")
            lines.append(f"[[{key}]]")
            for k, v in item.items():
                lines.append(f"{k} = {_toml_value(v)}")
    return "\n".join(lines) + "\n"


def save_scenario(scenario: Scenario, path: str | os.PathLike[str]) -> None:
    """Write ``scenario`` as a TOML file at ``path`` (see :func:`scenario_to_toml`)."""
    Path(path).write_text(scenario_to_toml(scenario), encoding="utf-8")
