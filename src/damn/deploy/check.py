"""Checking a deployment before anything starts (layer 6).

:func:`check_wiring` instantiates every enabled process with its parameters
(constructors are pure configuration), offline, and checks what each node
declares it publishes and subscribes (:meth:`damn.node.Node.wiring`, checked
by :func:`damn.wiring.check`) and the mode tables against the processes.
:func:`validate` loads a file and raises :class:`DeploymentError` listing
every problem.
"""

from __future__ import annotations

from pathlib import Path

from damn.node import make_node
from damn.wiring import Wiring, votes_arbiter
from damn.wiring import check as check_ports

from .spec import Deployment, DeploymentError, add_project_paths, load_deployment, project_root


def check_wiring(dep: Deployment, base: Path | None = None) -> list[str]:
    """Problems a schema cannot see (empty list: fine). Instantiates every node
    class with its parameters (``__init__`` is pure configuration), offline, and
    checks the wiring every node declares (:meth:`damn.node.Node.wiring`)."""
    problems: list[str] = []
    wirings: dict[str, Wiring] = {}
    for i, spec in enumerate(dep.process):
        if not spec.enabled:
            continue
        try:
            node = make_node(spec.entry, spec.name, {"ns": dep.namespace, **spec.params}, base)
            wirings[spec.name] = node.wiring()
        except Exception as e:  # any failure to configure is reported, not raised
            problems.append(f"process[{i}] ({spec.name!r}): {e}")
            continue
    problems += check_ports(wirings, prefix=f"damn/{dep.namespace}/")
    # A weight for a behavior the deployment does not have (a typo) never counts.
    processes = {p.name for p in dep.process}
    for name, w in wirings.items():
        for port in w.subscribes:
            unknown = sorted(set(port.names) - processes)
            if unknown:
                problems.append(
                    f"process {name!r}: weights name {unknown}, which are not processes "
                    "of this deployment"
                )
    # Arbiter names (the vote subscriptions) and which arbiter each behavior votes for.
    cores = {a for w in wirings.values() for p in w.subscribes if (a := votes_arbiter(p.key))}
    votes_for = {
        name: a for name, w in wirings.items() for p in w.publishes if (a := votes_arbiter(p.key))
    }
    if dep.modes is not None:
        for mode, arbiters in dep.modes.table.items():
            for arbiter, weights in arbiters.items():
                if arbiter not in cores:
                    problems.append(f"modes.table.{mode}: unknown arbiter {arbiter!r}")
                for behavior in weights:
                    if behavior not in votes_for:
                        problems.append(
                            f"modes.table.{mode}.{arbiter}: unknown behavior {behavior!r}"
                        )
                    elif arbiter in cores and votes_for[behavior] != arbiter:
                        problems.append(
                            f"modes.table.{mode}.{arbiter}.{behavior}: that behavior votes for "
                            f"{votes_for[behavior]!r}"
                        )
        for gi, group in enumerate(dep.modes.exclusive):
            for behavior in group:
                if behavior not in votes_for:
                    problems.append(f"modes.exclusive[{gi}]: unknown behavior {behavior!r}")
            for mode, arbiters in dep.modes.table.items():
                for arbiter, weights in arbiters.items():
                    active = [b for b in group if weights.get(b, dep.modes.default_weight) > 0]
                    if len(active) > 1:
                        problems.append(
                            f"modes.table.{mode}.{arbiter}: exclusive group {group} has "
                            f"{active} all weighted > 0"
                        )
    return problems


def validate(path: str | Path, namespace: str | None = None) -> Deployment:
    """Load and fully check a deployment; raise :class:`DeploymentError` listing problems.
    ``namespace`` (when given) replaces the file's."""
    dep = load_deployment(path, namespace=namespace)
    add_project_paths(Path(path))
    problems = check_wiring(dep, project_root(Path(path)))
    if problems:
        raise DeploymentError(f"{path}: wiring problems:\n" + "\n".join(f"  {p}" for p in problems))
    return dep
