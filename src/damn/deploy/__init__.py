"""Deployments (layer 6): what runs where, checked before anything starts, and the
supervisor that runs it.

- :mod:`damn.deploy.spec` — the deployment file: schema (pydantic), ``[vars]``,
  loading with errors that name the field.
- :mod:`damn.deploy.check` — wiring checks from the nodes' declarations; ``validate``.
- :mod:`damn.deploy.supervisor` — ``damn up``: the host's pieces composed (router,
  children, monitoring, e-stop memory), from
  :mod:`~damn.deploy.links` (the Zenoh settings of the host's router and children),
  :mod:`~damn.deploy.processes` (spawning, log pumping, groups, restarts),
  :mod:`~damn.deploy.swap` with :mod:`~damn.deploy.readiness` (hot swap, a
  readiness probe per role), :mod:`~damn.deploy.ctl` (the control queryable and
  its client) and :mod:`~damn.deploy.runfiles` (how local commands find it).
- :mod:`damn.deploy.router` — the host's Zenoh router as a supervised process.
- :mod:`damn.deploy.reload` — ``damn up --reload``: swap a behavior when its file changes.
- :mod:`damn.deploy.doctor` — ``damn doctor``: contradicting settings, hosts' clocks.
"""

from __future__ import annotations

from .check import check_wiring, validate
from .spec import (
    MODE_MANAGER,
    Deployment,
    DeploymentError,
    HostSpec,
    HubSpec,
    ProcessSpec,
    add_project_paths,
    load_deployment,
    parse_deployment,
    project_root,
    substitute,
)

__all__ = [
    "MODE_MANAGER",
    "Deployment",
    "DeploymentError",
    "HostSpec",
    "HubSpec",
    "ProcessSpec",
    "add_project_paths",
    "check_wiring",
    "load_deployment",
    "parse_deployment",
    "project_root",
    "substitute",
    "validate",
]
