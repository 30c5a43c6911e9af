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
    group = "perception"            # optional: nodes of one group share one OS process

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

# Link settings of a deployment's sessions unless [zenoh] says otherwise (docs/reliability.md):
# a link to a host that went away is dropped after 1 s, and a lost router is retried every
# 0.25 s (at 0.5 s, driving resumed 0.65-0.88 s after a heal: too near the 1 s asked for).
DEFAULT_LEASE_S = 1.0
DEFAULT_CONNECT_RETRY_S = 0.25
ROUTER_NAME = "router"  # with a [hub], the process name of each host's router


class DeploymentError(ValueError):
    """A deployment file that must not be started; the message names the field."""


class HostSpec(BaseModel):
    """A machine of the deployment.

    With a ``[hub]``, every host's supervisor runs a Zenoh router listening on
    ``address:router_port`` (the hub host's is the hub, on ``hub.port``); the host's
    own processes and commands are clients of it, and the routers join the hub.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    address: str = "127.0.0.1"
    router_port: int = Field(default=0, ge=0, le=65535)  # 0: a free port, chosen at start


class HubSpec(BaseModel):
    """The Zenoh router that every other host's router joins (run by ``damn up`` in-process)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    host: str = "localhost"
    port: int = Field(default=0, ge=0, le=65535)


class TlsSpec(BaseModel):
    """``[security.tls]``: mutual TLS on every link (PEM files, relative to the deployment
    file; ``{host}`` in ``cert`` and ``key`` is the host's name). ``damn certs FILE``
    writes them (:mod:`damn.deploy.certs`); each host needs the CA, its own certificate
    and its own key."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    ca: Path
    cert: str = "{host}.pem"
    key: str = "{host}.key"

    @field_validator("cert", "key")
    @classmethod
    def _per_host(cls, v: str) -> str:
        if "{host}" not in v:
            raise ValueError(f"must contain {{host}} (each host has its own), got {v!r}")
        try:
            v.format(host="h")
        except (KeyError, IndexError, ValueError):
            raise ValueError(f"only {{host}} may stand in braces, got {v!r}") from None
        return v

    def cert_of(self, host: str) -> Path:
        return Path(self.cert.format(host=host))

    def key_of(self, host: str) -> Path:
        return Path(self.key.format(host=host))

    def relative_to(self, folder: Path) -> TlsSpec:
        """The same files with relative paths taken from ``folder``."""

        def at(path: str) -> str:
            return path if Path(path).is_absolute() else str(folder / path)

        return TlsSpec(ca=Path(at(str(self.ca))).resolve(), cert=at(self.cert), key=at(self.key))


class SecuritySpec(BaseModel):
    """``[security]``: who may join the deployment's Zenoh network and publish what.

    ``secret_file`` (relative to the deployment file; the same file on every host)
    turns on Zenoh user/password authentication: every session's user is its process
    name (``router@<host>``, ``supervisor@<host>``, ``cli@<host>`` for local commands),
    its password the HMAC-SHA256 of that name under the secret; each router accepts
    only its users and refuses the puts they may not make
    (:mod:`damn.deploy.security`). ``tls`` makes every link mutual TLS: only hosts
    holding a certificate of the deployment's CA connect at all.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    secret_file: Path | None = None
    tls: TlsSpec | None = None

    @model_validator(mode="after")
    def _something(self) -> SecuritySpec:
        if self.secret_file is None and self.tls is None:
            raise ValueError("set secret_file (users and access control), tls, or both")
        return self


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
    group: str | None = Field(
        None, description="run in this group's process (one OS process, one Zenoh session)"
    )

    @field_validator("name")
    @classmethod
    def _name(cls, v: str) -> str:
        return check_name(v, "process name")

    @field_validator("group")
    @classmethod
    def _group(cls, v: str | None) -> str | None:
        return None if v is None else check_name(v, "group name")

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
    security: SecuritySpec | None = None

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
            if p.name == ROUTER_NAME and self.hub is not None:
                raise ValueError(
                    f"process[{i}].name: {p.name!r} is reserved for the host's Zenoh router"
                )
            seen.add(p.name)
            if p.host not in self.hosts:
                raise ValueError(
                    f"process[{i}].host: unknown host {p.host!r} (hosts: {sorted(self.hosts)})"
                )
        group_hosts: dict[str, str] = {}
        for i, p in enumerate(self.process):
            if p.group is None:
                continue
            if p.group in seen or (p.group == ROUTER_NAME and self.hub is not None):
                raise ValueError(
                    f"process[{i}].group: {p.group!r} is a process name: a group needs its own"
                )
            host = group_hosts.setdefault(p.group, p.host)
            if host != p.host:
                raise ValueError(
                    f"process[{i}].group: group {p.group!r} runs on host {host!r}, "
                    f"not {p.host!r} (one group is one process)"
                )
            if p.env:
                raise ValueError(
                    f"process[{i}].env: a process of group {p.group!r} shares the group's "
                    "environment (leave env out, or the process out of the group)"
                )
        if self.hub is not None and self.hub.host not in self.hosts:
            raise ValueError(f"hub.host: unknown host {self.hub.host!r}")
        if self.security is not None:
            if self.hub is None:
                raise ValueError("security: needs a [hub] (each host's router checks its users)")
            for i, p in enumerate(self.process):
                if ":" in p.name:  # a Zenoh dictionary line is user:password
                    raise ValueError(f"process[{i}].name: no ':' with [security] ({p.name!r})")
                if p.group is not None and ":" in p.group:
                    raise ValueError(f"process[{i}].group: no ':' with [security] ({p.group!r})")
            for h in self.hosts:
                if ":" in h:
                    raise ValueError(f"hosts.{h}: no ':' in a host name with [security]")
        return self

    @property
    def lease_s(self) -> float:
        """The Zenoh lease of every session ``damn up`` opens (``zenoh.lease_s``, else 1 s)."""
        return self.zenoh.lease_s if self.zenoh.lease_s is not None else DEFAULT_LEASE_S

    def grouped(self, group: str) -> Deployment:
        """This deployment with every process that is in no group put in ``group``
        (``damn up --group``), except those that set ``env`` (they keep their own)."""
        procs = [
            p if p.group is not None or p.env else p.model_copy(update={"group": group})
            for p in self.process
        ]
        data = {**self.model_dump(), "process": [p.model_dump() for p in procs]}
        try:
            return Deployment.model_validate(data)
        except ValidationError as e:
            raise DeploymentError(_format_errors(f"--group {group}", e, data)) from None

    def with_namespace(self, namespace: str) -> Deployment:
        """This deployment in ``namespace`` instead of its file's (the global ``--ns`` /
        ``DAMN_NS``: two copies of one deployment side by side on one machine)."""
        try:
            return self.model_copy(update={"namespace": check_name(namespace, "namespace")})
        except ValueError as e:
            raise DeploymentError(f"--ns: {e}") from None

    def groups_on(self, host: str) -> list[str]:
        """The groups of host ``host``, in the order of their first process."""
        return list(dict.fromkeys(p.group for p in self.processes_on(host) if p.group))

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
    if (
        isinstance(data.get("modes"), dict)
        and isinstance(procs, list)
        and not any(isinstance(p, dict) and p.get("entry") == MODE_MANAGER for p in procs)
    ):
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


def load_deployment(
    path: str | Path, overrides: dict[str, Any] | None = None, namespace: str | None = None
) -> Deployment:
    """Read and validate a deployment file; raise :class:`DeploymentError` naming the field.
    ``namespace`` (when given) replaces the file's (:meth:`Deployment.with_namespace`)."""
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
    dep = parse_deployment(data, str(p), overrides)
    sec = dep.security
    if sec is not None:
        update: dict[str, Any] = {}
        if sec.secret_file is not None and not sec.secret_file.is_absolute():
            update["secret_file"] = (p.parent / sec.secret_file).resolve()
        if sec.tls is not None:
            update["tls"] = sec.tls.relative_to(p.parent.resolve())
        dep = dep.model_copy(update={"security": sec.model_copy(update=update)})
    return dep if namespace is None else dep.with_namespace(namespace)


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
