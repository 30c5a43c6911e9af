"""Checking a deployment before anything starts (layer 6).

:func:`check_wiring` instantiates every enabled process with its parameters
(constructors are pure configuration), offline, and checks what each node
declares it publishes and subscribes (:meth:`damn.node.Node.wiring`, checked
by :func:`damn.wiring.check`) and the mode tables against the processes.
:func:`validate` loads a file and raises :class:`DeploymentError` listing
every problem. :func:`never_counted` finds what is legal but almost surely a mistake
(a behavior whose weight is 0 wherever it could count); :func:`validate` prints those
as warnings.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import TextIO

from damn.arbiters.node import ArbiterNode
from damn.node import Node, make_node
from damn.wiring import Wiring, votes_arbiter
from damn.wiring import check as check_ports

from .spec import Deployment, DeploymentError, add_project_paths, load_deployment, project_root


def _nodes(dep: Deployment, base: Path | None, problems: list[str]) -> dict[str, Node]:
    """Every enabled process's node, configured offline; a failure to configure is
    appended to ``problems``, not raised."""
    nodes: dict[str, Node] = {}
    for i, spec in enumerate(dep.process):
        if not spec.enabled:
            continue
        try:
            nodes[spec.name] = make_node(
                spec.entry, spec.name, {"ns": dep.namespace, **spec.params}, base
            )
        except Exception as e:  # any failure to configure is reported, not raised
            problems.append(f"process[{i}] ({spec.name!r}): {e}")
    return nodes


def check_wiring(dep: Deployment, base: Path | None = None) -> list[str]:
    """Problems a schema cannot see (empty list: fine). Instantiates every node
    class with its parameters (``__init__`` is pure configuration), offline, and
    checks the wiring every node declares (:meth:`damn.node.Node.wiring`)."""
    problems: list[str] = []
    nodes = _nodes(dep, base, problems)
    return problems + _wiring_problems(dep, nodes)


def _wiring_problems(dep: Deployment, nodes: dict[str, Node]) -> list[str]:
    problems: list[str] = []
    wirings: dict[str, Wiring] = {}
    for name, node in nodes.items():
        try:
            wirings[name] = node.wiring()
        except Exception as e:  # any failure to configure is reported, not raised
            problems.append(f"process {name!r}: {e}")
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


def never_counted(dep: Deployment, nodes: dict[str, Node]) -> list[str]:
    """Warnings (empty: none): each behavior whose weight is 0 wherever it could count.

    With ``[modes]``, its weight in a mode is that mode's table entry for its arbiter,
    else the modes' ``default_weight`` when the mode has a table for that arbiter, else
    the arbiter's own configured weight; without modes, the arbiter's configured weight
    (its ``weights``, else its ``default_weight``). A behavior with weight 0 in every
    mode votes, and its arbiter counts it with weight 0: it never changes a command.
    ``nodes``: the deployment's configured nodes (process name -> node).
    """
    configured: dict[tuple[str, str], float] = {}  # (arbiter, behavior) -> its weight
    votes_for: dict[str, str] = {}
    for name, node in nodes.items():
        try:
            wiring = node.wiring()
        except Exception:  # reported by check_wiring
            continue
        for port in wiring.publishes:
            if arbiter := votes_arbiter(port.key):
                votes_for[name] = arbiter
    for node in nodes.values():
        if isinstance(node, ArbiterNode):
            for store in node.stores:
                for behavior, arbiter in votes_for.items():
                    if arbiter == store.arbiter:
                        configured[arbiter, behavior] = store.weight_of(behavior)
    warnings = []
    for behavior, arbiter in sorted(votes_for.items()):
        own = configured.get((arbiter, behavior), 0.0)
        if dep.modes is None or not dep.modes.table:
            if own == 0:
                warnings.append(
                    f"behavior {behavior!r} has weight 0 in arbiter {arbiter!r} (no weight and "
                    "no default_weight): it votes but never counts"
                )
            continue
        weights = [
            tables[arbiter].get(behavior, dep.modes.default_weight) if arbiter in tables else own
            for tables in dep.modes.table.values()
        ]
        if all(w == 0 for w in weights):
            warnings.append(
                f"behavior {behavior!r} has weight 0 in every mode (arbiter {arbiter!r}; "
                f"modes.default_weight {dep.modes.default_weight:g}): it votes but never "
                f"counts; give it a weight in [modes.table.*] {arbiter} = {{ {behavior} = ... }}"
            )
    return warnings


def validate(
    path: str | Path, namespace: str | None = None, warn: TextIO | None = None
) -> Deployment:
    """Load and fully check a deployment; raise :class:`DeploymentError` listing problems.
    ``namespace`` (when given) replaces the file's. Warnings (:func:`never_counted`) go to
    ``warn`` (default: stderr), one line each."""
    dep = load_deployment(path, namespace=namespace)
    add_project_paths(Path(path))
    base = project_root(Path(path))
    problems: list[str] = []
    nodes = _nodes(dep, base, problems)
    problems += _wiring_problems(dep, nodes)
    if problems:
        raise DeploymentError(f"{path}: wiring problems:\n" + "\n".join(f"  {p}" for p in problems))
    for line in never_counted(dep, nodes):
        print(f"warning: {path}: {line}", file=warn or sys.stderr)
    return dep
