#!/usr/bin/env python3
"""What Zenoh 1.x does with user/password authentication and access control (no damn imports).

Run: ``python tests/repro/zenoh_acl.py`` (loopback only, a few seconds). Every case prints
one line: what was tried and what happened. Cases:

auth-none / auth-wrong / auth-right: a client of a router whose ``transport/auth/usrpwd``
  has a ``dictionary_file``, without credentials, with a wrong password, with the right one.
auth-router-link: a second router (with its own dictionary and a user/password) joins the
  first one as a user of the first one's dictionary; a put from a client of the second router
  reaches a subscriber on the first.
acl-deny-only: default allow, a deny rule (put, ingress) on key K for user B: does B's put on K
  arrive? A's (no rule)?
acl-deny-vs-allow: user A has both an allow and a deny rule on K: which wins?
acl-wildcard: B (denied K) puts on a wildcard expression that includes K.
acl-delete: B (denied put and delete on K) deletes K.
"""

from __future__ import annotations

import json
import socket
import sys
import tempfile
import time
from pathlib import Path

import zenoh  # noqa: TID251  a raw-Zenoh reproduction, no damn imports


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def conf(items: dict[str, object]) -> zenoh.Config:
    c = zenoh.Config()
    c.insert_json5("scouting/multicast/enabled", "false")
    for k, v in items.items():
        c.insert_json5(k, json.dumps(v))
    return c


def router(port: int, dictionary: Path | None, acl: dict[str, object] | None = None,
           extra: dict[str, object] | None = None) -> zenoh.Session:  # fmt: skip
    items: dict[str, object] = {"mode": "router", "listen/endpoints": [f"tcp/127.0.0.1:{port}"]}
    if dictionary is not None:
        items["transport/auth/usrpwd"] = {"dictionary_file": str(dictionary)}
    if acl is not None:
        items["access_control"] = acl
    items.update(extra or {})
    return zenoh.open(conf(items))


def client(port: int, user: str | None = None, password: str | None = None) -> zenoh.Session:
    items: dict[str, object] = {
        "mode": "client",
        "connect/endpoints": [f"tcp/127.0.0.1:{port}"],
        "connect/timeout_ms": 2000,
    }
    if user is not None:
        items["transport/auth/usrpwd"] = {"user": user, "password": password}
    return zenoh.open(conf(items))


def try_client(port: int, user: str | None, password: str | None) -> str:
    try:
        s = client(port, user, password)
    except Exception as e:  # zenoh.ZError
        return f"open refused: {str(e).splitlines()[0][:100]}"
    s.close()
    return "open succeeded"


def arrives(sub_session: zenoh.Session, pub_session: zenoh.Session, key: str, *,
            put_key: str | None = None, delete: bool = False) -> bool:  # fmt: skip
    got: list[str] = []
    sub = sub_session.declare_subscriber(key, lambda s: got.append(f"{s.kind}:{s.key_expr}"))
    time.sleep(0.3)
    for _ in range(5):
        if delete:
            pub_session.delete(put_key or key)
        else:
            pub_session.put(put_key or key, b"x")
        time.sleep(0.05)
    time.sleep(0.3)
    sub.undeclare()
    return bool(got)


def main() -> int:
    tmp = Path(tempfile.mkdtemp())
    users = {"A": "pa", "B": "pb", "W": "pw", "R2": "pr2"}
    dic = tmp / "dict.txt"
    dic.write_text("".join(f"{u}:{p}\n" for u, p in users.items()))
    dic.chmod(0o600)

    port = free_port()
    r = router(port, dic)
    print("auth-none:", try_client(port, None, None))
    print("auth-wrong:", try_client(port, "A", "nope"))
    print("auth-unknown-user:", try_client(port, "Z", "pz"))
    print("auth-right:", try_client(port, "A", "pa"))
    # A client with credentials to a router without a dictionary.
    port0 = free_port()
    r0 = router(port0, None)
    print("auth-creds-to-plain-router:", try_client(port0, "A", "pa"))
    r0.close()

    # A second router joining the first one as user R2 (it has its own dictionary too).
    port2 = free_port()
    dic2 = tmp / "dict2.txt"
    dic2.write_text("A:pa\n")
    r2 = router(port2, None, extra={
        "transport/auth/usrpwd": {"user": "R2", "password": "pr2", "dictionary_file": str(dic2)},
        "connect/endpoints": [f"tcp/127.0.0.1:{port}"],
    })  # fmt: skip
    time.sleep(1.0)
    w = client(port, "W", "pw")
    a2 = client(port2, "A", "pa")
    print("auth-router-link (put via R2 arrives at a client of R1):", arrives(w, a2, "t/link"))
    print("auth-router-link (put at R1 arrives at a client of R2):", arrives(a2, w, "t/link2"))
    a2.close()
    w.close()
    r2.close()
    r2b = router(port2, None, extra={
        "transport/auth/usrpwd": {"dictionary_file": str(dic2)},
        "connect/endpoints": [f"tcp/127.0.0.1:{port}"],
    })  # fmt: skip
    time.sleep(1.0)
    w = client(port, "W", "pw")
    a2 = client(port2, "A", "pa")
    print("auth-router-link without R2 credentials (put via R2 arrives):", arrives(w, a2, "t/l3"))
    a2.close()
    w.close()
    r2b.close()
    r.close()

    def acl(rules: list[dict[str, object]], subjects: list[dict[str, object]],
            policies: list[dict[str, object]]) -> dict[str, object]:  # fmt: skip
        return {"enabled": True, "default_permission": "allow", "rules": rules,
                "subjects": subjects, "policies": policies}  # fmt: skip

    def rule(
        rid: str, perm: str, keys: list[str], msgs: list[str] | None = None
    ) -> dict[str, object]:
        return {"id": rid, "messages": msgs or ["put"], "flows": ["ingress"],
                "permission": perm, "key_exprs": keys}  # fmt: skip

    cases = {
        "acl-deny-only": acl(
            [rule("deny_k", "deny", ["t/k"], ["put", "delete"])],
            [{"id": "b", "usernames": ["B"]}],
            [{"id": "p1", "rules": ["deny_k"], "subjects": ["b"]}],
        ),
        "acl-deny-vs-allow": acl(
            [rule("deny_k", "deny", ["t/k"]), rule("allow_k", "allow", ["t/k"])],
            [{"id": "a", "usernames": ["A"]}],
            [{"id": "p1", "rules": ["deny_k", "allow_k"], "subjects": ["a"]}],
        ),
        "acl-deny-wide-allow-narrow": acl(
            [rule("deny_all", "deny", ["t/**"]), rule("allow_k", "allow", ["t/k"])],
            [{"id": "a", "usernames": ["A"]}],
            [{"id": "p1", "rules": ["deny_all", "allow_k"], "subjects": ["a"]}],
        ),
    }
    for name, block in cases.items():
        port = free_port()
        try:
            r = router(port, dic, block)
        except Exception as e:
            print(f"{name}: router refused the config: {str(e).splitlines()[0][:200]}")
            continue
        a, b, wt = client(port, "A", "pa"), client(port, "B", "pb"), client(port, "W", "pw")
        if name == "acl-deny-only":
            print(f"{name}: B put t/k arrives:", arrives(wt, b, "t/k"))
            print(f"{name}: A put t/k arrives:", arrives(wt, a, "t/k"))
            print(f"{name}: B put t/other arrives:", arrives(wt, b, "t/other"))
            print(f"{name}: B put t/* (wildcard) arrives at t/k sub:",
                  arrives(wt, b, "t/k", put_key="t/*"))  # fmt: skip
            print(f"{name}: B put t/** arrives at t/k sub:", arrives(wt, b, "t/k", put_key="t/**"))
            print(f"{name}: B delete t/k arrives:", arrives(wt, b, "t/k", delete=True))
            print(f"{name}: A delete t/k arrives:", arrives(wt, a, "t/k", delete=True))
        elif name == "acl-deny-vs-allow":
            print(f"{name}: A (allow and deny on t/k) put arrives:", arrives(wt, a, "t/k"))
        else:
            print(f"{name}: A (deny t/**, allow t/k) put t/k arrives:", arrives(wt, a, "t/k"))
            print(f"{name}: A (deny t/**, allow t/k) put t/o arrives:", arrives(wt, a, "t/o"))
        for s in (a, b, wt):
            s.close()
        r.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
