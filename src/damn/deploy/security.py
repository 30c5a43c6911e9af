"""Who may join a deployment's Zenoh network, and who may publish what (layer 6).

With ``[security] secret_file`` in the deployment, ``damn up`` turns on Zenoh's
user/password authentication: every session's user is its process name (the
host's router ``router@<host>``, its supervisor ``supervisor@<host>``, local
commands ``cli@<host>``), its password :func:`password` (HMAC-SHA256 of the user
name under the shared secret, in hex). Each router gets a dictionary
(:func:`dictionary`) of the users that connect to it: its host's processes, the
supervisor and the CLI, and the other hosts' routers. A session without those
credentials is refused by the router (Zenoh 1.10: the link is never
established, ``tests/repro/zenoh_acl.py``).

Each router also gets an ``access_control`` block (:func:`access_control`), a pure
function of the deployment and of who publishes what (:func:`publishers`, from each
node's declared wiring and role). Protected keys accept a put (or delete) only from
their owners:

- ``votes/<arbiter>/<behavior>``: only the process ``<behavior>``;
- ``weights/**``: the processes that declare weight tables (the mode manager) and
  the CLI;
- ``cmd/**``: an arbiter puts only on the commands it declares;
- ``hw/**``: bridges and the simulator (roles ``bridge``, ``sim``);
- ``estop``: the CLI and the supervisor (and a process that declares it).

Queryables and liveliness tokens are owned the same way (:func:`denied_answers`,
:func:`denied_tokens`): a node answers on its own ``node/<role>/<name>`` and
``engage/<role>/<name>`` and declares only its own ``alive/<role>/<name>``; the mode
manager answers ``weights/**`` and ``modes/**``; a host's supervisor its
``agent/<host>/ctl``, the supervisors ``estop/state``.

The process of a ``group`` connects as the group's name and owns what its nodes own.

Everything else stays allowed. Zenoh's deny rules win over allow rules (even a
narrower allow), so the block is a list of *deny* rules per user: what that user
does not own. A user owning nothing in a family is denied the whole family
(``damn/<ns>/cmd/**``: that also covers a put on a wildcard expression inside the
family); an owner is denied the other owners' keys. Zenoh matches a rule by
inclusion (a rule on ``a/b`` does not stop a put on ``a/*``), so damn's receivers
also drop samples whose key is a wildcard expression (``damn.transport``).

A router's users include the other hosts' routers, which forward their hosts'
puts: ``router@<h>`` owns what the principals of host ``<h>`` own (that host's
router checked them first).
"""

from __future__ import annotations

import hashlib
import hmac
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from damn.deploy.spec import Deployment, DeploymentError
from damn.settings import TlsSettings

MESSAGES = ["put", "delete"]
ANSWER_MESSAGES = ["declare_queryable", "reply"]
TOKEN_MESSAGES = ["liveliness_token"]
SECRET_MIN_BYTES = 16
OWNED_ROLES_HW = ("bridge", "sim")  # who may put on hw/** (actuator and odometry interfaces)


def router_user(host: str) -> str:
    return f"router@{host}"


def supervisor_user(host: str) -> str:
    return f"supervisor@{host}"


def cli_user(host: str) -> str:
    return f"cli@{host}"


def password(secret: bytes, user: str) -> str:
    """The Zenoh password of ``user``: HMAC-SHA256 of the name under the secret, hex."""
    return hmac.new(secret, user.encode(), hashlib.sha256).hexdigest()


def read_secret(path: Path) -> bytes:
    """The shared secret (the file's bytes, stripped); raise DeploymentError naming the field."""
    try:
        data = Path(path).read_bytes().strip()
    except OSError as e:
        raise DeploymentError(f"security.secret_file: cannot read {path}: {e.strerror}") from None
    if len(data) < SECRET_MIN_BYTES:
        raise DeploymentError(
            f"security.secret_file: {path} holds {len(data)} bytes; at least "
            f"{SECRET_MIN_BYTES} are needed (e.g. `head -c 32 /dev/urandom | base64 > {path}`)"
        )
    return data


def tls_settings(dep: Deployment, host: str) -> TlsSettings | None:
    """With ``[security.tls]``: the TLS settings of every session on ``host`` (its
    router's listening side and every connecting side present the host's certificate,
    and each side asks the other for one of the deployment's CA). The files must be
    readable here; raise DeploymentError naming the field otherwise."""
    if dep.security is None or dep.security.tls is None:
        return None
    tls = dep.security.tls
    files = {"ca": tls.ca, "cert": tls.cert_of(host), "key": tls.key_of(host)}
    for what, path in files.items():
        try:
            with open(path, "rb") as f:
                head = f.read(64)
        except OSError as e:
            raise DeploymentError(
                f"security.tls.{what}: cannot read {path} (host {host!r}): {e.strerror}; "
                "`damn certs FILE` writes them"
            ) from None
        if b"-----BEGIN" not in head:
            raise DeploymentError(f"security.tls.{what}: {path} is not a PEM file")
    return TlsSettings(
        root_ca_certificate=files["ca"],
        listen_certificate=files["cert"],
        listen_private_key=files["key"],
        connect_certificate=files["cert"],
        connect_private_key=files["key"],
        enable_mtls=True,
        verify_name_on_connect=True,
    )


@dataclass(frozen=True)
class Publishes:
    """What one process declares: its role and the keys it publishes."""

    role: str
    keys: frozenset[str] = field(default_factory=frozenset)


def principals(dep: Deployment, host: str) -> list[str]:
    """The users of host ``host`` other than its router: its processes (enabled or not:
    ``damn start`` may start one), its supervisor and its CLI."""
    names = [p.name for p in dep.process if p.host == host]
    groups = list(dict.fromkeys(p.group for p in dep.process if p.host == host and p.group))
    return [*names, *groups, supervisor_user(host), cli_user(host)]


def members_of(dep: Deployment, user: str) -> set[str]:
    """The processes a user stands for: a group's user its nodes, a router's its
    host's principals, any other user itself."""
    if user.startswith("router@"):  # and itself: each host's router is a node too
        host = user.removeprefix("router@")
        return {user} | {m for u in principals(dep, host) for m in members_of(dep, u)}
    grouped = {p.name for p in dep.process if p.group == user}
    return grouped or {user}


def users_of(dep: Deployment, host: str) -> list[str]:
    """Who connects to the router of ``host``: its principals and the other routers."""
    return [*principals(dep, host), *(router_user(h) for h in dep.hosts if h != host)]


def dictionary(dep: Deployment, host: str, secret: bytes) -> str:
    """The router's ``dictionary_file`` text: one ``user:password`` line per user."""
    return "".join(f"{u}:{password(secret, u)}\n" for u in users_of(dep, host))


def _families(
    dep: Deployment, pubs: Mapping[str, Publishes]
) -> list[tuple[str, list[tuple[str, str]]]]:
    """Each protected family: its expression and its (owner, owned expression) pairs."""
    pre = f"damn/{dep.namespace}"
    votes: list[tuple[str, str]] = []
    weights: list[tuple[str, str]] = []
    cmd: list[tuple[str, str]] = []
    hw: list[tuple[str, str]] = []
    estop: list[tuple[str, str]] = []
    for p in dep.process:
        pub = pubs.get(p.name, Publishes(role="?"))
        if any(k.startswith(f"{pre}/votes/") for k in pub.keys):
            votes.append((p.name, f"{pre}/votes/*/{p.name}"))
        if any(k.startswith(f"{pre}/weights/") for k in pub.keys):
            weights.append((p.name, f"{pre}/weights/**"))
        cmd += [(p.name, k) for k in sorted(pub.keys) if k.startswith(f"{pre}/cmd/")]
        if pub.role in OWNED_ROLES_HW:
            hw.append((p.name, f"{pre}/hw/**"))
        if f"{pre}/estop" in pub.keys:
            estop.append((p.name, f"{pre}/estop"))
    for h in dep.hosts:
        weights.append((cli_user(h), f"{pre}/weights/**"))
        estop.append((cli_user(h), f"{pre}/estop"))
        estop.append((supervisor_user(h), f"{pre}/estop"))
    return [
        (f"{pre}/votes/**", votes),
        (f"{pre}/weights/**", weights),
        (f"{pre}/cmd/**", cmd),
        (f"{pre}/hw/**", hw),
        (f"{pre}/estop", estop),
    ]


def _answer_families(
    dep: Deployment, pubs: Mapping[str, Publishes]
) -> list[tuple[str, list[tuple[str, str]]]]:
    """Each family of keys that processes answer queries on (queryables), with owners:
    a node's status (``node/<role>/<name>``) and a MAVLink bridge's re-engagement
    (``engage/<role>/<name>``) its own; the weight tables and mode control the mode
    manager's; a host's control (``agent/<host>/ctl``) and ``estop/state`` the
    supervisors'. Each host's router is the node ``router`` too."""
    pre = f"damn/{dep.namespace}"
    node: list[tuple[str, str]] = []
    engage: list[tuple[str, str]] = []
    weights: list[tuple[str, str]] = []
    modes: list[tuple[str, str]] = []
    for p in dep.process:
        node.append((p.name, f"{pre}/node/*/{p.name}"))
        engage.append((p.name, f"{pre}/engage/*/{p.name}"))
        if any(k.startswith(f"{pre}/weights/") for k in pubs.get(p.name, Publishes("?")).keys):
            weights.append((p.name, f"{pre}/weights/**"))
            modes.append((p.name, f"{pre}/modes/**"))
    for h in dep.hosts:
        node.append((router_user(h), f"{pre}/node/router/router"))
    return [
        (f"{pre}/node/**", node),
        (f"{pre}/engage/**", engage),
        (f"{pre}/weights/**", weights),
        (f"{pre}/modes/**", modes),
        (f"{pre}/agent/**", [(supervisor_user(h), f"{pre}/agent/{h}/ctl") for h in dep.hosts]),
        (f"{pre}/estop/**", [(supervisor_user(h), f"{pre}/estop/state") for h in dep.hosts]),
    ]


def _token_families(dep: Deployment) -> list[tuple[str, list[tuple[str, str]]]]:
    """The liveliness tokens (``alive/<role>/<name>``): each node its own."""
    pre = f"damn/{dep.namespace}"
    owners = [(p.name, f"{pre}/alive/*/{p.name}") for p in dep.process]
    owners += [(router_user(h), f"{pre}/alive/router/router") for h in dep.hosts]
    return [(f"{pre}/alive/**", owners)]


def _not_owned(families: list[tuple[str, list[tuple[str, str]]]], members: set[str]) -> list[str]:
    """Of ``families``, the key expressions a user standing for ``members`` does not own:
    a whole family where it owns nothing, else the other owners' keys."""
    out: list[str] = []
    for family, owners in families:
        mine = {e for o, e in owners if o in members}
        if not mine:
            out.append(family)
            continue
        out += sorted({e for o, e in owners if o not in members and e not in mine})
    return out


def denied(dep: Deployment, members: set[str], pubs: Mapping[str, Publishes]) -> list[str]:
    """The key expressions a user standing for ``members`` may not put on."""
    return _not_owned(_families(dep, pubs), members)


def denied_answers(dep: Deployment, members: set[str], pubs: Mapping[str, Publishes]) -> list[str]:
    """The key expressions a user standing for ``members`` may not answer queries on."""
    return _not_owned(_answer_families(dep, pubs), members)


def denied_tokens(dep: Deployment, members: set[str]) -> list[str]:
    """The liveliness tokens a user standing for ``members`` may not declare."""
    return _not_owned(_token_families(dep), members)


def access_control(dep: Deployment, host: str, pubs: Mapping[str, Publishes]) -> dict[str, Any]:
    """The ``access_control`` block of the router of ``host``: default allow, and per user
    up to three deny rules (ingress): ``deny<i>``, put and delete on the protected keys it
    does not own; ``answer<i>``, declaring a queryable or replying on the keys others
    answer on; ``token<i>``, declaring another node's liveliness token."""
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for user in users_of(dep, host):
        members = members_of(dep, user)
        kinds = (
            ("deny", MESSAGES, denied(dep, members, pubs)),
            ("answer", ANSWER_MESSAGES, denied_answers(dep, members, pubs)),
            ("token", TOKEN_MESSAGES, denied_tokens(dep, members)),
        )
        if not any(keys for _, _, keys in kinds):
            continue
        i = len(subjects)
        ids = []
        for kind, messages, keys in kinds:
            if keys:
                ids.append(f"{kind}{i}")
                rules.append(
                    {
                        "id": ids[-1],
                        "messages": list(messages),
                        "flows": ["ingress"],
                        "permission": "deny",
                        "key_exprs": keys,
                    }
                )
        subjects.append({"id": f"user{i}", "usernames": [user]})
        policies.append({"id": f"policy{i}", "rules": ids, "subjects": [f"user{i}"]})
    return {
        "enabled": True,
        "default_permission": "allow",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def publishers(dep: Deployment, base: Path | None = None) -> dict[str, Publishes]:
    """Every process's role and declared publications (instantiates each node offline,
    as ``damn check`` does; constructors are pure configuration)."""
    from damn.node import make_node

    out: dict[str, Publishes] = {}
    for spec in dep.process:
        node = make_node(spec.entry, spec.name, {"ns": dep.namespace, **spec.params}, base)
        out[spec.name] = Publishes(
            role=str(getattr(node, "role", "node")),
            keys=frozenset(p.key for p in node.wiring().publishes),
        )
    return out
