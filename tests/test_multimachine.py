"""Two "machines" in network namespaces this test creates: one deployment file, two hosts.

A base station (arbiter, one behavior, the Zenoh hub) and a rover (another
behavior) each run `damn up FILE --host NAME` inside their own namespace,
joined by a veth pair with addresses that exist only inside these namespaces.
Cutting the link drops the rover's behavior from the arbiter (after the
configured lease); restoring it brings the behavior back.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

pytestmark = pytest.mark.netns

ROOT = Path(__file__).resolve().parent.parent


def sh(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    return subprocess.run(list(args), capture_output=True, text=True, check=check)


@dataclass
class Net:
    base: str
    rover: str
    base_ip: str
    rover_ip: str
    veth_rover: str


@pytest.fixture
def net() -> Iterator[Net]:
    if os.geteuid() != 0 or shutil.which("ip") is None:
        pytest.skip("needs root and iproute2 to create network namespaces")
    tag = uuid.uuid4().hex[:6]
    base, rover = f"damn-b-{tag}", f"damn-r-{tag}"
    vb, vr = f"vb{tag}", f"vr{tag}"
    octet = int(tag[:2], 16) % 200 + 20
    n = Net(base, rover, f"10.213.{octet}.1", f"10.213.{octet}.2", vr)
    try:
        sh("ip", "netns", "add", base)
        sh("ip", "netns", "add", rover)
        sh("ip", "link", "add", vb, "type", "veth", "peer", "name", vr)
        sh("ip", "link", "set", vb, "netns", base)
        sh("ip", "link", "set", vr, "netns", rover)
        for ns, dev, ip in ((base, vb, n.base_ip), (rover, vr, n.rover_ip)):
            sh("ip", "netns", "exec", ns, "ip", "addr", "add", f"{ip}/24", "dev", dev)
            sh("ip", "netns", "exec", ns, "ip", "link", "set", dev, "up")
            sh("ip", "netns", "exec", ns, "ip", "link", "set", "lo", "up")
        yield n
    finally:
        sh("ip", "netns", "del", base, check=False)
        sh("ip", "netns", "del", rover, check=False)


DEPLOYMENT = """
name = "field"
namespace = "field"

[hosts.base]
address = "{base_ip}"
[hosts.rover]
address = "{rover_ip}"

[hub]
host = "base"
port = 7447

[zenoh]
multicast_scouting = false
lease_s = 1.0

[[process]]
name = "turn"
host = "base"
entry = "damn.arbiter:ArbiterNode"
params = {{ kind = "turn", rate_hz = 10 }}

[[process]]
name = "near"
host = "base"
entry = "behaviors.scripted:Bump"
params = {{ desired = 0.0, rate_hz = 10 }}

[[process]]
name = "far"
host = "rover"
entry = "behaviors.scripted:Bump"
params = {{ desired = 0.1, rate_hz = 10 }}
"""


SECURED = """
[security]
secret_file = "secret.key"
tls = {{ ca = "pki/ca.pem", cert = "pki/{{host}}.pem", key = "pki/{{host}}.key" }}
"""


class Hosts:
    def __init__(self, net: Net, tmp: Path, secured: bool = False) -> None:
        self.net = net
        self.tmp = tmp
        self.secured = secured
        self.procs: list[subprocess.Popen[bytes]] = []
        (tmp / "deployments").mkdir()
        self.file = tmp / "deployments" / "field.toml"
        text = DEPLOYMENT + (SECURED if secured else "")
        self.file.write_text(text.format(base_ip=net.base_ip, rover_ip=net.rover_ip))
        if secured:  # one secret and one certificate per host, as `damn certs` writes them
            (tmp / "deployments" / "secret.key").write_bytes(b"the field test's secret, 32 bytes")
            r = subprocess.run(
                [sys.executable, "-m", "damn", "certs", str(self.file)],
                capture_output=True, text=True, cwd=ROOT, timeout=60,
            )  # fmt: skip
            assert r.returncode == 0, r.stderr

    def env(self, host: str) -> dict[str, str]:
        env = dict(os.environ, PYTHONUNBUFFERED="1", DAMN_RUN_DIR=str(self.tmp / f"run-{host}"))
        env.pop("DAMN_ZENOH", None)
        env["PYTHONPATH"] = str(ROOT)
        return env

    def up(self, ns: str, host: str) -> subprocess.Popen[bytes]:
        log = (self.tmp / f"up-{host}.log").open("wb")
        p = subprocess.Popen(
            ["ip", "netns", "exec", ns, sys.executable, "-m", "damn", "up", str(self.file),
             "--host", host, "--logs", str(self.tmp / f"logs-{host}")],
            env=self.env(host), cwd=ROOT, stdout=log, stderr=subprocess.STDOUT,
            start_new_session=True,
        )  # fmt: skip
        log.close()
        self.procs.append(p)
        return p

    def report(self, timeout: float = 30.0) -> dict[str, str]:
        """One turn-arbiter report as seen from inside the base namespace (secured: as
        the base's CLI, with the credentials and certificate its run file names)."""
        where = ["--connect", f"tcp/{self.net.base_ip}:7447", "--no-multicast"]
        if self.secured:
            run_file = self.tmp / "run-base" / "field.json"
            end = time.monotonic() + timeout
            while not run_file.exists():  # the CLI finds its router and credentials there
                assert time.monotonic() < end, (self.tmp / "up-base.log").read_text()
                time.sleep(0.1)
            where = ["--ns", "field"]
        env = self.env("base" if self.secured else "probe")
        r = subprocess.run(
            ["ip", "netns", "exec", self.net.base, sys.executable, "-m", "damn", *where,
             "echo", "damn/field/report/turn", "--count", "1"],
            capture_output=True, text=True, env=env, cwd=ROOT, timeout=timeout,
        )  # fmt: skip
        assert r.returncode == 0, r.stderr
        line = json.loads(r.stdout.strip().splitlines()[-1])
        return {b["name"]: b["status"] for b in line["behaviors"]}

    def wait_report(self, cond: object, what: str, timeout: float = 60.0) -> dict[str, str]:
        end = time.monotonic() + timeout
        last: dict[str, str] = {}
        while time.monotonic() < end:
            last = self.report()
            if cond(last):  # type: ignore[operator]
                return last
        raise AssertionError(f"timed out waiting for {what}; last report: {last}")

    def close(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        for p in self.procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()


@pytest.mark.parametrize("secured", [False, True], ids=["open", "tls+users"])
def test_one_file_two_hosts_and_a_cut_link(net: Net, tmp_path: Path, secured: bool) -> None:
    """The same file on both hosts; secured, every link is mutual TLS with one
    certificate per host and every session a user of its router (the rover's router a
    user of the hub)."""
    hosts = Hosts(net, tmp_path, secured)
    try:
        hosts.up(net.base, "base")
        hosts.up(net.rover, "rover")
        both = hosts.wait_report(
            lambda s: s == {"near": "valid", "far": "valid"}, "both hosts voting"
        )
        assert both == {"near": "valid", "far": "valid"}
        # Cut the cable: the rover's behavior leaves once the 1 s lease expires.
        sh("ip", "netns", "exec", net.rover, "ip", "link", "set", net.veth_rover, "down")
        hosts.wait_report(lambda s: "far" not in s and s.get("near") == "valid", "rover dropped")
        # Restore it: the rover's peers reconnect and its behavior counts again.
        sh("ip", "netns", "exec", net.rover, "ip", "link", "set", net.veth_rover, "up")
        hosts.wait_report(lambda s: s.get("far") == "valid", "rover back", timeout=90)
    finally:
        hosts.close()
        for name in ("base", "rover"):
            log = tmp_path / f"up-{name}.log"
            if log.exists() and "Traceback" in log.read_text():
                print(log.read_text()[-3000:])
