"""The Zenoh settings a host's router and processes get from a deployment
(damn.deploy.links): hub or not, which host, [security] and [security.tls]."""

from __future__ import annotations

import json
import stat
from pathlib import Path

import pytest

from damn.deploy.links import ROUTER_WAIT_S, HostLinks
from damn.deploy.spec import Deployment, load_deployment, parse_deployment

pytestmark = pytest.mark.unit

HUB = """
name = "l"
namespace = "l"
[hosts.base]
address = "127.0.0.1"
[hosts.rover]
address = "127.0.0.2"
router_port = 7450
[hub]
host = "base"
port = 7449
[[process]]
name = "b1"
entry = "behaviors.scripted:Bump"
host = "rover"
"""


def deployment(tmp_path: Path, text: str) -> Deployment:
    path = tmp_path / "d.toml"
    path.write_text(text)
    return load_deployment(path)


def test_without_a_hub_a_child_gets_the_zenoh_section_and_no_router() -> None:
    dep = parse_deployment(
        {
            "name": "l",
            "namespace": "l",
            "hub": None,
            "zenoh": {"multicast_scouting": False},
            "process": [{"name": "b1", "entry": "behaviors.scripted:Bump"}],
        }
    )
    links = HostLinks(dep, "localhost")
    assert links.router_settings(Path("/nonexistent")) is None
    assert links.router_endpoint is None
    assert links.hub_endpoint is None
    child = links.child_settings()
    assert child.mode == "peer"
    assert child.multicast_scouting is False
    assert child.listen == ["tcp/127.0.0.1:0"]  # a listener on the host's address
    assert child.auth is None


def test_the_hub_host_routes_on_the_hub_endpoint(tmp_path: Path) -> None:
    links = HostLinks(deployment(tmp_path, HUB), "base")
    router = links.router_settings(tmp_path / "run")
    assert router is not None
    assert links.hub_endpoint == links.router_endpoint == "tcp/127.0.0.1:7449"
    assert router.mode == "router"
    assert router.listen == ["tcp/127.0.0.1:7449"]
    assert router.connect == []
    assert router.multicast_scouting is False
    assert links.router_address() == ("127.0.0.1", 7449)


def test_another_host_routes_on_its_own_port_and_joins_the_hub(tmp_path: Path) -> None:
    dep = deployment(tmp_path, HUB)
    links = HostLinks(dep, "rover")
    router = links.router_settings(tmp_path / "run")
    assert router is not None
    assert links.router_endpoint == "tcp/127.0.0.2:7450"
    assert router.listen == ["tcp/127.0.0.2:7450"]
    assert router.connect == ["tcp/127.0.0.1:7449"]
    assert router.lease_s == dep.lease_s
    child = links.child_settings("b1")
    assert child.mode == "client"
    assert child.connect == ["tcp/127.0.0.2:7450"]  # its own host's router only
    assert child.listen == []
    assert child.connect_timeout_s == ROUTER_WAIT_S
    assert child.auth is None  # no [security]


def test_a_hub_on_another_host_needs_its_port(tmp_path: Path) -> None:
    links = HostLinks(deployment(tmp_path, HUB.replace("port = 7449\n", "")), "rover")
    with pytest.raises(ValueError, match=r"hub\.port must be set"):
        links.router_settings(tmp_path / "run")


def test_security_gives_credentials_a_users_file_and_access_control(tmp_path: Path) -> None:
    (tmp_path / "secret").write_text("s" * 32)
    dep = deployment(tmp_path, HUB + '[security]\nsecret_file = "secret"\n')
    links = HostLinks(dep, "rover", root=Path(__file__).resolve().parent.parent)
    router = links.router_settings(tmp_path / "run")
    assert router is not None
    assert router.auth is not None
    assert router.auth.user == "router@rover"
    users = router.auth.dictionary_file
    assert users is not None
    assert users.parent == tmp_path / "run"
    assert stat.S_IMODE(users.stat().st_mode) == 0o600
    assert "b1:" in users.read_text()
    assert "access_control" in router.extra
    child = links.child_settings("b1")
    assert child.auth is not None
    assert child.auth.user == "b1"
    assert links.child_settings().auth.user == "supervisor@rover"  # type: ignore[union-attr]
    assert links.auth_for("b1") == child.auth


def test_tls_makes_every_endpoint_tls_and_every_session_present_the_host_cert(
    tmp_path: Path,
) -> None:
    for name in ("ca.pem", "rover.pem", "rover.key"):
        (tmp_path / name).write_text("-----BEGIN X-----\n")
    text = HUB + f'[security.tls]\nca = "{tmp_path / "ca.pem"}"\n'
    text += f'cert = "{tmp_path}/{{host}}.pem"\nkey = "{tmp_path}/{{host}}.key"\n'
    links = HostLinks(deployment(tmp_path, text), "rover")
    router = links.router_settings(tmp_path / "run")
    assert router is not None
    assert router.listen == ["tls/127.0.0.2:7450"]
    assert router.connect == ["tls/127.0.0.1:7449"]
    child = links.child_settings("b1")
    assert child.connect == ["tls/127.0.0.2:7450"]
    assert child.tls is not None
    assert child.tls.connect_certificate == tmp_path / "rover.pem"
    assert json.loads(child.to_env())["tls"]["enable_mtls"] is True
