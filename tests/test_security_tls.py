"""[security.tls] with real processes: `damn certs` writes a CA and the host's
certificate, `damn up` runs a small driving deployment with mutual TLS on every link
(and user/password on top). A session over plain TCP, one over TLS without a client
certificate and one with a certificate of another deployment's CA are refused; a
session with the host's certificate and the CLI's credentials sees the rover drive,
and `damn ps` and `damn estop` work through the run file."""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
from pathlib import Path

import pytest

from damn.deploy.security import password
from damn.messages import DriveCommand
from damn.settings import AuthSettings, TlsSettings, ZenohSettings
from damn.transport import open_zenoh

from .harness import Collector, damn_up
from .test_security_mission import SECRET
from .test_security_mission import deployment as secured

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parent.parent


def deployment(folder: Path, port: int, ns: str) -> Path:
    """The driving deployment of tests/test_security_mission.py, with mutual TLS."""
    tls = 'tls = { ca = "certs/ca.pem", cert = "certs/{host}.pem", key = "certs/{host}.key" }'
    return secured(folder, port, ns, tls)


def damn(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "damn", *args],
        capture_output=True, text=True, cwd=ROOT, timeout=60,
    )  # fmt: skip


def client(port: int, scheme: str, ca: Path, cert: Path | None) -> ZenohSettings:
    tls = TlsSettings(
        root_ca_certificate=ca,
        connect_certificate=cert,
        connect_private_key=cert.with_suffix(".key") if cert else None,
        enable_mtls=cert is not None,
    )
    return ZenohSettings(
        mode="client",
        multicast_scouting=False,
        connect=[f"{scheme}/127.0.0.1:{port}"],
        tls=tls if scheme == "tls" else None,
        auth=AuthSettings(user="cli@localhost", password=password(SECRET, "cli@localhost")),
    )


async def test_only_hosts_with_a_certificate_of_the_deployment_connect(
    port: int, tmp_path: Path
) -> None:
    path = deployment(tmp_path, port, "tls")
    other = deployment(tmp_path / "elsewhere", port, "oth")
    for p in (path, other):
        r = await asyncio.to_thread(damn, "certs", str(p))
        assert r.returncode == 0, r.stderr
    certs = tmp_path / "deployments" / "certs"
    assert {f.name for f in certs.iterdir()} == {
        "ca.pem",
        "ca.key",
        "localhost.pem",
        "localhost.key",
    }
    for key in ("ca.key", "localhost.key"):
        assert (certs / key).stat().st_mode & 0o077 == 0, key
    r = await asyncio.to_thread(damn, "certs", str(path))  # never over existing files
    assert r.returncode != 0
    assert "--force" in r.stderr
    r = await asyncio.to_thread(damn, "doctor", "--offline", str(path))
    assert r.returncode == 0, r.stdout + r.stderr
    assert "host localhost: certificate valid" in r.stdout

    async with damn_up(path, tmp_path, "tls", "--quiet") as up:
        run = json.loads((tmp_path / "run" / "tls.json").read_text())
        assert run["router"] == f"tls/127.0.0.1:{port}", run
        hw = Collector(up.bus, "damn/tls/hw/vehicle/cmd", DriveCommand)  # as cli@localhost
        await hw.wait(lambda m: m.speed > 0.5, timeout=90, what="the rover drives")
        mine = certs / "localhost.pem"
        theirs = tmp_path / "elsewhere" / "deployments" / "certs" / "localhost.pem"
        ok = open_zenoh(client(port, "tls", certs / "ca.pem", mine))
        ok.close()
        for refused in (
            client(port, "tcp", certs / "ca.pem", None),  # no TLS at all
            client(port, "tls", certs / "ca.pem", None),  # TLS without a certificate
            client(port, "tls", certs / "ca.pem", theirs),  # another deployment's host
            client(port, "tls", theirs.parent / "ca.pem", theirs),
        ):
            with pytest.raises(ConnectionError):
                open_zenoh(refused).close()
        rows = await asyncio.to_thread(up.ps)
        assert {"sim", "bridge", "arbiter", "ahead", "cruise", "router"} <= set(rows)
        assert all(row["state"] == "running" for row in rows.values()), rows
        r = await asyncio.to_thread(up.damn, "estop")
        assert r.returncode == 0, r.stderr
        assert "1 of 1 bridges confirmed" in r.stdout, r.stdout
        await hw.wait(lambda m: m.speed == 0.0, 10, "stopped by the e-stop")
        hw.close()
