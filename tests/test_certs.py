"""[security.tls]: the schema, `damn certs`' files (damn.deploy.certs), the doctor's
certificate checks and the TLS settings every session of a host gets."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from cryptography import x509
from cryptography.hazmat.primitives import serialization

from damn.deploy.certs import check_certs, write_certs
from damn.deploy.security import tls_settings
from damn.deploy.spec import DeploymentError, load_deployment, parse_deployment

pytestmark = pytest.mark.unit

TWO_HOSTS = """
name = "t"
namespace = "t"
[security]
tls = { ca = "pki/ca.pem", cert = "pki/{host}.pem", key = "pki/{host}.key" }
[hub]
host = "base"
port = 7447
[hosts.base]
address = "10.1.0.1"
[hosts.rover]
address = "rover.local"
[[process]]
name = "ahead"
entry = "behaviors.scripted:Bump"
host = "base"
"""


def load(tmp: Path, text: str = TWO_HOSTS) -> Any:
    f = tmp / "deployments" / "t.toml"
    f.parent.mkdir(exist_ok=True)
    f.write_text(text)
    return load_deployment(f)


def test_schema_names_the_field() -> None:
    base = {"name": "t", "hub": {"host": "localhost"}, "process": []}
    with pytest.raises(DeploymentError, match=r"security: .*set secret_file .*, tls, or both"):
        parse_deployment({**base, "security": {}})
    with pytest.raises(DeploymentError, match=r"security\.tls\.cert: .*must contain \{host\}"):
        parse_deployment({**base, "security": {"tls": {"ca": "ca.pem", "cert": "all.pem"}}})
    with pytest.raises(DeploymentError, match=r"security\.tls\.key: .*only \{host\}"):
        parse_deployment({**base, "security": {"tls": {"ca": "c", "key": "{host}{user}.key"}}})
    with pytest.raises(DeploymentError, match=r"security\.tls\.ca: Field required"):
        parse_deployment({**base, "security": {"tls": {}}})


def test_paths_are_relative_to_the_deployment(tmp_path: Path) -> None:
    dep = load(tmp_path)
    tls = dep.security.tls
    pki = (tmp_path / "deployments" / "pki").resolve()
    assert tls.ca == pki / "ca.pem"
    assert tls.cert_of("rover") == pki / "rover.pem"
    assert tls.key_of("base") == pki / "base.key"


def test_certs_name_each_host_and_its_address_and_chain_to_the_ca(tmp_path: Path) -> None:
    dep = load(tmp_path)
    w = write_certs(dep)
    ca = x509.load_pem_x509_certificate(w.ca.read_bytes())
    for host, (cert_path, key_path) in w.hosts.items():
        cert = x509.load_pem_x509_certificate(cert_path.read_bytes())
        cert.verify_directly_issued_by(ca)
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        names = {str(v) for v in san.get_values_for_type(x509.IPAddress)}
        names |= set(san.get_values_for_type(x509.DNSName))
        assert {host, dep.hosts[host].address} <= names
        assert key_path.stat().st_mode & 0o077 == 0
    assert w.ca_key.stat().st_mode & 0o077 == 0
    assert [level for level, _ in check_certs(dep)] == ["ok", "ok"]
    # Another file over an existing one only with force; one host again keeps the CA.
    with pytest.raises(DeploymentError, match=r"exists \(host 'rover'\); --force"):
        write_certs(dep, ["rover"])
    again = write_certs(dep, ["rover"], force=True)  # the rover signed again, same CA
    assert set(again.hosts) == {"rover"}
    assert again.ca.read_bytes() == w.ca.read_bytes()
    assert [level for level, _ in check_certs(dep)] == ["ok", "ok"]  # base's still valid
    renewed = write_certs(dep, ["rover"], force=True, new_ca=True)
    assert renewed.ca.read_bytes() != ca.public_bytes(serialization.Encoding.PEM)
    assert [level for level, _ in check_certs(dep)] == ["fail", "ok"]  # base: old CA
    with pytest.raises(DeploymentError, match=r"--host: unknown host 'nope'"):
        write_certs(dep, ["nope"])


def test_the_doctor_finds_a_certificate_of_another_ca_or_address(tmp_path: Path) -> None:
    dep = load(tmp_path)
    write_certs(dep)
    moved = load(tmp_path, TWO_HOSTS.replace("10.1.0.1", "10.1.0.9"))
    findings = dict((text.split(":")[0], (level, text)) for level, text in check_certs(moved))
    assert findings["host base"][0] == "fail"
    assert "not its address 10.1.0.9" in findings["host base"][1]
    assert findings["host rover"][0] == "ok"
    other = tmp_path / "other"
    other.mkdir()
    elsewhere = load(other, TWO_HOSTS.replace('namespace = "t"', 'namespace = "o"'))
    write_certs(elsewhere)
    (tmp_path / "deployments" / "pki" / "rover.pem").write_bytes(
        elsewhere.security.tls.cert_of("rover").read_bytes()
    )
    levels = {text.split(":")[0]: level for level, text in check_certs(dep)}
    assert levels == {"host base": "ok", "host rover": "fail"}


def test_every_session_of_a_host_presents_its_certificate(tmp_path: Path) -> None:
    dep = load(tmp_path)
    with pytest.raises(DeploymentError, match=r"security\.tls\.ca: cannot read .*damn certs"):
        tls_settings(dep, "base")
    write_certs(dep, ["base"])
    st = tls_settings(dep, "base")
    assert st is not None
    assert st.enable_mtls
    assert st.connect_certificate == st.listen_certificate == dep.security.tls.cert_of("base")
    with pytest.raises(DeploymentError, match=r"security\.tls\.cert: cannot read .*rover"):
        tls_settings(dep, "rover")  # only the base's files are on this machine
    dep.security.tls.key_of("base").write_text("not a key")
    with pytest.raises(DeploymentError, match=r"security\.tls\.key: .* is not a PEM file"):
        tls_settings(dep, "base")
