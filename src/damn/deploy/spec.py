"""Deployment files (layer 6): what runs where, validated before anything starts.

A deployment is a TOML file (read with :mod:`tomllib`, validated by pydantic)::

    name = "demo"
    namespace = "demo"
    sim_time = true                 # every node follows the simulator's clock

    [vars]                          # ${name} anywhere below is replaced by the value
    scenario = "default"

    [hub]                           # an in-process Zenoh router run by `damn up`
    host = "localhost"              # on this host (its address from [hosts])
    port = 0                        # 0: a free port, chosen at start

    [hosts.localhost]
    address = "127.0.0.1"

    [[process]]
    name = "avoid"
    entry = "behaviors.avoid:AvoidObstacles"
    params = { rate_hz = 10 }
    restart = "on-failure"

    [modes]                         # optional: the mode manager's tables
    initial = "road"
    [modes.table.road.turn]         # mode -> arbiter -> behavior -> weight
    avoid = 1.0

Moving from a laptop to a rover changes only ``[hosts]`` (and ``host =`` of
processes). :func:`load_deployment` refuses a bad file naming the field and
value; :func:`check_wiring` then checks what a schema cannot: every entry
loads and accepts its parameters, every behavior's arbiter exists, command
spaces agree, weight tables and exclusive groups name real behaviors.
"""

from __future__ import annotations

import os
import re
import sys
import tomllib
from pathlib import Path
from typing import Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    StrictBool,
    ValidationError,
    field_validator,
    model_validator,
)

from damn.modes import ModesSpec
from damn.settings import ZenohSettings
from damn.topics import check_name


class DeploymentError(ValueError):
    """A deployment file that must not be started; the message names the field."""


class HostSpec(BaseModel):
    """A machine of the deployment."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    address: str = "127.0.0.1"


class HubSpec(BaseModel):
    """The Zenoh router that ``damn up`` runs in-process on one host."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    host: str = "localhost"
    port: int = Field(default=0, ge=0, le=65535)


class ProcessSpec(BaseModel):
    """One supervised process."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str
    entry: str
    host: str = "localhost"
    params: dict[str, Any] = Field(default_factory=dict)
    restart: Literal["never", "on-failure", "always"] = "on-failure"
    max_restarts: int = Field(5, ge=0)
    backoff_s: float = Field(0.5, gt=0)
    healthy_s: float = Field(
        60.0, gt=0, description="after running this long, the restart count starts over"
    )
    env: dict[str, str] = Field(default_factory=dict)
    enabled: StrictBool = True

    @field_validator("name")
    @classmethod
    def _name(cls, v: str) -> str:
        return check_name(v, "process name")

    @field_validator("entry")
    @classmethod
    def _entry(cls, v: str) -> str:
        if ":" not in v:
            raise ValueError("must be 'module:Class' or 'path/file.py:Class'")
        return v


class Deployment(BaseModel):
    """A whole deployment file."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str
    namespace: str = "default"
    sim_time: StrictBool = False
    zenoh: ZenohSettings = Field(default_factory=lambda: ZenohSettings(multicast_scouting=False))
    hub: HubSpec | None = Field(default_factory=lambda: HubSpec())
    hosts: dict[str, HostSpec] = Field(default_factory=lambda: {"localhost": HostSpec()})
    process: list[ProcessSpec]
    modes: ModesSpec | None = None

    @field_validator("namespace")
    @classmethod
    def _ns(cls, v: str) -> str:
        return check_name(v, "namespace")

    @model_validator(mode="after")
    def _refs(self) -> Deployment:
        seen: set[str] = set()
        for i, p in enumerate(self.process):
            if p.name in seen:
                raise ValueError(f"process[{i}].name: duplicate name {p.name!r}")
            seen.add(p.name)
            if p.host not in self.hosts:
                raise ValueError(
                    f"process[{i}].host: unknown host {p.host!r} (hosts: {sorted(self.hosts)})"
                )
        if self.hub is not None and self.hub.host not in self.hosts:
            raise ValueError(f"hub.host: unknown host {self.hub.host!r}")
        return self

    def processes_on(self, host: str) -> list[ProcessSpec]:
        return [p for p in self.process if p.host == host and p.enabled]

    def by_name(self, name: str) -> ProcessSpec:
        for p in self.process:
            if p.name == name:
                return p
        raise KeyError(name)


def _format_errors(source: str, err: ValidationError, data: dict[str, Any]) -> str:
    lines = [f"{source}: invalid deployment"]
    for e in err.errors():
        loc = e["loc"]
        parts: list[str] = []
        node: Any = data
        for item in loc:
            if isinstance(item, int):
                label = ""
                if (
                    isinstance(node, list)
                    and 0 <= item < len(node)
                    and isinstance(node[item], dict)
                ):
                    nm = node[item].get("name")
                    label = f" ({nm!r})" if nm else ""
                parts.append(f"[{item}]{label}")
            else:
                parts.append(("." if parts else "") + str(item))
            try:
                node = node[item]
            except (KeyError, IndexError, TypeError):
                node = None
        msg = e["msg"].removeprefix("Value error, ")
        if not parts:  # cross-field checks name their own field in the message
            lines.append(f"  {msg}")
            continue
        value = e.get("input")
        shown = "" if isinstance(value, dict | list) else f" (got {value!r})"
        lines.append(f"  {''.join(parts)}: {msg}{shown}")
    return "\n".join(lines)


MODE_MANAGER = "damn.modes:ModeManager"
_VAR = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)\}")


def substitute(obj: Any, variables: dict[str, Any], where: str = "") -> Any:
    """Replace ``${name}`` by ``variables[name]`` in every string of ``obj``.

    A string that is exactly ``"${name}"`` becomes the value itself (a list stays a
    list); inside a longer string the value is inserted as text. An unknown name
    raises :class:`DeploymentError` naming where it was used.
    """
    if isinstance(obj, dict):
        return {k: substitute(v, variables, f"{where}.{k}" if where else k) for k, v in obj.items()}
    if isinstance(obj, list):
        return [substitute(v, variables, f"{where}[{i}]") for i, v in enumerate(obj)]
    if not isinstance(obj, str) or "${" not in obj:
        return obj

    def value(name: str) -> Any:
        if name not in variables:
            raise DeploymentError(
                f"{where}: unknown variable ${{{name}}} (vars: {sorted(variables)})"
            )
        return variables[name]

    whole = _VAR.fullmatch(obj)
    if whole:
        return value(whole.group(1))
    return _VAR.sub(lambda m: str(value(m.group(1))), obj)


def parse_deployment(
    data: dict[str, Any], source: str = "<deployment>", overrides: dict[str, Any] | None = None
) -> Deployment:
    """Validate already-parsed TOML data; raise :class:`DeploymentError`.

    ``[vars]`` values are substituted for ``${name}`` everywhere else (see
    :func:`substitute`); ``overrides`` replace some of them (``damn demo
    --scenario`` does). A ``[modes]`` section without a mode-manager process gets
    one, named ``modes``.
    """
    variables = dict(data.get("vars", {}))
    variables.update(overrides or {})
    data = {k: v for k, v in data.items() if k != "vars"}
    data = substitute(data, variables)
    procs = data.get("process")
    if isinstance(data.get("modes"), dict) and isinstance(procs, list):
        if not any(isinstance(p, dict) and p.get("entry") == MODE_MANAGER for p in procs):
            data = {
                **data,
                "process": [
                    *procs,
                    {"name": "modes", "entry": MODE_MANAGER, "params": {"modes": data["modes"]}},
                ],
            }
    try:
        return Deployment.model_validate(data)
    except ValidationError as e:
        raise DeploymentError(_format_errors(source, e, data)) from None


def load_deployment(path: str | Path, overrides: dict[str, Any] | None = None) -> Deployment:
    """Read and validate a deployment file; raise :class:`DeploymentError` naming the field."""
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise DeploymentError(f"{p}: no such file") from None
    except IsADirectoryError:
        raise DeploymentError(f"{p}: is a folder, not a deployment file") from None
    except UnicodeDecodeError as e:
        raise DeploymentError(f"{p}: not UTF-8 text (byte {e.start}): {e.reason}") from None
    except tomllib.TOMLDecodeError as e:
        raise DeploymentError(f"{p}: not valid TOML: {e}") from None
    return parse_deployment(data, str(p), overrides)


def project_root(deployment_path: Path) -> Path:
    """The project a deployment file belongs to: the parent of its ``deployments/``
    folder, or the file's own folder when it is not in one. Relative ``file.py:Class``
    entries are resolved against it, by ``damn check`` and the supervisor alike."""
    folder = Path(deployment_path).resolve().parent
    return folder.parent if folder.name == "deployments" else folder


def add_project_paths(deployment_path: Path) -> None:
    """Make the project's modules (``behaviors``, ``bridges``) importable here, as the
    supervisor makes them importable in its children."""
    for p in (str(project_root(deployment_path)), os.getcwd()):
        if p not in sys.path:
            sys.path.insert(0, p)
