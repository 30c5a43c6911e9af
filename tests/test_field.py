"""Three "machines" in network namespaces: link cuts, a supervisor's death, per-host commands.

The test builds a small field network of its own: a ``switch`` namespace holding a Linux
bridge, and one namespace per host (``vehicle``, ``perception``, ``operator``), each joined
to the switch by one veth pair, with 10.214.x.y addresses that exist only inside these
namespaces. One deployment file (derived from ``deployments/demo.toml``, simulated time)
puts the simulator, the vehicle bridge and the drive arbiter on ``vehicle`` (the hub host),
the turn and speed behaviors on ``perception``, and nothing but the host's router on
``operator``. Every host runs ``damn up FILE --host NAME`` in its namespace.

The test process cannot reach those addresses, so a watcher (``tests/field_watch.py``)
runs inside the vehicle namespace and another inside the perception namespace, each a
Zenoh client of its own host's router, writing one JSON line per sample of note with its
local receive time (``time.time_ns()``: the namespaces share the kernel's realtime clock
with the test, so the test's cut and heal times compare with the watchers' receive times)
and every wrong-key delivery (a message type its key does not carry, or a vote or report
whose sender is not the one its key names). Test events (cut, heal, kill, each ``damn ps``)
go to ``events.jsonl`` beside the watchers' logs, for a look afterwards.

A host is cut in one of two ways: ``linkdown`` sets the host's own veth down (the host sees
no route; the others send into a switch port with no carrier); ``blackhole`` disables the
host's port in the switch (``bridge link set dev X state 0``: both sides keep their
carrier and every frame is dropped, a cable cut behind a switch). This kernel has no netem
and no iptables, so those two are what there is.

Requirements (issue 13 and docs/reliability.md), checked from the recorded data:

- during a cut of the perception host, the actuator's commands (``hw/vehicle/cmd``) go to
  speed 0 within the vote TTL plus the bridge deadline of the last vote that reached the
  vehicle host (so of the cut: that vote is older), on the simulated clock, plus one
  bridge cycle and one simulator step (the watchdog is checked once per cycle, on a clock
  that advances in 20 ms steps: 1.58 s here), and stay 0 until the heal; the vehicle
  host's own traffic keeps flowing (no gap over 0.5 s between consecutive ``clock`` or
  ``hw/vehicle/cmd`` samples at the vehicle watcher, from 1 s before the cut to 2 s after
  the heal);
- within 1 s of the heal every behavior of the perception host counts again (status
  ``valid`` in the drive arbiter's reports) and the actuator is commanded to move;
- no wrong-key delivery at either watcher, and no process reports a wrong-type sample;
- a SIGKILL of the vehicle host's supervisor makes the bridge command a stop within its
  deadline, nothing moves afterwards, no process of that host is left, and ``damn estop``
  on the operator host then fails with "no bridge confirmed";
- ``damn ps`` finds its own host's supervisor without options, ``--host`` reaches another
  host's, and the local one still answers while the host is cut off.
"""

from __future__ import annotations

import bisect
import contextlib
import itertools
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
import tomllib
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from .harness import processes_with

pytestmark = pytest.mark.netns

ROOT = Path(__file__).resolve().parent.parent
WATCH = ROOT / "tests" / "field_watch.py"
HOSTS = ("vehicle", "perception", "operator")
NS = "field"
HUB_PORT = 7447
ROUTER_PORT = 7448
TURN = ("avoid", "seek_goal", "follow_road")  # the perception host's turn behaviors
SPEED = ("cruise", "curvature_limit")  # and its speed behaviors
PERCEPTION = (*TURN, *SPEED)
VEHICLE = ("sim", "bridge", "arbiter")
ROUTER = "router"  # every host's Zenoh router, a process of its supervisor
LINKDOWN_CUTS = ((5.0, "linkdown"), (20.0, "linkdown"), (60.0, "linkdown"))
BLACKHOLE_CUTS = ((20.0, "blackhole"),)
MAX_GAP_S = 0.5  # the largest gap of the vehicle host's own traffic during a cut
RESUME_S = 1.0  # from the heal to "every behavior counts" and "the actuator moves"

DEPLOYMENT = """
name = "field"
namespace = "{ns}"
sim_time = true

[hosts.vehicle]
address = "{vehicle}"
[hosts.perception]
address = "{perception}"
router_port = {router_port}
[hosts.operator]
address = "{operator}"
router_port = {router_port}

[hub]
host = "vehicle"
port = {hub_port}

[zenoh]
multicast_scouting = false
lease_s = 1.0
connect_retry_s = 0.5

# ---------------------------------------------------------------- vehicle: world, bridge, arbiter
[[process]]
name = "sim"
host = "vehicle"
entry = "damn.sim.node:SimNode"
params = {{ scenario = "default", seed = 0, speedup = 1.0 }}

[[process]]
name = "bridge"
host = "vehicle"
entry = "bridges.vehicle:VehicleBridge"
params = {{ driver = "sim", rate_hz = 20, max_curvature = 0.5, max_speed = 1.5, max_reverse_speed = 0.5, deadline_s = 0.5 }}

[[process]]
name = "arbiter"
host = "vehicle"
entry = "damn.arbiters:ArbiterNode"
[process.params]
kind = "drive"
rate_hz = 10
turn = {{ strategy = "fusion", bins = 51, max_curvature = 0.5, smoothing_sigma_bins = 1.0, default_weight = 0.0, weights = {{ avoid = 1.0, seek_goal = 0.4, follow_road = 0.5 }}, priorities = {{ avoid = 4, follow_road = 3, seek_goal = 1 }} }}
speed = {{ max_speed = 1.5, min_speed = -0.5, default_weight = 0.0, weights = {{ cruise = 1.0, curvature_limit = 1.0 }} }}

# ---------------------------------------------------------------- perception: the behaviors
[[process]]
name = "avoid"
host = "perception"
entry = "behaviors.avoid:AvoidObstacles"
params = {{ bins = 51, max_curvature = 0.5, rate_hz = 10, ttl_s = 1.0, vehicle_radius = 0.65 }}

[[process]]
name = "seek_goal"
host = "perception"
entry = "behaviors.seek_goal:SeekGoal"
params = {{ bins = 51, max_curvature = 0.5, rate_hz = 5, ttl_s = 1.0, goal = [40.0, 0.0] }}

[[process]]
name = "follow_road"
host = "perception"
entry = "behaviors.follow_road:FollowRoad"
params = {{ bins = 51, max_curvature = 0.5, rate_hz = 5, ttl_s = 1.0, scenario = "default" }}

[[process]]
name = "cruise"
host = "perception"
entry = "behaviors.speed:Cruise"
params = {{ speed = 1.0, max_speed = 1.5, min_speed = -0.5, ttl_s = 1.0 }}

[[process]]
name = "curvature_limit"
host = "perception"
entry = "behaviors.speed:CurvatureLimit"
params = {{ max_speed = 1.5, min_speed = -0.5, ttl_s = 1.0 }}
"""


def sh(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    r = subprocess.run(list(args), capture_output=True, text=True, timeout=30)
    if check and r.returncode != 0:
        raise AssertionError(f"{' '.join(args)}: exit {r.returncode}: {r.stderr.strip()}")
    return r


# ------------------------------------------------------------------------------------ network


@dataclass
class Net:
    """The namespaces, addresses and links of this module's field network."""

    tag: str
    ns: dict[str, str]  # host -> its namespace
    ip: dict[str, str]  # host -> its address
    dev: dict[str, str]  # host -> its veth, inside its namespace
    port: dict[str, str]  # host -> its veth's peer, a port of the switch's bridge
    switch: str

    def cut(self, host: str, method: str) -> None:
        if method == "linkdown":
            sh("ip", "netns", "exec", self.ns[host], "ip", "link", "set", self.dev[host], "down")
        elif method == "blackhole":
            sh("ip", "netns", "exec", self.switch, "bridge", "link", "set", "dev",
               self.port[host], "state", "0")  # fmt: skip
        else:
            raise ValueError(method)

    def heal(self, host: str, method: str) -> None:
        if method == "linkdown":
            sh("ip", "netns", "exec", self.ns[host], "ip", "link", "set", self.dev[host], "up")
        else:
            sh("ip", "netns", "exec", self.switch, "bridge", "link", "set", "dev",
               self.port[host], "state", "3")  # fmt: skip


@pytest.fixture(scope="module")
def net() -> Iterator[Net]:
    if os.geteuid() != 0 or shutil.which("ip") is None or shutil.which("bridge") is None:
        pytest.skip("needs root and iproute2 (ip, bridge) to create network namespaces")
    tag = uuid.uuid4().hex[:6]
    octet = int(tag[:2], 16) % 200 + 20
    n = Net(
        tag=tag,
        ns={h: f"damn-f{h[0]}-{tag}" for h in HOSTS},
        ip={h: f"10.214.{octet}.{i + 1}" for i, h in enumerate(HOSTS)},
        dev={h: f"f{h[0]}{tag}" for h in HOSTS},
        port={h: f"s{h[0]}{tag}" for h in HOSTS},
        switch=f"damn-fs-{tag}",
    )
    made: list[str] = []
    try:
        for ns in (n.switch, *n.ns.values()):
            sh("ip", "netns", "add", ns)
            made.append(ns)
        sw = ("ip", "netns", "exec", n.switch)
        sh(*sw, "ip", "link", "add", "br0", "type", "bridge")
        sh(*sw, "ip", "link", "set", "br0", "up")
        sh(*sw, "ip", "link", "set", "lo", "up")
        for h in HOSTS:
            ns, dev, port = n.ns[h], n.dev[h], n.port[h]
            sh("ip", "link", "add", dev, "type", "veth", "peer", "name", port)
            sh("ip", "link", "set", dev, "netns", ns)
            sh("ip", "link", "set", port, "netns", n.switch)
            sh(*sw, "ip", "link", "set", port, "master", "br0")
            sh(*sw, "ip", "link", "set", port, "up")
            sh("ip", "netns", "exec", ns, "ip", "addr", "add", f"{n.ip[h]}/24", "dev", dev)
            sh("ip", "netns", "exec", ns, "ip", "link", "set", dev, "up")
            sh("ip", "netns", "exec", ns, "ip", "link", "set", "lo", "up")
        yield n
    finally:
        for ns in made:
            sh("ip", "netns", "del", ns, check=False)


# ------------------------------------------------------------------------------------ watcher logs


class WatchLog:
    """A watcher's JSON-lines file, read incrementally (a torn last line waits)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._pos = 0
        self._buf = b""
        self.by_kind: dict[str, list[dict[str, Any]]] = {}

    def poll(self) -> WatchLog:
        try:
            with self.path.open("rb") as f:
                f.seek(self._pos)
                data = f.read()
        except FileNotFoundError:
            return self
        self._pos += len(data)
        *lines, self._buf = (self._buf + data).split(b"\n")
        for line in lines:
            if line.strip():
                rec = json.loads(line)
                self.by_kind.setdefault(rec["k"], []).append(rec)
        return self

    def of(self, kind: str, since: int = 0, until: int | None = None) -> list[dict[str, Any]]:
        recs = self.by_kind.get(kind, [])
        times = [r["t"] for r in recs]
        lo = bisect.bisect_left(times, since)
        hi = len(recs) if until is None else bisect.bisect_right(times, until)
        return recs[lo:hi]

    def first(
        self, kind: str, since: int, pred: Callable[[dict[str, Any]], bool]
    ) -> dict[str, Any] | None:
        return next((r for r in self.of(kind, since) if pred(r)), None)

    def sim_at(self, t: int, speedup: float = 1.0) -> int:
        """The simulated time at wall time ``t``: the newest clock tick received by then,
        advanced at the simulator's pace since it arrived (never past the next tick)."""
        clock = self.of("clock", 0, t)
        assert clock, "no clock tick before this moment"
        last = clock[-1]
        sim = int(last["sim"] + (t - last["t"]) * speedup)
        later = self.of("clock", t + 1)
        return min(sim, int(later[0]["sim"])) if later else sim

    def all_valid(self, since: int) -> int | None:
        """When (receive time) both the turn and the speed report first showed every
        perception behavior valid, from ``since`` on; None if not yet."""
        firsts: list[int] = []
        for arbiter, names in (("turn", TURN), ("speed", SPEED)):
            r = next(
                (
                    r
                    for r in self.of("report", since)
                    if r["a"] == arbiter and all(r["b"].get(x) == "valid" for x in names)
                ),
                None,
            )
            if r is None:
                return None
            firsts.append(int(r["t"]))
        return max(firsts)

    def max_gap(self, kind: str, since: int, until: int) -> float:
        """The largest gap (s) between consecutive samples of ``kind`` in [since, until],
        counting the window's edges."""
        ts = [since, *(r["t"] for r in self.of(kind, since, until)), until]
        return float(max(b - a for a, b in itertools.pairwise(ts))) / 1e9

    def faults(self) -> list[dict[str, Any]]:
        """Wrong-key deliveries and refused payloads."""
        return [*self.by_kind.get("wrong", []), *self.by_kind.get("bad", [])]


# ------------------------------------------------------------------------------------ the hosts


@dataclass
class Field:
    """One deployment over the three hosts, its watchers, and helpers to drive them."""

    net: Net
    tmp: Path
    file: Path = field(init=False)
    params: dict[str, dict[str, Any]] = field(init=False)
    lease_s: float = field(init=False)
    ups: dict[str, subprocess.Popen[bytes]] = field(default_factory=dict)
    watchers: dict[str, subprocess.Popen[bytes]] = field(default_factory=dict)
    logs: dict[str, WatchLog] = field(default_factory=dict)

    def __post_init__(self) -> None:
        (self.tmp / "deployments").mkdir()
        self.file = self.tmp / "deployments" / "field.toml"
        text = DEPLOYMENT.format(ns=NS, hub_port=HUB_PORT, router_port=ROUTER_PORT, **self.net.ip)
        self.file.write_text(text)
        dep = tomllib.loads(text)
        self.params = {p["name"]: p.get("params", {}) for p in dep["process"]}
        self.lease_s = float(dep["zenoh"]["lease_s"])

    # -- the deployment's own numbers
    @property
    def ttl_s(self) -> float:
        return max(float(self.params[b].get("ttl_s", 1.0)) for b in PERCEPTION)

    @property
    def deadline_s(self) -> float:
        return float(self.params["bridge"].get("deadline_s", 0.5))

    @property
    def speedup(self) -> float:
        return float(self.params["sim"].get("speedup", 1.0))

    @property
    def bridge_period_s(self) -> float:
        return 1.0 / float(self.params["bridge"].get("rate_hz", 20.0))

    @property
    def sim_step_s(self) -> float:
        return float(self.params["sim"].get("dt", 0.02))

    @property
    def bridge_cycle_s(self) -> float:
        """The longest bridge cycle on the simulated clock: its period rounded up to whole
        simulator steps (20 Hz on a 20 ms clock: cycles 40 or 60 ms apart)."""
        return math.ceil(self.bridge_period_s / self.sim_step_s - 1e-9) * self.sim_step_s

    @property
    def stop_bound_s(self) -> float:
        """Last vote -> the actuator's stop, on the simulated clock: the vote counts for its
        TTL, the bridge follows the last command for its deadline; the watchdog is checked
        once per bridge cycle, and a command that crosses a clock step arrives one step
        later on the bridge's clock."""
        return self.ttl_s + self.deadline_s + self.bridge_cycle_s + self.sim_step_s

    @property
    def marker(self) -> str:
        """In the environment of every process this test starts (directly or not)."""
        return f"DAMN_FIELD_TEST={self.net.tag}\0"

    def run_dir(self, host: str) -> Path:
        return self.tmp / f"run-{host}"

    def env(self, host: str, run_dir: Path | None = None) -> dict[str, str]:
        env = dict(os.environ, PYTHONUNBUFFERED="1", PYTHONPATH=str(ROOT))
        env["DAMN_RUN_DIR"] = str(run_dir or self.run_dir(host))
        env["DAMN_FIELD_TEST"] = self.net.tag
        env.pop("DAMN_ZENOH", None)
        env.pop("DAMN_NS", None)
        return env

    def _spawn(self, host: str, args: list[str], log: Path, env: dict[str, str]) -> Any:
        with log.open("wb") as fh:
            return subprocess.Popen(
                ["ip", "netns", "exec", self.net.ns[host], sys.executable, *args],
                env=env, cwd=ROOT, stdin=subprocess.DEVNULL, stdout=fh,
                stderr=subprocess.STDOUT, start_new_session=True,
            )  # fmt: skip

    def up(self, host: str) -> None:
        self.ups[host] = self._spawn(
            host,
            ["-m", "damn", "up", str(self.file), "--host", host,
             "--logs", str(self.tmp / f"logs-{host}"), "--status-every", "0"],
            self.tmp / f"up-{host}.log",
            self.env(host),
        )  # fmt: skip

    def wait_run_file(self, host: str, timeout: float = 60.0) -> dict[str, Any]:
        path = self.run_dir(host) / f"{NS}.json"
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            try:
                return dict(json.loads(path.read_text()))
            except (FileNotFoundError, json.JSONDecodeError):  # not yet, or half written
                pass
            assert self.ups[host].poll() is None, self.tail(f"up-{host}.log")
            time.sleep(0.1)
        raise AssertionError(f"no run file from {host}:\n{self.tail(f'up-{host}.log')}")

    def watch(self, host: str, router: str) -> None:
        out = self.tmp / f"watch-{host}.jsonl"
        self.watchers[host] = self._spawn(
            host,
            [str(WATCH), "--connect", router, "--ns", NS, "--out", str(out),
             "--lease", str(self.lease_s)],
            self.tmp / f"watch-{host}.log",
            self.env(host, run_dir=self.tmp / f"watch-run-{host}"),  # not the host's run dir
        )  # fmt: skip
        self.logs[host] = WatchLog(out)

    def start(self) -> None:
        r = subprocess.run(
            [sys.executable, "-m", "damn", "check", str(self.file)],
            capture_output=True, text=True, env=self.env("check"), cwd=ROOT, timeout=60,
        )  # fmt: skip
        assert r.returncode == 0, r.stdout + r.stderr  # the deployment is valid as written
        self.up("vehicle")
        info = self.wait_run_file("vehicle")
        assert info["router"] == f"tcp/{self.net.ip['vehicle']}:{HUB_PORT}", info
        self.watch("vehicle", info["router"])
        for host in ("perception", "operator"):
            self.up(host)
        for host in ("perception", "operator"):
            info = self.wait_run_file(host)
            assert info["router"] == f"tcp/{self.net.ip[host]}:{ROUTER_PORT}", info
        self.watch("perception", f"tcp/{self.net.ip['perception']}:{ROUTER_PORT}")

    @property
    def veh(self) -> WatchLog:
        return self.logs["vehicle"].poll()

    def wait(self, cond: Callable[[], Any], timeout: float, what: str) -> Any:
        end = time.monotonic() + timeout
        while True:
            got = cond()
            if got is not None and got is not False:
                return got
            if time.monotonic() > end:
                raise AssertionError(f"timed out ({timeout} s) waiting for {what}")
            for host, p in self.ups.items():
                assert p.poll() is None, f"damn up on {host} exited:\n{self.tail(f'up-{host}.log')}"
            time.sleep(0.1)

    def wait_driving(self, since: int, timeout: float = 30.0) -> int:
        """Until every perception behavior counts and the actuator is commanded to move
        (both from ``since`` on); returns when (the later receive time)."""

        def driving() -> int | None:
            log = self.veh
            valid = log.all_valid(since)
            moving = log.first("hw", since, lambda r: r["v"] > 0.3)
            return max(valid, moving["t"]) if valid is not None and moving is not None else None

        return int(self.wait(driving, timeout, "every behavior valid and the vehicle moving"))

    def damn(
        self, host: str, *args: str, timeout: float = 60.0
    ) -> subprocess.CompletedProcess[str]:
        """A `damn` command typed on ``host`` (its run dir: no --connect, no --ns)."""
        return subprocess.run(
            ["ip", "netns", "exec", self.net.ns[host], sys.executable, "-m", "damn", *args],
            capture_output=True, text=True, env=self.env(host), cwd=ROOT, timeout=timeout,
        )  # fmt: skip

    def ps(self, host: str, *args: str) -> dict[str, dict[str, Any]]:
        t = time.time_ns()
        r = self.damn(host, "ps", "--json", *args, timeout=45)
        self.note("ps", host=host, args=list(args), rc=r.returncode, s=(time.time_ns() - t) / 1e9)
        assert r.returncode == 0, (host, args, r.stdout, r.stderr)
        return {row["name"]: row for row in json.loads(r.stdout)}

    def note(self, event: str, **fields: Any) -> int:
        """Record a test event (cut, heal, kill) in ``events.jsonl`` next to the watchers'
        logs, with its time (``time.time_ns()``, the watchers' clock); return the time."""
        t = time.time_ns()
        with (self.tmp / "events.jsonl").open("a") as fh:
            fh.write(json.dumps({"t": t, "event": event, **fields}) + "\n")
        return t

    def cut(self, host: str, method: str) -> int:
        """Cut ``host`` off; returns the time just before the cut."""
        t = self.note("cut", host=host, method=method)
        self.net.cut(host, method)
        return t

    def heal(self, host: str, method: str) -> int:
        """Reconnect ``host``; returns the time right after the command returned."""
        self.net.heal(host, method)
        return self.note("heal", host=host, method=method)

    def tail(self, name: str, chars: int = 4000) -> str:
        path = self.tmp / name
        if not path.exists():
            return f"({name}: none)"
        return f"----- {name} (tail)\n" + path.read_text(errors="replace")[-chars:]

    def close(self) -> None:
        for p in self.ups.values():
            if p.poll() is None:
                os.kill(p.pid, signal.SIGTERM)
        for p in self.ups.values():
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(timeout=10)
        for pid in processes_with(self.marker):  # left by a supervisor that died: never leave them
            if pid not in {w.pid for w in self.watchers.values()}:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)
        for w in self.watchers.values():
            if w.poll() is None:
                os.kill(w.pid, signal.SIGTERM)
        for w in self.watchers.values():
            try:
                w.wait(timeout=10)
            except subprocess.TimeoutExpired:
                os.killpg(w.pid, signal.SIGKILL)
                w.wait(timeout=10)
        for pid in processes_with(self.marker):
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)


@pytest.fixture(scope="module")
def fld(net: Net, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Field]:
    """The deployment up on all three hosts, watched, the vehicle driving; shared by the
    tests of this module (one start-up: they run in file order, the supervisor's SIGKILL
    last). Each test starts by waiting until the vehicle drives again."""
    f = Field(net, tmp_path_factory.mktemp("field"))
    try:
        with shown_on_failure(f):
            f.start()
            f.wait_driving(0, timeout=90)
        yield f
    finally:
        f.close()


@contextlib.contextmanager
def shown_on_failure(f: Field) -> Iterator[None]:
    """On a failure, print the tails of the up-logs and the watchers' logs (pytest shows
    a failed test's output)."""
    try:
        yield
    except BaseException:
        for name in (*(f"up-{h}.log" for h in HOSTS), *(f"watch-{h}.log" for h in f.logs)):
            print(f.tail(name))
        raise


# ------------------------------------------------------------------------------------ the tests


@dataclass
class CutResult:
    cut_s: float
    method: str
    stop_sim_s: float | None = None  # last vote received -> first stop command (sim clock)
    stop_cut_s: float | None = None  # the cut command -> that stop (sim clock)
    moved_during_cut: int = 0  # actuator commands with speed > 0 after that stop, before the heal
    gap_clock_s: float = 0.0  # the largest gap of the vehicle host's clock during the cut
    gap_hw_s: float = 0.0  # and of its actuator commands
    valid_s: float | None = None  # heal -> every perception behavior valid again
    move_s: float | None = None  # heal -> the actuator commanded to move again
    errors: list[str] = field(default_factory=list)

    def row(self) -> str:
        def f(x: float | None) -> str:
            return "none" if x is None else f"{x:.3f}"

        return (
            f"{self.cut_s:>4.0f} s {self.method:<9} stop(sim) {f(self.stop_sim_s)} s after the "
            f"last vote, {f(self.stop_cut_s)} s after the cut  "
            f"max gap clock {self.gap_clock_s:.3f} s hw {self.gap_hw_s:.3f} s  "
            f"valid after heal {f(self.valid_s)} s  moving after heal {f(self.move_s)} s"
        )


def one_cut(f: Field, cut_s: float, method: str) -> CutResult:
    """Cut the perception host for ``cut_s`` while the vehicle drives, heal it, measure."""
    res = CutResult(cut_s, method)
    f.wait_driving(time.time_ns(), timeout=30)
    time.sleep(1.0)  # a second of steady driving before the cut
    t_cut = f.cut("perception", method)
    try:
        time.sleep(cut_s)
    finally:
        t_heal = f.heal("perception", method)
    # What resumes, then 2 s more of the vehicle host's traffic after the heal.
    try:
        f.wait(lambda: f.veh.all_valid(t_heal), 20, "every behavior valid after the heal")
        f.wait(lambda: f.veh.first("hw", t_heal, lambda r: r["v"] > 0), 20, "moving again")
    except AssertionError as e:
        res.errors.append(str(e))
    time.sleep(max(0.0, (t_heal + 2_000_000_000 - time.time_ns()) / 1e9))
    log = f.veh
    sim_cut = log.sim_at(t_cut, f.speedup)
    stop = log.first("hw", t_cut, lambda r: r["v"] == 0.0)
    votes = [r for r in log.of("vote", t_cut - 2_000_000_000) if r["src"] in PERCEPTION]
    if stop is None or stop["t"] > t_heal:
        res.errors.append("no stop command during the cut")
    elif not (last := [r for r in votes if r["t"] <= stop["t"]]):
        res.errors.append("no vote received before the stop")
    else:
        # The last vote that reached the vehicle host is stamped before the cut: a stop
        # within the bound of it is within the bound of the cut too.
        res.stop_sim_s = (stop["s"] - max(r["s"] for r in last)) / 1e9
        res.stop_cut_s = (stop["s"] - sim_cut) / 1e9
        res.moved_during_cut = sum(1 for r in log.of("hw", stop["t"], t_heal) if r["v"] != 0.0)
    window = (t_cut - 1_000_000_000, t_heal + 2_000_000_000)
    res.gap_clock_s = log.max_gap("clock", *window)
    res.gap_hw_s = log.max_gap("hw", *window)
    valid = log.all_valid(t_heal)
    res.valid_s = None if valid is None else (valid - t_heal) / 1e9
    move = log.first("hw", t_heal, lambda r: r["v"] > 0)
    res.move_s = None if move is None else (move["t"] - t_heal) / 1e9
    if res.stop_sim_s is not None and res.stop_sim_s > f.stop_bound_s:
        res.errors.append(
            f"stopped {res.stop_sim_s:.3f} s (sim) after the last vote, "
            f"bound {f.stop_bound_s:.3f} s"
        )
    if any(r["t"] > t_cut + 1_000_000_000 for r in votes if r["t"] < t_heal):
        res.errors.append("votes from the perception host arrived during the cut")
    if res.moved_during_cut:
        res.errors.append(f"{res.moved_during_cut} moving commands after the stop, during the cut")
    for what, gap in (("clock", res.gap_clock_s), ("hw/vehicle/cmd", res.gap_hw_s)):
        if gap > MAX_GAP_S:
            res.errors.append(f"the vehicle host's {what} stalled {gap:.3f} s")
    for what, delay in (("every behavior valid", res.valid_s), ("moving", res.move_s)):
        if delay is None or delay > RESUME_S:
            res.errors.append(f"{what} {delay} s after the heal (bound {RESUME_S} s)")
    return res


def run_cuts(fld: Field, cuts: tuple[tuple[float, str], ...]) -> None:
    """Cut the perception host ``cuts`` times in a row; check every requirement on each,
    and that no wrong-key sample was seen since the deployment started."""
    with shown_on_failure(fld):
        results = [one_cut(fld, cut_s, method) for cut_s, method in cuts]
        faults = {h: fld.logs[h].poll().faults() for h in fld.logs}
        stats = {h: (fld.logs[h].by_kind.get("stats") or [{"n": {}}])[-1]["n"] for h in fld.logs}
        rows = {**fld.ps("vehicle"), **fld.ps("vehicle", "--host", "perception")}
        degraded = {n: r["health"] for n, r in rows.items() if str(r["health"]) != "ok"}
        summary = "\n".join(
            [
                f"stop bound {fld.stop_bound_s:.3f} s (sim) = ttl {fld.ttl_s} s + deadline "
                f"{fld.deadline_s} s + one bridge cycle {fld.bridge_cycle_s:.3f} s + one "
                f"sim step {fld.sim_step_s:.3f} s; lease {fld.lease_s} s",
                *(r.row() for r in results),
                *(
                    f"watcher {h}: {sum(s.values())} samples so far, {len(faults[h])} "
                    "wrong-key/refused"
                    for h, s in stats.items()
                ),
            ]
        )
        print(summary)
        errors = [f"{r.cut_s:.0f} s {r.method}: {e}" for r in results for e in r.errors]
        errors += [f"watcher {h}: {x}" for h, fs in faults.items() for x in fs[:10]]
        errors += [f"{n}: health {h}" for n, h in degraded.items()]
        assert not errors, summary + "\n" + "\n".join(errors)


@pytest.mark.timeout(180)
def test_ps_finds_its_own_host_and_other_hosts_even_while_cut(fld: Field) -> None:
    with shown_on_failure(fld):
        fld.wait_driving(time.time_ns(), timeout=30)
        # Typed on the vehicle host, --host reaches the perception host's supervisor.
        rows = fld.ps("vehicle", "--host", "perception")
        assert set(rows) == {ROUTER, *PERCEPTION}, rows
        assert all(
            r["host"] == "perception" and r["pid"] and r["state"] == "running"
            for r in rows.values()
        ), rows
        pids = {n: r["pid"] for n, r in rows.items()}
        # Typed on the perception host with no option, it finds its own supervisor.
        assert {n: r["pid"] for n, r in fld.ps("perception").items()} == pids
        # Cut off from the others, each host still answers for itself.
        fld.cut("perception", "linkdown")
        try:
            time.sleep(2 * fld.lease_s + 0.5)  # every link to the far side is known dead by now
            cut = fld.ps("perception")
            assert {n: r["pid"] for n, r in cut.items()} == pids, cut
            assert all(r["state"] == "running" for r in cut.values()), cut
            veh = fld.ps("vehicle")
            assert set(veh) == {ROUTER, *VEHICLE}, veh
            assert all(r["pid"] for r in veh.values()), veh
        finally:
            fld.heal("perception", "linkdown")
        fld.wait_driving(time.time_ns(), timeout=30)


@pytest.mark.timeout(180)
def test_a_blackholed_perception_host_stops_and_resumes_the_vehicle(fld: Field) -> None:
    """The same requirements when the switch drops the host's frames silently (both sides
    keep their carrier: connection attempts during the cut get no answer at all, where a
    linkdown makes them fail at once)."""
    run_cuts(fld, BLACKHOLE_CUTS)


@pytest.mark.timeout(300)
def test_link_cuts_of_the_perception_host_stop_and_resume_the_vehicle(fld: Field) -> None:
    run_cuts(fld, LINKDOWN_CUTS)


@pytest.mark.timeout(240)
def test_a_killed_vehicle_supervisor_stops_the_vehicle_and_leaves_nothing(fld: Field) -> None:
    with shown_on_failure(fld):
        fld.wait_driving(time.time_ns(), timeout=30)
        # While it runs, the operator's e-stop reaches the bridge (and is released again).
        r = fld.damn("operator", "estop", "--reason", "field test")
        assert r.returncode == 0, (r.stdout, r.stderr)
        assert "1 of 1 bridges confirmed" in r.stdout, (r.stdout, r.stderr)
        r = fld.damn("operator", "estop", "--release")
        assert r.returncode == 0, (r.stdout, r.stderr)
        assert "1 of 1" in r.stdout, (r.stdout, r.stderr)
        fld.wait_driving(time.time_ns(), timeout=30)
        time.sleep(1.0)

        up = fld.ups["vehicle"]
        vehicle_run = f"DAMN_RUN_DIR={fld.run_dir('vehicle')}\0"
        children = [p for p in processes_with(vehicle_run) if p != up.pid]
        assert len(children) >= len(VEHICLE) + 1, children  # the router, sim, bridge, arbiter
        t_kill = fld.note("sigkill", host="vehicle", pid=up.pid)
        os.kill(up.pid, signal.SIGKILL)  # the supervisor only, not its children
        up.wait(timeout=10)
        del fld.ups["vehicle"]  # dead: the teardown must not wait for it
        stop = fld.wait(
            lambda: fld.veh.first("hw", t_kill, lambda r: r["v"] == 0.0), 10, "a stop command"
        )
        end = time.monotonic() + 20
        while processes_with(vehicle_run) and time.monotonic() < end:
            time.sleep(0.1)
        left = processes_with(vehicle_run)
        assert left == [], [Path(f"/proc/{p}/cmdline").read_bytes() for p in left]
        log = fld.veh
        stop_s = (stop["t"] - t_kill) / 1e9
        sim_stop_s = (stop["s"] - log.sim_at(t_kill, fld.speedup)) / 1e9
        after = log.of("hw", stop["t"])
        print(
            f"SIGKILL -> stop command: {stop_s:.3f} s (receive time), {sim_stop_s:.3f} s "
            f"(sim clock); {len(after)} commands from then on, speeds {sorted({r['v'] for r in after})}"
        )
        assert stop_s <= fld.deadline_s, f"stop {stop_s:.3f} s after the kill"
        assert all(r["v"] == 0.0 for r in after), after  # nothing moved it afterwards
        # With no bridge left, an e-stop from the operator cannot be confirmed, and it says so.
        r = fld.damn("operator", "estop", timeout=90)
        assert r.returncode == 1, (r.stdout, r.stderr)
        assert "no bridge confirmed" in r.stderr, (r.stdout, r.stderr)
        faults = [*fld.logs["vehicle"].faults(), *fld.logs["perception"].poll().faults()]
        assert not faults, faults
