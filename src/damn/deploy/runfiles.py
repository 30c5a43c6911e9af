"""Run files: how local commands find a running supervisor (layer 6).

While ``damn up`` runs, it leaves ``<run dir>/<namespace>.json`` (0600): the
namespace, the host, the hub's and this host's router's endpoints, the
supervisor's pid, the deployment file and the Zenoh settings of local commands
(with ``[security]``, the credentials of ``cli@<host>``). ``damn ps``, ``damn
down`` and friends read it to reach the supervisor through this host's router;
a run file whose pid is gone is no run file.
"""

from __future__ import annotations

import asyncio
import json
import os
from pathlib import Path
from typing import Any, Protocol

from damn.deploy import security
from damn.deploy.spec import Deployment
from damn.settings import ZenohSettings


class Reachable(Protocol):
    """What a run file records: a host's endpoints and its clients' settings."""

    @property
    def dep(self) -> Deployment: ...
    @property
    def host(self) -> str: ...
    @property
    def hub_endpoint(self) -> str | None: ...
    @property
    def router_endpoint(self) -> str | None: ...
    def child_settings(self, user: str | None = None) -> ZenohSettings: ...


def run_dir() -> Path:
    """Where running supervisors leave their run files (``DAMN_RUN_DIR``)."""
    return Path(os.environ.get("DAMN_RUN_DIR", f"/tmp/damn-{os.getuid()}"))


def write_run_file(sup: Reachable, deployment_path: str) -> Path:
    """Tell local clients (`damn ps`, `damn down`) how to reach this supervisor."""
    d = run_dir()
    d.mkdir(parents=True, exist_ok=True)
    path = d / f"{sup.dep.namespace}.json"
    path.unlink(missing_ok=True)
    # 0600: with [security] it holds the credentials of local commands (cli@<host>).
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(
            json.dumps(
                {
                    "namespace": sup.dep.namespace,
                    "host": sup.host,
                    "hub": sup.hub_endpoint,
                    "router": sup.router_endpoint,  # this host's router: local commands connect here
                    "pid": os.getpid(),
                    "deployment": deployment_path,
                    "settings": json.loads(
                        sup.child_settings(security.cli_user(sup.host)).to_env()
                    ),
                }
            )
        )
    return path


def read_run_file(ns: str) -> dict[str, Any] | None:
    """The run file of namespace ``ns`` if its supervisor is still alive."""
    path = run_dir() / f"{ns}.json"
    try:
        info: dict[str, Any] = json.loads(path.read_text())
        os.kill(int(info["pid"]), 0)
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return info


def running_namespaces() -> list[str]:
    """The namespaces whose supervisor runs on this machine (live run files), sorted."""
    d = run_dir()
    if not d.is_dir():
        return []
    return sorted(p.stem for p in d.glob("*.json") if read_run_file(p.stem) is not None)


async def wait_run_file(ns: str, poll_s: float = 0.2) -> dict[str, Any]:
    """Until a supervisor of namespace ``ns`` runs here: its run file (``damn record``
    started before ``damn up``)."""
    while True:
        info = read_run_file(ns)
        if info is not None:
            return info
        await asyncio.sleep(poll_s)
