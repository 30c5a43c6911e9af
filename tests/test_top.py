"""`damn top` against the running demo, driven in a pseudo-terminal; the screen is read
through a terminal emulator (pyte) and compared with what the bus and the supervisor say."""

from __future__ import annotations

import asyncio
import fcntl
import json
import os
import pty
import re
import select
import signal
import struct
import subprocess
import sys
import termios
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pyte
import pytest
from typer.testing import CliRunner

from damn.cli import app
from damn.messages import ArbiterReport, EStop, ModeState

from .harness import ROOT, Collector, Up, damn_up

pytestmark = [pytest.mark.integration, pytest.mark.timeout(300)]  # a whole demo starts

NS = "demo"
SMALL = Path(__file__).parent / "operator_small.toml"  # the demo, fewer behaviors: quicker up
ROWS, COLS = 60, 200


class Screen:
    """`damn top` on a pseudo-terminal of ROWS x COLS (python's pty; the child is started
    by subprocess, fork+exec with no Python in between, so this process's Zenoh session is
    never duplicated); what it writes is fed to a VT100 emulator."""

    def __init__(self, up: Up) -> None:
        self.screen = pyte.Screen(COLS, ROWS)
        self.stream = pyte.ByteStream(self.screen)
        self.master, slave = pty.openpty()
        fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", ROWS, COLS, 0, 0))
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "damn", "--ns", NS, "top", "--interval", "0.5"],
            env={**up.env, "TERM": "xterm-256color"},
            cwd=ROOT,
            stdin=slave,
            stdout=slave,
            stderr=slave,
            start_new_session=True,
        )
        os.close(slave)

    def text(self) -> str:
        return "\n".join(self.screen.display)

    def read(self) -> None:
        while select.select([self.master], [], [], 0.05)[0]:
            try:
                data = os.read(self.master, 65536)
            except OSError:  # EIO: the child closed the terminal
                return
            if not data:
                return
            self.stream.feed(data)

    def send(self, keys: bytes) -> None:
        os.write(self.master, keys)

    async def wait(self, cond: Callable[[str], object], timeout: float, what: str) -> str:
        loop = asyncio.get_running_loop()
        end = loop.time() + timeout
        while True:
            self.read()
            text = self.text()
            if cond(text):
                return text
            if self.proc.poll() is not None:
                raise AssertionError(f"damn top exited: {self.proc.returncode}\n{text}")
            if loop.time() > end:
                raise AssertionError(f"timed out waiting for {what}; screen:\n{text}")
            await asyncio.sleep(0.1)

    def close(self) -> None:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.wait(timeout=20)
        os.close(self.master)


def processes(text: str) -> dict[str, list[str]]:
    """The rows of the processes table: name -> [host, name, role, pid, state, up, restarts,
    in/s, out/s, health]."""
    out = {}
    for ln in text.splitlines():
        cells = [c.strip() for c in ln.split("│")]
        if len(cells) > 11 and cells[0] == "" and re.fullmatch(r"\d+|-", cells[4]):
            out[cells[2]] = cells[1:11]
    return out


def rows_of(text: str, title: str) -> dict[str, list[str]]:
    """The rows of the arbiter table titled ``title`` (the right-hand column of the screen,
    from the title's column on): behavior -> [name, weight, vote age, status, contribution]."""
    lines = text.splitlines()
    start = next(i for i, ln in enumerate(lines) if title in ln)
    col = lines[start].index(title)
    out: dict[str, list[str]] = {}
    for ln in lines[start + 1 :]:
        right = ln[col:]
        if re.match(r"arbiter \S+  ", right):  # the next arbiter's table
            break
        cells = [c.strip() for c in right.split("│")]
        if len(cells) >= 7 and cells[0] == "" and re.fullmatch(r"[a-z_]+", cells[1]):
            out[cells[1]] = cells[1:6]
    return out


async def supervisor_ps(up: Up) -> dict[str, dict[str, Any]]:
    """What `damn ps` shows, asked on this test's own session (the supervisor's ctl)."""
    replies = await up.transport.query(
        f"damn/{NS}/agent/localhost/ctl", json.dumps({"op": "ps"}).encode(), timeout=10
    )
    (reply,) = [json.loads(data) for _, data in replies]
    assert reply["ok"], reply
    return {row["name"]: row for row in reply["rows"]}


async def test_damn_top_shows_the_running_demo(tmp_path: Path) -> None:
    async with damn_up(SMALL, tmp_path, NS, "--quiet") as up:
        assert up.bus is not None
        reports = Collector(up.bus, f"damn/{NS}/report/turn", ArbiterReport)
        modes = Collector(up.bus, f"damn/{NS}/mode", ModeState)
        top = Screen(up)
        try:
            await reports.wait(lambda r: r.status == "ok", timeout=120, what="a turn command")
            ps = await supervisor_ps(up)  # the supervisor's view: every process, running
            names = sorted(ps)
            text = await top.wait(
                lambda t: (
                    all(f" {n} " in t for n in names)
                    and "arbiter turn" in t
                    and "arbiter speed" in t
                ),
                60,
                "every process and both arbiters",
            )
            # processes: the supervisor's pids and states
            for n, (_, _name, role, pid, state, *_rest) in processes(text).items():
                assert (pid, state, role) == (str(ps[n]["pid"]), "running", ps[n]["role"]), n
            # the turn arbiter: the behaviors of a report it sent, with weight and status
            turn = rows_of(text, "arbiter turn")
            recent = reports.messages[-200:]
            assert any({b.name for b in r.behaviors} == set(turn) for r in recent), (
                sorted(turn),
                len(recent),
                {tuple(sorted(b.name for b in r.behaviors)) for r in recent},
            )
            for _, weight, age, status, share in turn.values():
                assert status in ("valid", "unknown", "zero_weight", "stale", "pose", "future")
                assert re.fullmatch(r"-?\d+\.\d\ds", age)
                assert float(weight) >= 0
                if status == "valid" and share != "-":
                    assert -1.0 <= float(share) <= 1.0
            mode = re.search(r"mode (\S+) \(table v", text)
            assert mode, text[:300]
            assert mode.group(1) in {m.mode for m in modes.messages}, text[:300]
            assert "e-stop released" in text
            assert re.search(r"│\s*bridge\s*│\s*(driving|idle|watchdog_stop)", text)

            # an e-stop: the header and the bridges' gates show it
            up.bus.publisher(f"damn/{NS}/estop", EStop).publish(
                EStop(engaged=True, source="test", stamp_ns=time.time_ns(), reason="test_top")
            )
            text = await top.wait(
                lambda t: (
                    "ENGAGED by" in t and re.search(r"│\s*bridge\s*│\s*estop\s*│\s*LATCHED", t)
                ),
                60,
                "the e-stop on the screen",
            )
            assert "test_top" in text
            top.send(b"q")
            loop = asyncio.get_running_loop()
            end = loop.time() + 30
            while top.proc.poll() is None:  # it quits on q
                assert loop.time() < end, "damn top did not quit on q"
                top.read()
                await asyncio.sleep(0.05)
        finally:
            top.close()
            reports.close()
            modes.close()
        assert top.proc.returncode == 0


def test_a_bad_interval_is_one_line_naming_it() -> None:
    r = CliRunner().invoke(app, ["top", "--interval", "0"])  # refused before any session opens
    assert r.exit_code == 2
    assert r.stderr.strip().splitlines() == ["error: --interval must be > 0 s, got 0.0"]
