"""[security] in a deployment: the passwords, the router dictionaries and the exact
access-control block generated for each router (damn.deploy.security)."""

from __future__ import annotations

import hashlib
import hmac
from pathlib import Path
from typing import Any

import pytest

from damn.deploy.security import (
    Publishes,
    access_control,
    dictionary,
    password,
    publishers,
    read_secret,
    users_of,
)
from damn.deploy.spec import DeploymentError, load_deployment, parse_deployment

pytestmark = pytest.mark.unit

ROOT = Path(__file__).resolve().parent.parent

SMALL = {
    "name": "sec",
    "namespace": "sec",
    "security": {"secret_file": "secret"},
    "hosts": {"base": {}, "rover": {}},
    "hub": {"host": "base", "port": 7447},
    "process": [
        {"name": "sim", "entry": "damn.sim.node:SimNode", "host": "rover"},
        {"name": "bridge", "entry": "bridges.vehicle:VehicleBridge", "host": "rover",
         "params": {"driver": "sim"}},
        {"name": "arbiter", "entry": "damn.arbiters:ArbiterNode", "host": "base",
         "params": {"kind": "drive"}},
        {"name": "ahead", "entry": "behaviors.scripted:Bump", "host": "base"},
        {"name": "cruise", "entry": "behaviors.speed:Cruise", "host": "rover",
         "params": {"speed": 1.0}},
    ],
}  # fmt: skip


def test_password_is_hmac_sha256_of_the_user_name() -> None:
    want = hmac.new(b"s" * 16, b"ahead", hashlib.sha256).hexdigest()
    assert password(b"s" * 16, "ahead") == want
    assert password(b"s" * 16, "cruise") != want


def test_schema_names_the_field(tmp_path: Path) -> None:
    with pytest.raises(DeploymentError, match=r"security\.secret_fil: Extra inputs"):
        parse_deployment({**SMALL, "security": {"secret_fil": "x"}})
    with pytest.raises(DeploymentError, match=r"security: needs a \[hub\]"):
        parse_deployment({**SMALL, "hub": None})
    procs = [*SMALL["process"], {"name": "a:b", "entry": "x:Y", "host": "base"}]  # type: ignore[misc]
    with pytest.raises(DeploymentError, match=r"process\[5\].name: no ':'"):
        parse_deployment({**SMALL, "process": procs})
    (tmp_path / "secret").write_text("short")
    with pytest.raises(DeploymentError, match=r"security.secret_file: .* holds 5 bytes"):
        read_secret(tmp_path / "secret")
    with pytest.raises(DeploymentError, match=r"security\.secret_file: cannot read"):
        read_secret(tmp_path / "none")


def test_secret_file_is_relative_to_the_deployment(tmp_path: Path) -> None:
    f = tmp_path / "d" / "dep.toml"
    f.parent.mkdir()
    f.write_text(
        'name = "x"\n[security]\nsecret_file = "s.key"\n'
        '[[process]]\nname = "a"\nentry = "behaviors.scripted:Bump"\n'
    )
    dep = load_deployment(f)
    assert dep.security is not None
    assert dep.security.secret_file == (tmp_path / "d" / "s.key").resolve()


def test_dictionaries_name_every_user_of_each_router() -> None:
    dep = parse_deployment(SMALL)
    assert users_of(dep, "base") == [
        "arbiter", "ahead", "supervisor@base", "cli@base", "router@rover",
    ]  # fmt: skip
    assert users_of(dep, "rover") == [
        "sim", "bridge", "cruise", "supervisor@rover", "cli@rover", "router@base",
    ]  # fmt: skip
    secret = b"0123456789abcdef"
    lines = dictionary(dep, "base", secret).splitlines()
    assert lines[0] == f"arbiter:{password(secret, 'arbiter')}"
    assert len(lines) == 5


def test_the_access_control_block_of_each_router() -> None:
    import sys

    sys.path.insert(0, str(ROOT))
    dep = parse_deployment(SMALL)
    pubs = publishers(dep)
    assert pubs["arbiter"].role == "arbiter"
    assert pubs["bridge"] == Publishes("bridge", frozenset({"damn/sec/state/vehicle"}))
    p = "damn/sec"
    fam = {k: f"{p}/{k}" for k in ("votes/**", "weights/**", "cmd/**", "hw/**")}
    block = access_control(dep, "base", pubs)
    assert block["enabled"] is True
    assert block["default_permission"] == "allow"
    rules = {r["id"]: r for r in block["rules"]}

    def of(b: dict[str, Any], kind: str) -> dict[str, list[str]]:
        """Per user, the keys of its rule of ``kind`` (deny: put; answer; token)."""
        by_id = {r["id"]: r for r in b["rules"]}
        out = {}
        for subject, policy in zip(b["subjects"], b["policies"], strict=True):
            assert policy["subjects"] == [subject["id"]]
            for rid in policy["rules"]:
                if rid.startswith(kind):
                    out[subject["usernames"][0]] = by_id[rid]["key_exprs"]
        return out

    by_user = of(block, "deny")
    assert by_user == {
        "arbiter": [fam["votes/**"], fam["weights/**"], fam["hw/**"], f"{p}/estop"],
        "ahead": [
            f"{p}/votes/*/cruise", fam["weights/**"], fam["cmd/**"], fam["hw/**"], f"{p}/estop",
        ],
        "supervisor@base": [fam["votes/**"], fam["weights/**"], fam["cmd/**"], fam["hw/**"]],
        "cli@base": [fam["votes/**"], fam["cmd/**"], fam["hw/**"]],
        # the rover's router stands for sim, bridge, cruise and the rover's CLI and supervisor
        "router@rover": [f"{p}/votes/*/ahead", fam["cmd/**"]],
    }  # fmt: skip
    messages = {"deny": ["put", "delete"], "answer": ["declare_queryable", "reply"],
                "token": ["liveliness_token"]}  # fmt: skip
    for rid, r in rules.items():
        assert r["messages"] == messages[rid.rstrip("0123456789")]
        assert r["flows"] == ["ingress"]
        assert r["permission"] == "deny"
    # Queryables: a node answers only on its own status (and, a bridge, its engage key);
    # the supervisors on their host's control and estop/state; nobody here on weights
    # (no mode manager). Tokens: each node its own.
    answers = of(block, "answer")
    others = lambda me: [f"{p}/node/*/{n}" for n in sorted(  # noqa: E731
        {"ahead", "arbiter", "bridge", "cruise", "sim"} - {me})]  # fmt: skip
    rest = [f"{p}/weights/**", f"{p}/modes/**", f"{p}/agent/**", f"{p}/estop/**"]
    assert answers["ahead"] == [
        *others("ahead"), f"{p}/node/router/router", *(
            f"{p}/engage/*/{n}" for n in ("arbiter", "bridge", "cruise", "sim")), *rest,
    ]  # fmt: skip
    assert answers["cli@base"] == [f"{p}/node/**", f"{p}/engage/**", *rest]
    assert answers["supervisor@base"] == [
        f"{p}/node/**", f"{p}/engage/**", f"{p}/weights/**", f"{p}/modes/**",
        f"{p}/agent/rover/ctl",  # its own agent/base/ctl and estop/state it answers
    ]  # fmt: skip
    assert f"{p}/agent/base/ctl" in answers["router@rover"]
    assert f"{p}/node/router/router" not in answers["router@rover"]
    tokens = of(block, "token")
    assert tokens["ahead"] == [
        f"{p}/alive/*/{n}" for n in ("arbiter", "bridge", "cruise", "sim")
    ] + [f"{p}/alive/router/router"]
    assert tokens["cli@base"] == [f"{p}/alive/**"]
    assert f"{p}/alive/router/router" not in tokens["router@rover"]
    assert f"{p}/alive/*/cruise" not in tokens["router@rover"]  # the rover's node
    assert f"{p}/alive/*/ahead" in tokens["router@rover"]
    rover = access_control(dep, "rover", pubs)
    by_user = of(rover, "deny")
    assert by_user["bridge"] == [fam["votes/**"], fam["weights/**"], fam["cmd/**"], f"{p}/estop"]
    assert by_user["router@base"] == [f"{p}/votes/*/cruise", fam["hw/**"]]  # cli@base: weights
