"""The `damn` command as a user runs it: version, figure3, pub -> echo, nodes."""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from .harness import open_cluster

ROOT = Path(__file__).resolve().parent.parent

pytestmark = pytest.mark.integration  # every test runs `damn` as a child process


def damn(*args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "damn", *args],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=timeout,
    )


def test_version_and_help() -> None:
    r = damn("version")
    assert r.returncode == 0
    assert "damn 0.1.0 (wire schema v1)" in r.stdout
    r = damn("--help")
    assert r.returncode == 0
    for cmd in ("demo", "figure3", "echo", "pub", "nodes", "up", "swap", "record"):
        assert cmd in r.stdout


def test_figure3_json_and_png(tmp_path: Path) -> None:
    png = tmp_path / "fig3.png"
    r = damn("figure3", "--json", "--out", str(png))
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert d["weighted_sum_peak"] == pytest.approx(0.035, abs=1e-12)
    assert round(d["interpolated_peak"], 4) == 0.0330
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    r = damn("figure3", "--bins", "101", "--json")
    d = json.loads(r.stdout)
    assert d["weighted_sum_peak"] == pytest.approx(0.0325, abs=1e-12)
    assert d["interpolated_peak"] == pytest.approx(0.0330, abs=5e-4)
    r = damn("figure3", "--bins", "1")
    assert r.returncode == 2
    assert "error:" in r.stderr
    assert "Traceback" not in r.stderr


def test_bad_connection_options_are_refused() -> None:
    r = damn("--connect", "nonsense", "nodes")
    assert r.returncode == 2
    assert "must look like tcp/127.0.0.1:7447" in r.stderr


async def test_pub_reaches_echo_and_nodes_lists_processes(port: int, tmp_path: Path) -> None:
    async with open_cluster(port, tmp_path, ns="cli") as c:
        conn = ["--connect", f"tcp/127.0.0.1:{port}", "--no-multicast", "--ns", "cli"]
        echo = c.spawn("echo", ["-m", "damn", *conn, "echo", "damn/cli/cmd/**", "--count", "1"])
        msg = {"type": "TurnCommand", "source": "me", "seq": 7, "stamp_ns": 1, "curvature": 0.25}
        pub = ["pub", "damn/cli/cmd/turn", json.dumps(msg), "--repeat", "20", "--rate", "20"]
        # Publish until echo has one and exits: its subscription may come up after a `pub`.
        deadline = time.monotonic() + 60
        while echo.proc.poll() is None:
            assert time.monotonic() < deadline, "echo never received a message"
            r = await asyncio.to_thread(damn, *conn, *pub)
            assert r.returncode == 0, r.stderr
        assert echo.proc.returncode == 0, echo.output()
        line = json.loads(echo.output().strip().splitlines()[-1])
        assert line["key"] == "damn/cli/cmd/turn"
        assert line["curvature"] == 0.25
        assert line["seq"] == 7
        # A bad message is refused before anything is sent.
        r = await asyncio.to_thread(
            damn, *conn, "pub", "damn/cli/cmd/turn", '{"type": "TurnCommand"}'
        )
        assert r.returncode == 2
        assert "refused" in r.stderr
        # `damn nodes` lists live processes with their pid.
        b = c.node("behaviors.scripted:Bump", "listed")
        for _ in range(20):
            r = await asyncio.to_thread(damn, *conn, "nodes", "--json")
            rows = json.loads(r.stdout) if r.returncode == 0 else []
            if any(row["name"] == "listed" and row["pid"] == b.proc.pid for row in rows):
                break
            await asyncio.sleep(0.2)
        assert any(row["name"] == "listed" and row["role"] == "behavior" for row in rows), rows


def one_line_error(r: subprocess.CompletedProcess[str], *needles: str, code: int = 2) -> None:
    """Exit ``code`` with one line on stderr that names what was wrong, and no traceback."""
    lines = [line for line in r.stderr.splitlines() if line.strip()]
    assert r.returncode == code, (r.returncode, r.stderr)
    assert "Traceback" not in r.stderr, r.stderr
    assert len(lines) == 1, r.stderr
    for needle in needles:
        assert needle in lines[0], lines[0]


def test_bad_input_gets_one_line_naming_it(tmp_path: Path, port: int) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_bytes(b'name = "x"\n\xff\xfe\n')
    one_line_error(damn("check", str(bad)), "not UTF-8")
    one_line_error(damn("--connect", "nonsense", "nodes"), "--connect", "must look like")
    conn = ["--mode", "client", "--connect", f"tcp/127.0.0.1:{port}", "--no-multicast"]
    for cmd in (
        ["nodes"],
        ["echo", "damn/x/**"],
        ["pub", "x/y", '{"type": "ClockTick", "stamp_ns": 1}'],
    ):
        one_line_error(damn(*conn, *cmd, timeout=60), "cannot open a Zenoh session")
    tick = '{"type": "ClockTick", "stamp_ns": 1}'
    off = ["--no-multicast", "--ns", "cli"]
    one_line_error(damn(*off, "pub", "--repeat", "3", "--rate", "0", "x", tick), "--rate")
    one_line_error(damn(*off, "pub", "--repeat", "-1", "x", tick), "--repeat")
    one_line_error(damn(*off, "pub", "--delay", "-1", "x", tick), "--delay")
    for key in ("", "a//b", "a?b", "damn/cli/*", "damn/cli/a b"):
        one_line_error(damn(*off, "pub", key, tick), "must be concrete")
    r = damn("run", "behaviors.scripted:Bump", "--name", "b", "--param", "rate_hz=fast")
    one_line_error(r, "rate_hz", "valid number", "'fast'")


def test_check_refuses_a_lax_bool_and_a_weight_for_no_process(tmp_path: Path) -> None:
    (tmp_path / "deployments").mkdir()
    path = tmp_path / "deployments" / "d.toml"
    base = (
        'name = "d"\nnamespace = "d"\n{extra}'
        '[[process]]\nname = "turn"\nentry = "damn.arbiters:ArbiterNode"\n'
        "params = {{ turn = {{ weights = {{ b1 = 1.0, {weight} = 0.5 }} }} }}\n"
        '[[process]]\nname = "b1"\nentry = "behaviors.scripted:Bump"\n'
    )
    path.write_text(base.format(extra='sim_time = "yes"\n', weight="b1x"))
    r = damn("check", str(path))
    assert r.returncode == 2, r.stderr
    assert "sim_time" in r.stderr, r.stderr
    path.write_text(base.format(extra="", weight="b1x"))
    r = damn("check", str(path))
    assert r.returncode == 2, r.stderr
    assert "weights name ['b1x']" in r.stderr, r.stderr
    path.write_text(base.format(extra="", weight="turn"))  # named, if not voting: allowed
    assert damn("check", str(path)).returncode == 0


async def test_pub_without_the_prefix_is_in_the_namespace(port: int, tmp_path: Path) -> None:
    async with open_cluster(port, tmp_path, ns="rover1") as c:
        assert c.bus is not None
        from damn.messages import EStop

        from .harness import Collector

        got = Collector(c.bus, "damn/rover1/estop", EStop)
        conn = ["--connect", f"tcp/127.0.0.1:{port}", "--no-multicast", "--ns", "rover1"]
        msg = '{"type": "EStop", "engaged": true, "source": "op", "stamp_ns": 1}'
        r = await asyncio.to_thread(damn, *conn, "pub", "estop", msg, "--repeat", "5")
        assert r.returncode == 0, r.stderr
        assert "on damn/rover1/estop" in r.stderr, r.stderr
        await got.wait(lambda m: m.engaged, what="the e-stop in namespace rover1")
        got.close()


def test_pub_refuses_a_type_its_key_does_not_carry() -> None:
    """Issue #26: a ModeEvent published on estop sent both bridges degraded."""
    r = damn("--ns", "t26", "pub", "estop", '{"type": "ModeEvent", "event": "x"}')
    assert r.returncode == 2, r.stderr
    assert r.stderr.strip() == "error: key damn/t26/estop carries EStop, not 'ModeEvent'"
    r = damn("--ns", "t26", "pub", "votes/turn/b", '{"type": "EStop", "engaged": true}')
    assert r.returncode == 2
    assert "carries Votes, TurnVotes" in r.stderr
