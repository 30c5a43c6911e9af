"""Certificates for ``[security.tls]`` (``damn certs FILE``): a deployment's own CA and
one key and certificate per host (layer 6).

Every Zenoh link of a secured deployment is mutual TLS: a host's router listens with
its host's certificate and asks every session that connects for one signed by the
deployment's CA; the host's processes, local commands and the other hosts' routers
present their host's certificate. A peer without one (or with one of another CA) is
refused before a single message is read, and user/password (``secret_file``) then
tells the processes of an admitted host apart.

A host's certificate names the host (DNS) and its ``address`` (an IP address, or DNS
for a name), so the name check on connect passes for exactly that address. Keys are
EC P-256, written 0600; the CA's key is only needed to sign again (``--force``), and
need not go to any host.
"""

from __future__ import annotations

import datetime
import ipaddress
import os
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from damn.deploy.spec import Deployment, DeploymentError

VALID_DAYS = 825  # the longest a TLS client accepts for a leaf certificate


@dataclass(frozen=True)
class Written:
    """What :func:`write_certs` wrote: the CA and, per host, its certificate and key."""

    ca: Path
    ca_key: Path
    hosts: dict[str, tuple[Path, Path]]


def _name(common: str, namespace: str) -> x509.Name:
    return x509.Name(
        [
            x509.NameAttribute(NameOID.ORGANIZATION_NAME, f"damn deployment {namespace}"),
            x509.NameAttribute(NameOID.COMMON_NAME, common),
        ]
    )


def _san(host: str, address: str) -> x509.SubjectAlternativeName:
    names: list[x509.GeneralName] = [x509.DNSName(host)]
    try:
        names.append(x509.IPAddress(ipaddress.ip_address(address)))
    except ValueError:  # a DNS name
        if address != host:
            names.append(x509.DNSName(address))
    return x509.SubjectAlternativeName(names)


def _write_private(path: Path, data: bytes, force: bool) -> None:
    if force:
        path.unlink(missing_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)


def _pem_key(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    )


def _load_ca(cert: Path, key: Path) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    ca = x509.load_pem_x509_certificate(cert.read_bytes())
    ca_key = serialization.load_pem_private_key(key.read_bytes(), password=None)
    if not isinstance(ca_key, ec.EllipticCurvePrivateKey):
        raise DeploymentError(f"{key}: not an EC private key (made by damn certs?)")
    return ca, ca_key


def write_certs(
    dep: Deployment, hosts: list[str] | None = None, force: bool = False, new_ca: bool = False
) -> Written:
    """Write the CA (``security.tls.ca`` and its key beside it, ``*.key``; reused when
    both exist, unless ``new_ca``) and the certificate and key of each of ``hosts``
    (default: every host) where ``security.tls`` says. An existing host file is refused
    unless ``force`` (signing a host again keeps the CA, so the other hosts' files stay
    valid; a new CA invalidates every host's)."""
    if dep.security is None or dep.security.tls is None:
        raise DeploymentError("security.tls: not set in the deployment (nothing to write)")
    tls = dep.security.tls
    names = hosts if hosts is not None else list(dep.hosts)
    for h in names:
        if h not in dep.hosts:
            raise DeploymentError(f"--host: unknown host {h!r} (hosts: {', '.join(dep.hosts)})")
    ca_path, ca_key_path = tls.ca, tls.ca.with_suffix(".key")
    now = datetime.datetime.now(datetime.UTC)
    start = now - datetime.timedelta(days=1)  # a host whose clock is a little behind
    if ca_path.exists() and ca_key_path.exists() and not new_ca:
        ca, ca_key = _load_ca(ca_path, ca_key_path)
    else:
        for p in (ca_path, ca_key_path):
            if p.exists() and not new_ca:
                raise DeploymentError(
                    f"security.tls.ca: {p} exists without its pair; --new-ca makes a new CA"
                )
        ca_path.parent.mkdir(parents=True, exist_ok=True)
        ca_key = ec.generate_private_key(ec.SECP256R1())
        subject = _name(f"damn CA {dep.namespace}", dep.namespace)
        ca = (
            x509.CertificateBuilder()
            .subject_name(subject)
            .issuer_name(subject)
            .public_key(ca_key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(start)
            .not_valid_after(now + datetime.timedelta(days=10 * 365))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(
                x509.KeyUsage(
                    digital_signature=True,
                    content_commitment=False,
                    key_encipherment=False,
                    data_encipherment=False,
                    key_agreement=False,
                    key_cert_sign=True,
                    crl_sign=True,
                    encipher_only=False,
                    decipher_only=False,
                ),
                critical=True,
            )
            .sign(ca_key, hashes.SHA256())
        )
        _write_private(ca_key_path, _pem_key(ca_key), new_ca)
        ca_path.write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    out: dict[str, tuple[Path, Path]] = {}
    for h in names:
        cert_path, key_path = tls.cert_of(h), tls.key_of(h)
        for p in (cert_path, key_path):
            if p.exists() and not force:
                raise DeploymentError(f"{p} exists (host {h!r}); --force writes it again")
        cert_path.parent.mkdir(parents=True, exist_ok=True)
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (
            x509.CertificateBuilder()
            .subject_name(_name(h, dep.namespace))
            .issuer_name(ca.subject)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(start)
            .not_valid_after(now + datetime.timedelta(days=VALID_DAYS))
            .add_extension(_san(h, dep.hosts[h].address), critical=False)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(
                x509.ExtendedKeyUsage(
                    [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
                ),
                critical=False,
            )
            .sign(ca_key, hashes.SHA256())
        )
        _write_private(key_path, _pem_key(key), force)
        cert_path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
        out[h] = (cert_path, key_path)
    return Written(ca=ca_path, ca_key=ca_key_path, hosts=out)


def check_certs(dep: Deployment) -> list[tuple[str, str]]:
    """(level, text) for each host whose certificate is on this machine: signed by the
    deployment's CA, naming the host's address, and valid now (``damn doctor``)."""
    if dep.security is None or dep.security.tls is None:
        return []
    tls = dep.security.tls
    try:
        ca = x509.load_pem_x509_certificate(tls.ca.read_bytes())
    except (OSError, ValueError) as e:
        return [("fail", f"security.tls.ca: cannot load {tls.ca}: {e}")]
    now = datetime.datetime.now(datetime.UTC)
    out: list[tuple[str, str]] = []
    for host, spec in dep.hosts.items():
        path = tls.cert_of(host)
        if not path.exists():
            continue  # another host's files stay on that host
        try:
            cert = x509.load_pem_x509_certificate(path.read_bytes())
            cert.verify_directly_issued_by(ca)
        except (ValueError, TypeError, InvalidSignature) as e:
            out.append(
                ("fail", f"host {host}: {path} is not signed by {tls.ca} ({e or 'bad signature'})")
            )
            continue
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        named = {str(n) for n in san.get_values_for_type(x509.IPAddress)}
        named |= set(san.get_values_for_type(x509.DNSName))
        if spec.address not in named:
            out.append(
                (
                    "fail",
                    f"host {host}: {path} names {sorted(named)}, not its address {spec.address}",
                )
            )
        elif not cert.not_valid_before_utc <= now <= cert.not_valid_after_utc:
            out.append(
                (
                    "fail",
                    f"host {host}: {path} is valid {cert.not_valid_before_utc:%Y-%m-%d} to "
                    f"{cert.not_valid_after_utc:%Y-%m-%d}, not now",
                )
            )
        else:
            days = (cert.not_valid_after_utc - now).days
            out.append(
                ("warn" if days < 30 else "ok", f"host {host}: certificate valid {days} more days")
            )
    return out
