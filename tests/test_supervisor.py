"""`damn up` / `ps` / `swap` / `down` with real processes over Zenoh on loopback."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import pytest

from damn.messages import ArbiterReport, Pose2D, VehicleState, encode

from .conftest import wait_for
from .harness import Collector, Up, damn_up, processes_with, statuses

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parent.parent

CRASHER = """
import asyncio
from damn import Node

class Crash(Node):
    async def run(self) -> None:
        await asyncio.sleep(0.2)
        raise RuntimeError("boom (on purpose)")

class Silent(Node):
    role = "behavior"  # alive, never votes: an arbiter will never count it

class BadBehavior(Node):
    role = "behavior"
    async def setup(self) -> None:
        raise RuntimeError("this replacement never comes up")
"""


def deployment(tmp: Path, extra: str = "") -> Path:
    (tmp / "crash.py").write_text(CRASHER)
    text = f"""
name = "sup"
namespace = "sup"
[[process]]
name = "turn"
entry = "damn.arbiter:ArbiterNode"
params = {{ kind = "turn", rate_hz = 20 }}
[[process]]
name = "b1"
entry = "behaviors.scripted:Bump"
params = {{ desired = 0.04, rate_hz = 20 }}
[[process]]
name = "b2"
entry = "behaviors.scripted:Bump"
params = {{ desired = 0.0, rate_hz = 20 }}
{extra}
"""
    d = tmp / "deployments"
    d.mkdir(exist_ok=True)
    path = d / "sup.toml"
    path.write_text(text)
    return path


@pytest.fixture
async def up(tmp_path: Path) -> AsyncIterator[Up]:
    async with damn_up(deployment(tmp_path), tmp_path, "sup", "--status-every", "0.5") as u:
        yield u


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


async def test_up_ps_down_leaves_nothing_running(up: Up) -> None:
    reports = Collector(up.bus, "damn/sup/report/turn", ArbiterReport)
    await reports.wait(lambda r: statuses(r) == {"b1": "valid", "b2": "valid"}, what="both valid")
    rows = await asyncio.to_thread(up.ps)
    assert set(rows) == {"router", "turn", "b1", "b2"}  # the host's Zenoh router too
    assert {r["role"] for r in rows.values()} == {"router", "arbiter", "behavior"}
    pids = [int(str(r["pid"])) for r in rows.values()]
    assert all(alive(p) for p in pids)
    assert rows["b1"]["state"] == "running"
    assert rows["b1"]["restarts"] == 0
    assert isinstance(rows["b1"]["last_vote_age_s"], float)  # as the arbiter sees it
    r = await asyncio.to_thread(up.damn, "logs", "turn")
    assert r.returncode == 0
    assert "damn" in r.stdout
    # `damn up` shows a live status table as it runs.
    up_log = up.log_path.read_text()
    assert "RESTARTS" in up_log
    assert "VOTE AGE" in up_log
    r = await asyncio.to_thread(up.damn, "down")
    assert r.returncode == 0, r.stderr
    assert await asyncio.to_thread(up.proc.wait, 30) == 0
    for p in pids:
        for _ in range(100):
            if not alive(p):
                break
            await asyncio.sleep(0.05)
        assert not alive(p), f"pid {p} still running after down"
    reports.close()


async def test_swap_keeps_a_command_every_cycle_and_failed_swap_keeps_old(up: Up) -> None:
    reports = Collector(up.bus, "damn/sup/report/turn", ArbiterReport)
    await reports.wait(lambda r: statuses(r) == {"b1": "valid", "b2": "valid"}, what="both valid")
    old_pid = (await asyncio.to_thread(up.ps))["b1"]["pid"]
    first = reports.last().seq
    params = json.dumps({"desired": -0.08, "rate_hz": 20})
    r = await asyncio.to_thread(up.damn, "swap", "b1", "--params", params)
    assert r.returncode == 0, r.stderr
    new_pid = (await asyncio.to_thread(up.ps))["b1"]["pid"]
    assert new_pid != old_pid
    assert not alive(int(str(old_pid)))
    rep = await reports.wait(
        lambda r: r.command is not None and r.command < 0, what="new b1 counts"
    )
    during = [m for m in reports.messages if m.seq > first and m.seq <= rep.seq]
    assert during, "no reports during the swap"
    assert all(m.status == "ok" and m.command is not None for m in during)  # zero cycles without
    # A replacement that never comes up: the old one stays and the command says why.
    r = await asyncio.to_thread(up.damn, "swap", "b1", "--entry", "crash.py:BadBehavior")
    assert r.returncode == 1
    assert "failed" in r.stderr
    assert "old one keeps running" in r.stderr
    rows = await asyncio.to_thread(up.ps)
    assert rows["b1"]["pid"] == new_pid
    assert alive(int(str(new_pid)))
    seq = reports.last().seq
    rep = await reports.wait(lambda r: r.seq > seq + 2, what="reports go on")
    assert statuses(rep)["b1"] == "valid"
    reports.close()


async def test_commands_find_the_local_deployment_without_ns_or_connect(up: Up) -> None:
    """The README's sequence: `damn up FILE`, then `damn ps`, `damn nodes`, `damn echo`
    with neither --ns nor --connect find the one deployment running on this machine."""

    def plain(*args: str) -> subprocess.CompletedProcess[str]:
        env = {k: v for k, v in up.env.items() if k != "DAMN_NS"}
        return subprocess.run(
            [sys.executable, "-m", "damn", *args],
            capture_output=True,
            text=True,
            env=env,
            cwd=ROOT,
            timeout=60,
        )

    r = await asyncio.to_thread(plain, "ps", "--json")
    assert r.returncode == 0, r.stderr
    assert {row["name"] for row in json.loads(r.stdout)} == {"router", "turn", "b1", "b2"}
    r = await asyncio.to_thread(plain, "nodes", "--json")
    assert r.returncode == 0, r.stderr
    assert {"turn", "b1", "b2"} <= {row["name"] for row in json.loads(r.stdout)}, r.stdout
    r = await asyncio.to_thread(plain, "echo", "damn/sup/report/turn", "--count", "1")
    assert r.returncode == 0, (r.stdout, r.stderr)
    assert '"ArbiterReport"' in r.stdout, (r.stdout, r.stderr)


async def test_doctor_asks_every_host_for_its_clock(up: Up, tmp_path: Path) -> None:
    r = await asyncio.to_thread(up.damn, "doctor", str(tmp_path / "deployments" / "sup.toml"))
    assert r.returncode == 0, (r.stdout, r.stderr)
    line = next(x for x in r.stdout.splitlines() if "host localhost" in x)
    assert line.startswith("  ok"), r.stdout
    assert "supervisor answers" in line, r.stdout
    offset = float(line.split("clock offset ")[1].split(" s")[0])
    assert abs(offset) < 0.1  # one machine: the same clock, up to the round trip


async def test_a_wrong_type_on_a_key_shows_in_ps(up: Up) -> None:
    """A VehicleState on a vote key: the arbiter is counted degraded, and `damn ps` says
    so (not only a counter), while it goes on arbitrating."""
    reports = Collector(up.bus, "damn/sup/report/turn", ArbiterReport)
    await reports.wait(lambda r: statuses(r) == {"b1": "valid", "b2": "valid"}, what="both valid")
    pub = up.transport.publisher("damn/sup/votes/turn/b1")
    state = VehicleState(stamp_ns=1, pose=Pose2D(x=0.0, y=0.0, theta=0.0), speed=0.0, curvature=0.0)
    loop = asyncio.get_running_loop()
    end = loop.time() + 30
    rows: dict[str, dict[str, object]] = {}
    while loop.time() < end:
        pub.put(encode(state))
        rows = await asyncio.to_thread(up.ps)
        if str(rows["turn"]["health"]).startswith("degraded"):
            break
        await asyncio.sleep(0.5)
    assert rows["turn"]["health"] == (
        "degraded: VehicleState on damn/sup/votes/turn/b1 (expects TurnVotes)"
    ), rows["turn"]
    assert rows["b1"]["health"] == "ok"
    r = await asyncio.to_thread(up.damn, "ps")
    assert "degraded: VehicleState" in r.stdout
    seq = reports.last().seq
    rep = await reports.wait(lambda r: r.seq > seq + 2, what="reports go on")
    assert statuses(rep) == {"b1": "valid", "b2": "valid"}
    reports.close()


async def test_a_second_signal_does_not_cut_the_shutdown_short(up: Up, tmp_path: Path) -> None:
    """Ctrl-C twice (or `timeout`, which signals the process and its group): the second
    signal arrives while `damn up` stops its processes; everything still stops."""
    run_dir = str(tmp_path / "run")
    r = await asyncio.to_thread(up.damn, "ps", "--json")
    rows = {row["name"]: row for row in json.loads(r.stdout)}
    b1, router = int(rows["b1"]["pid"]), int(rows["router"]["pid"])
    os.kill(up.proc.pid, signal.SIGINT)
    # The router stops last: with b1 gone and the router alive, the shutdown is under way.
    await wait_for(lambda: not alive(b1), 30, "b1 to be stopped")
    assert alive(router)
    os.kill(up.proc.pid, signal.SIGINT)
    assert await asyncio.to_thread(up.proc.wait, 60) == 0
    assert "stopping already" in up.log_path.read_text()
    assert "all processes stopped" in up.log_path.read_text()
    await wait_for(lambda: not processes_with(run_dir), 30, "every process to end")
    assert not alive(router)


async def test_crashing_process_is_restarted_by_policy(tmp_path: Path) -> None:
    from damn.deploy import load_deployment
    from damn.deploy.supervisor import Supervisor

    path = deployment(
        tmp_path,
        extra='[[process]]\nname = "crash"\nentry = "crash.py:Crash"\n'
        'restart = "on-failure"\nmax_restarts = 2\nbackoff_s = 0.1\n',
    )
    dep = load_deployment(path)
    sup = Supervisor(dep, log_dir=tmp_path / "logs", echo=None, root=tmp_path)
    await sup.start()
    try:
        child = sup.children["crash"]
        await wait_for(
            lambda: child.state == "failed", timeout=60, what="the crash loop to give up"
        )
        assert child.state == "failed"
        assert child.restarts == 2
        assert child.exit_code == 1
        assert "boom (on purpose)" in (tmp_path / "logs" / "crash.log").read_text()
        assert sup.children["b1"].state == "running"  # the others are unaffected
    finally:
        await sup.shutdown()
    assert all(c.pid is None for c in sup.children.values())


async def test_restart_count_starts_over_after_a_healthy_period(tmp_path: Path) -> None:
    """A process that crashes only after running a healthy while is restarted every time:
    the limit counts crashes since the last healthy period, not over all time."""
    from damn.deploy import load_deployment
    from damn.deploy.supervisor import Supervisor

    path = deployment(
        tmp_path,
        extra='[[process]]\nname = "crash"\nentry = "crash.py:Crash"\n'
        'restart = "on-failure"\nmax_restarts = 2\nbackoff_s = 0.1\nhealthy_s = 0.1\n',
    )
    sup = Supervisor(load_deployment(path), log_dir=tmp_path / "logs", echo=None, root=tmp_path)
    await sup.start()
    try:
        child = sup.children["crash"]
        await wait_for(lambda: child.restarts_total >= 4, timeout=60, what="four restarts")
        assert child.state in ("running", "restarting")  # never given up on
        assert any("restart count reset" in e for e in sup.events), sup.events
        rows = {row["name"]: row for row in sup.ps()}
        assert int(str(rows["crash"]["restarts"])) >= 4  # ps shows every restart
    finally:
        await sup.shutdown()


BEHAVIOR_SRC = """
from damn import TurnBehavior, bump

class Steer(TurnBehavior):
    def vote(self, inputs):
        return bump(self.space, {desired}, 0.03)
"""


async def test_reload_swaps_a_behavior_when_its_file_is_replaced(tmp_path: Path) -> None:
    from damn.deploy import load_deployment
    from damn.deploy.reload import watch_and_swap
    from damn.deploy.supervisor import Supervisor

    src_dir = tmp_path / "mine"
    src_dir.mkdir()
    (src_dir / "steer.py").write_text(BEHAVIOR_SRC.format(desired=0.05))
    (tmp_path / "deployments").mkdir()
    path = tmp_path / "deployments" / "r.toml"
    path.write_text(
        'name = "r"\nnamespace = "r"\n'
        '[[process]]\nname = "turn"\nentry = "damn.arbiter:ArbiterNode"\n'
        'params = { kind = "turn", rate_hz = 20 }\n'
        '[[process]]\nname = "steer"\nentry = "mine/steer.py:Steer"\nparams = { rate_hz = 20 }\n'
    )
    sup = Supervisor(load_deployment(path), log_dir=tmp_path / "logs", echo=None, root=tmp_path)
    await sup.start()
    watcher = asyncio.ensure_future(watch_and_swap(sup, interval=0.1))
    try:
        assert sup.bus is not None
        reports = Collector(sup.bus, "damn/r/report/turn", ArbiterReport)
        await reports.wait(
            lambda r: r.command is not None and abs(r.command - 0.05) < 2e-3, what="first version"
        )
        first_pid = sup.children["steer"].pid
        # An editor saving by replacing the file: write elsewhere, then rename over it.
        tmp_file = src_dir / ".steer.py.swp"
        tmp_file.write_text(BEHAVIOR_SRC.format(desired=-0.05))
        os.replace(tmp_file, src_dir / "steer.py")
        mark = reports.last().seq
        await reports.wait(
            lambda r: r.command is not None and abs(r.command + 0.05) < 2e-3, what="new version"
        )
        # The swap completes (old process retired) once the arbiter counted the new one.
        await wait_for(lambda: sup.children["steer"].pid != first_pid, what="swap done")
        during = [m for m in reports.messages if m.seq > mark]
        assert all(m.command is not None for m in during)  # no cycle without a command
        assert all(statuses(m).get("steer") == "valid" for m in during)  # nor without steer
        # A broken save leaves the running version in place.
        second_pid = sup.children["steer"].pid
        (src_dir / "steer.py").write_text("this is not python(\n")
        await wait_for(
            lambda: any("SyntaxError" in e for e in sup.events),
            timeout=30,
            what="the broken save's SyntaxError",
        )
        assert any("SyntaxError" in e for e in sup.events), sup.events
        assert sup.children["steer"].pid == second_pid
        seq = reports.last().seq
        rep = await reports.wait(lambda r: r.seq > seq + 3, what="reports go on")
        assert rep.command is not None
        assert abs(rep.command + 0.05) < 2e-3
        reports.close()
    finally:
        watcher.cancel()
        await sup.shutdown()


STEER_SRC = """
from damn import TurnBehavior, bump
from mine.helper import DESIRED

class Steer(TurnBehavior):
    def vote(self, inputs):
        return bump(self.space, DESIRED, 0.03)
"""


async def test_reload_swaps_only_what_changed_and_a_broken_save_starts_nothing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Issue #26: editing one module swapped every behavior of its folder, and a save
    with a syntax error of a module the supervisor had imported started a replacement."""
    from damn.deploy import load_deployment
    from damn.deploy.reload import watch_and_swap
    from damn.deploy.supervisor import Supervisor

    monkeypatch.syspath_prepend(str(tmp_path))  # the supervisor imports mine.* (cached)
    pkg = tmp_path / "mine"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "helper.py").write_text("DESIRED = 0.05\n")
    (pkg / "steer.py").write_text(STEER_SRC)
    (pkg / "other.py").write_text(BEHAVIOR_SRC.format(desired=0.0).replace("Steer", "Other"))
    (tmp_path / "deployments").mkdir()
    path = tmp_path / "deployments" / "r2.toml"
    path.write_text(
        'name = "r2"\nnamespace = "r2"\n'
        '[[process]]\nname = "turn"\nentry = "damn.arbiter:ArbiterNode"\n'
        'params = { kind = "turn", rate_hz = 20 }\n'
        '[[process]]\nname = "steer"\nentry = "mine.steer:Steer"\nparams = { rate_hz = 20 }\n'
        '[[process]]\nname = "other"\nentry = "mine.other:Other"\nparams = { rate_hz = 20 }\n'
    )
    sup = Supervisor(load_deployment(path), log_dir=tmp_path / "logs", echo=None, root=tmp_path)
    await sup.start()
    watcher = asyncio.ensure_future(watch_and_swap(sup, interval=0.1))
    spawned: list[str] = []
    spawn = sup.processes.spawn

    async def counting_spawn(child: Any, extra_env: dict[str, str] | None = None) -> Any:
        spawned.append(child.spec.name)
        return await spawn(child, extra_env)

    sup.processes.spawn = counting_spawn  # type: ignore[method-assign]
    try:
        assert sup.bus is not None
        reports = Collector(sup.bus, "damn/r2/report/turn", ArbiterReport)
        await reports.wait(
            lambda r: statuses(r) == {"steer": "valid", "other": "valid"}, what="both valid"
        )
        steer_pid, other_pid = sup.children["steer"].pid, sup.children["other"].pid
        # The helper steer imports changes: steer is swapped, other (same folder) stays.
        (pkg / "helper.py").write_text("DESIRED = -0.05\n")
        await wait_for(  # a checker process, then the replacement's start-up: slow under load
            lambda: any(e.startswith("steer reloaded") for e in sup.events),
            timeout=60,
            what="steer swapped",
        )
        assert sup.children["steer"].pid != steer_pid
        assert sup.children["other"].pid == other_pid, sup.events
        assert spawned == ["steer"], sup.events
        # A broken save: refused in the checker process; nothing starts, steer counts.
        mark = reports.last().seq
        steer_pid = sup.children["steer"].pid
        (pkg / "steer.py").write_text("this is not python(\n")
        await wait_for(
            lambda: any("reload refused" in e and "SyntaxError" in e for e in sup.events),
            timeout=30,
            what="the broken save refused",
        )
        assert spawned == ["steer"], sup.events  # no replacement was started
        assert sup.children["steer"].pid == steer_pid
        rep = await reports.wait(lambda r: r.seq > mark + 3, what="reports go on")
        during = [r for r in reports.messages if mark < r.seq <= rep.seq]
        assert all(statuses(r).get("steer") == "valid" for r in during)
        reports.close()
    finally:
        watcher.cancel()
        await sup.shutdown()


async def test_cancelled_swap_leaves_no_process_behind(tmp_path: Path) -> None:
    from damn.deploy import load_deployment
    from damn.deploy.supervisor import Supervisor

    sup = Supervisor(
        load_deployment(deployment(tmp_path)), log_dir=tmp_path / "logs", echo=None, root=tmp_path
    )
    await sup.start()
    try:
        swap = asyncio.ensure_future(
            sup.swap("b1", "crash.py:Silent", {}, timeout=60, replace_params=True)
        )
        await wait_for(lambda: bool(sup.processes.inflight), what="replacement started")
        (proc,) = sup.processes.inflight
        swap.cancel()
        await asyncio.gather(swap, return_exceptions=True)
        assert proc.returncode is not None
        assert not sup.processes.inflight
        assert not alive(proc.pid)
        assert sup.children["b1"].state == "running"  # the original stays
    finally:
        await sup.shutdown()


async def test_record_started_before_up_waits_for_it_and_nothing_recorded_fails(
    tmp_path: Path,
) -> None:
    """Issue #26: `damn record` before `damn up` recorded nothing and exited 0."""
    env = dict(os.environ, DAMN_RUN_DIR=str(tmp_path / "run"), PYTHONUNBUFFERED="1")
    env.pop("DAMN_ZENOH", None)
    out, err = tmp_path / "early.mcap", tmp_path / "record.err"
    args = ["record", "damn/sup/report/**", "--count", "5", "-o", str(out)]
    with err.open("wb") as err_file:
        rec = subprocess.Popen(  # noqa: ASYNC220  the test polls its sync handle
            [sys.executable, "-m", "damn", *args],
            env=env,
            cwd=ROOT,
            stdout=subprocess.DEVNULL,
            stderr=err_file,
            start_new_session=True,
        )
    try:
        await wait_for(
            lambda: b"waiting for namespace sup to come up" in err.read_bytes(),
            timeout=30,
            what="the recorder waits",
        )
        async with damn_up(deployment(tmp_path), tmp_path, "sup") as u:
            code = await asyncio.to_thread(rec.wait, 60)
            said = err.read_text()
            assert code == 0, said
            stats = json.loads(said.strip().splitlines()[-1])
            assert stats["messages"] == 5, said
            # Nothing on the key: a clear line and exit 1.
            r = await asyncio.to_thread(
                u.damn, "record", "damn/sup/nothing/**", "--duration", "0.5", "-o",
                str(tmp_path / "empty.mcap"),
            )  # fmt: skip
            assert r.returncode == 1, r.stderr
            assert "recorded nothing on damn/sup/nothing/**" in r.stderr
    finally:
        if rec.poll() is None:
            os.killpg(rec.pid, signal.SIGKILL)
            rec.wait()


MODES = """
[modes]
initial = "a"
[modes.table.a]
turn = { b1 = 1.0, b2 = 1.0 }
[modes.table.b]
turn = { b1 = 0.5 }
"""


async def test_runtime_commands_check_names_like_check_does(tmp_path: Path) -> None:
    """Issue #26: `damn weights set turn nosuch 0.7` exited 0 and nosuch stayed."""
    async with damn_up(deployment(tmp_path, MODES), tmp_path, "sup") as u:
        r = await asyncio.to_thread(u.damn, "weights", "set", "turn", "b3", "0.7")
        assert r.returncode == 2, r.stderr
        assert r.stderr.strip().endswith("did you mean 'b1'?") or "'b2'?" in r.stderr
        assert len(r.stderr.strip().splitlines()) == 1
        r = await asyncio.to_thread(u.damn, "weights", "set", "trun", "b1", "0.7")
        assert r.returncode == 2, r.stderr
        assert "unknown arbiter 'trun'" in r.stderr
        assert "did you mean 'turn'?" in r.stderr
        r = await asyncio.to_thread(u.damn, "mode", "set", "bb")
        assert r.returncode == 2, r.stderr
        assert "unknown mode 'bb'" in r.stderr
        r = await asyncio.to_thread(u.damn, "weights", "set", "turn", "b2", "0.7")
        assert r.returncode == 0, r.stderr
        r = await asyncio.to_thread(u.damn, "mode", "show")
        assert r.returncode == 0, r.stderr
        assert json.loads(r.stdout)["tables"]["turn"] == {"b1": 1.0, "b2": 0.7}
