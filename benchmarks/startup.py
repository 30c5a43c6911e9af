"""Start-up: ``damn up deployments/demo.toml`` -> the first actuator command, then ``damn down``.

Each repeat starts ``python -m damn up deployments/demo.toml --quiet --status-every 0``
as a subprocess (its own session, ``DAMN_RUN_DIR`` in a temporary directory, no
``DAMN_ZENOH``) with its hub on a port chosen here; a session on that hub (peer
mode, multicast scouting off, opened before ``damn up`` starts) subscribes to ``damn/demo/hw/vehicle/cmd``, the bridge's actuator output (the
simulator is the hardware), to ``damn/demo/cmd/drive``, the arbiter's output, and to
``damn/demo/clock``, the simulator's clock.
Times are from the moment ``damn up`` is spawned:

- ``run_file``: the supervisor has started every child and written its run file;
- ``first_clock``: the simulator's first clock tick (on simulated time every node
  waits for it before ``setup``);
- ``first_actuator``: the first actuator command (the bridge is up and follows the
  simulated clock; it commands a stop while it has no drive command);
- ``first_drive``: the arbiter's first DriveCommand (behaviors voted, the arbiter
  fused);
- ``first_moving``: the first actuator command with speed > 0 (the whole chain runs:
  simulator, behaviors, arbiter, bridge);
- ``down``: from ``damn down`` until the ``damn up`` process has exited (every child
  stopped and reaped by the supervisor).

Each repeat runs two variants one after the other: the deployment as written (one
process per node, the default) and ``damn up --group all`` (every node in one group
process, one Zenoh session). One second after the first moving command, the whole
deployment's memory is read from ``/proc``: the resident set (``VmRSS``) and the
proportional set (``Pss``, shared pages divided among the processes that map them)
of ``damn up`` and every process below it (routers, nodes, groups), summed.

Arrival times are taken in Zenoh's callback (it only appends to a list). The
deployment is a copy of the demo's with the hub on a port chosen here, and our
session (a peer retrying that endpoint every 50 ms) is opened before ``damn up`` is
spawned, so it is subscribed long before any node can publish. On any
failure the supervisor's process group and every child's group (children listed from
``/proc/<pid>/task/*/children``) are killed by pid, and the supervisor is reaped.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path
from typing import Any

from benchmarks import ROOT, Scale

DEPLOYMENT = Path("deployments") / "demo.toml"
REPEATS = {"full": 5, "quick": 1, "tiny": 1}
TIMEOUT_S = 60.0
VARIANTS: dict[str, list[str]] = {"processes": [], "one group": ["--group", "all"]}
"""``damn up`` arguments of each variant: one process per node, every node in one group."""
GROUP_TARGET_S = 1.5  # first moving command, median, the demo as one group (issue #16)
GROUP_TARGET_MB = 250.0  # the whole deployment's resident memory as one group
EVENTS = ("run_file", "first_clock", "first_actuator", "first_drive", "first_moving", "down")


def child_pids(pid: int) -> list[int]:
    """Direct children of ``pid`` (every thread's list)."""
    out: list[int] = []
    with contextlib.suppress(FileNotFoundError):
        for tid in os.listdir(f"/proc/{pid}/task"):
            with (
                contextlib.suppress(FileNotFoundError),
                open(f"/proc/{pid}/task/{tid}/children") as f,
            ):
                out += [int(x) for x in f.read().split()]
    return sorted(set(out))


def descendants(pid: int) -> list[int]:
    """``pid`` and every process below it."""
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        todo += child_pids(p)
    return out


def _kb(path: str, field: str) -> int:
    with (
        contextlib.suppress(FileNotFoundError, ProcessLookupError, PermissionError),
        open(path) as f,
    ):
        for line in f:
            if line.startswith(field):
                return int(line.split()[1])
    return 0


def memory_mb(pid: int) -> dict[str, float]:
    """Resident and proportional set of ``pid`` and its descendants, summed, in MB."""
    pids = descendants(pid)
    rss = sum(_kb(f"/proc/{p}/status", "VmRSS:") for p in pids)
    pss = sum(_kb(f"/proc/{p}/smaps_rollup", "Pss:") for p in pids)
    return {"rss_mb": rss / 1024, "pss_mb": pss / 1024, "processes": len(pids)}


def running(pid: int) -> bool:
    """Whether ``pid`` exists and is not a zombie."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            text = f.read()
    except (FileNotFoundError, ProcessLookupError):
        return False
    return text[text.rindex(")") + 2] != "Z"


def _killpg(pid: int, sig: int) -> None:
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(pid, sig)


class _Watch:
    """A Zenoh session on the deployment's hub, timestamping the actuator and arbiter."""

    def __init__(self, hub: str, ns: str) -> None:
        import zenoh

        from damn.settings import ZenohSettings
        from damn.topics import Topics
        from damn.transport.zenoh_session import make_config

        t = Topics(ns)
        self.session = zenoh.open(
            make_config(
                ZenohSettings(multicast_scouting=False, connect=[hub], connect_retry_s=0.05)
            )
        )
        self.act: list[tuple[float, bytes]] = []
        self.drive: list[float] = []
        self.clock: list[float] = []
        now = time.perf_counter
        self._subs = [
            self.session.declare_subscriber(
                t.hw("vehicle", "cmd"), lambda s: self.act.append((now(), s.payload.to_bytes()))
            ),
            self.session.declare_subscriber(t.cmd("drive"), lambda s: self.drive.append(now())),
            self.session.declare_subscriber(t.clock, lambda s: self.clock.append(now())),
        ]

    def close(self) -> None:
        for s in self._subs:
            with contextlib.suppress(Exception):
                s.undeclare()
        self.session.close()


def _with_hub_port(tmp: Path, port: int) -> Path:
    """The demo deployment with its hub on ``port`` (in ``tmp/deployments``; its entries
    are modules, found from the project root, the working directory)."""
    text = (ROOT / DEPLOYMENT).read_text()
    fixed = text.replace("port = 0 ", f"port = {port} ", 1)
    if fixed == text:
        raise RuntimeError(f"{DEPLOYMENT}: no 'port = 0' in [hub] to fix the hub's port")
    folder = tmp / "deployments"
    folder.mkdir(exist_ok=True)
    path = folder / DEPLOYMENT.name
    path.write_text(fixed)
    return path


def one_run(index: int, tmp: Path, logs: Path, args: list[str] | None = None) -> dict[str, Any]:
    from damn.deploy.supervisor import free_port
    from damn.messages import Codec, DriveCommand

    ns = tomllib.loads((ROOT / DEPLOYMENT).read_text())["namespace"]
    port = free_port()
    deployment = _with_hub_port(tmp, port)
    env = {k: v for k, v in os.environ.items() if k not in ("DAMN_ZENOH", "DAMN_NS")}
    env.update(DAMN_RUN_DIR=str(tmp / "run"), PYTHONUNBUFFERED="1", DAMN_LOG="WARNING")
    run_file = tmp / "run" / f"{ns}.json"
    child_logs = logs / f"startup-{index}"
    codec: Codec[DriveCommand] = Codec(DriveCommand)
    out: dict[str, Any] = {"index": index}
    watch: _Watch | None = None
    kids: list[int] = []
    with (logs / f"startup-{index}.log").open("wb") as log:
        # Our session first (a peer, retrying its hub): it sees the very first commands.
        watch = _Watch(f"tcp/127.0.0.1:{port}", ns)
        t0 = time.perf_counter()
        up = subprocess.Popen(
            [
                *(sys.executable, "-m", "damn", "up", str(deployment), "--quiet"),
                *("--status-every", "0", "--logs", str(child_logs), *(args or [])),
            ],
            cwd=ROOT,
            env=env,
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        try:
            end = t0 + TIMEOUT_S
            while not run_file.exists():
                if up.poll() is not None or time.perf_counter() > end:
                    raise RuntimeError(f"damn up wrote no run file (see {log.name})")
                time.sleep(0.005)
            out["run_file_s"] = time.perf_counter() - t0
            info: dict[str, Any] | None = None
            for _ in range(100):  # written in one go, but make sure it is read whole
                with contextlib.suppress(ValueError):
                    info = json.loads(run_file.read_text())
                    break
                time.sleep(0.01)
            if info is None:
                raise RuntimeError(f"unreadable run file {run_file}")
            if info["hub"] != f"tcp/127.0.0.1:{port}":
                raise RuntimeError(f"the hub is on {info['hub']}, not on port {port}")
            kids = child_pids(up.pid)
            moving = None
            seen = 0
            while moving is None:
                if up.poll() is not None:
                    raise RuntimeError(f"damn up exited with {up.returncode} (see {log.name})")
                if time.perf_counter() > end:
                    raise RuntimeError(f"no moving actuator command in {TIMEOUT_S:.0f} s")
                time.sleep(0.005)
                items = watch.act[seen:]
                seen += len(items)
                for t, data in items:
                    if codec.decode(data).speed > 0:
                        moving = t
                        break
            out["first_actuator_s"] = watch.act[0][0] - t0
            out["first_clock_s"] = watch.clock[0] - t0 if watch.clock else None
            out["first_drive_s"] = watch.drive[0] - t0 if watch.drive else None
            out["first_moving_s"] = moving - t0
            kids = sorted(set(kids) | set(child_pids(up.pid)))
            out["processes"] = len(kids)
            time.sleep(1.0)  # running, past the start-up transients
            out["memory"] = memory_mb(up.pid)
            watch.close()
            watch = None
            t1 = time.perf_counter()
            down = subprocess.run(
                [sys.executable, "-m", "damn", "--ns", ns, "down"],
                cwd=ROOT,
                env=env,
                capture_output=True,
                timeout=30,
            )
            if down.returncode != 0:
                raise RuntimeError(f"damn down failed: {down.stderr.decode(errors='replace')}")
            up.wait(timeout=30)
            out["down_s"] = time.perf_counter() - t1
            out["up_exit_code"] = up.returncode
            out["left_running"] = sum(1 for p in kids if running(p))
        finally:
            if watch is not None:
                watch.close()
            if up.poll() is None:
                _killpg(up.pid, signal.SIGTERM)
                with contextlib.suppress(subprocess.TimeoutExpired):
                    up.wait(timeout=15)
            _killpg(up.pid, signal.SIGKILL)
            for p in kids:
                if running(p):
                    _killpg(p, signal.SIGKILL)
            with contextlib.suppress(subprocess.TimeoutExpired):
                up.wait(timeout=10)
    return out


def _medians(runs: list[dict[str, Any]]) -> tuple[dict[str, float], dict[str, float]]:
    median: dict[str, float] = {}
    for ev in EVENTS:
        values = [r[f"{ev}_s"] for r in runs if r.get(f"{ev}_s") is not None]
        if values:
            median[ev] = statistics.median(values)
    memory = {
        k: statistics.median(r["memory"][k] for r in runs)
        for k in ("rss_mb", "pss_mb")
        if all("memory" in r for r in runs) and runs
    }
    return median, memory


def run(scale: Scale, out: Path) -> dict[str, Any]:
    logs = out / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    runs: dict[str, list[dict[str, Any]]] = {v: [] for v in VARIANTS}
    with tempfile.TemporaryDirectory(prefix="damn-startup-") as tmp:
        for i in range(REPEATS[scale.name]):
            for k, (variant, args) in enumerate(VARIANTS.items()):
                runs[variant].append(one_run(2 * i + k, Path(tmp), logs, args))
                time.sleep(0.5)  # let the ports and /proc settle between repeats
    variants: dict[str, Any] = {}
    for variant, rs in runs.items():
        median, memory = _medians(rs)
        variants[variant] = {"runs": rs, "median_s": median, "memory_mb": memory}
    group = variants["one group"]
    target = {
        "what": f"the demo as one group: first moving command <= {GROUP_TARGET_S} s median, "
        f"resident memory <= {GROUP_TARGET_MB:.0f} MB",
        "first_moving_s": group["median_s"].get("first_moving"),
        "rss_mb": group["memory_mb"].get("rss_mb"),
    }
    target["met"] = (
        target["first_moving_s"] is not None
        and target["rss_mb"] is not None
        and target["first_moving_s"] <= GROUP_TARGET_S
        and target["rss_mb"] <= GROUP_TARGET_MB
    )
    return {
        "deployment": str(DEPLOYMENT),
        "repeats": REPEATS[scale.name],
        "variants": variants,
        # the default (one process per node), as before
        "runs": variants["processes"]["runs"],
        "median_s": variants["processes"]["median_s"],
        "target": target,
    }


def markdown(result: dict[str, Any]) -> list[str]:
    lines = [
        f"## Start-up (`damn up {result['deployment']}` -> first actuator command)",
        "",
        "Seconds from spawning `damn up`; `first moving` is the first actuator command "
        "with speed > 0 (the whole chain runs); `down` is `damn down` until `damn up` exited; "
        "RSS and PSS (MB) are the whole deployment's, 1 s after the first moving command. "
        "`one group` is `damn up --group all` (every node in one process).",
        "",
        "| variant | run | processes | run file | first sim clock tick | first actuator cmd | "
        "first arbiter cmd | first moving | down | left running | RSS MB | PSS MB |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]

    def s(v: Any) -> str:
        return f"{v:.2f}" if isinstance(v, int | float) else "-"

    def mb(v: Any) -> str:
        return f"{v:.0f}" if isinstance(v, int | float) else "-"

    for variant, res in result.get("variants", {"processes": result}).items():
        for i, r in enumerate(res["runs"]):
            mem = r.get("memory", {})
            lines.append(
                f"| {variant} | {i + 1} | {r.get('processes', '-')} | {s(r.get('run_file_s'))} | "
                f"{s(r.get('first_clock_s'))} | {s(r.get('first_actuator_s'))} | "
                f"{s(r.get('first_drive_s'))} | {s(r.get('first_moving_s'))} | "
                f"{s(r.get('down_s'))} | {r.get('left_running', '-')} | "
                f"{mb(mem.get('rss_mb'))} | {mb(mem.get('pss_mb'))} |"
            )
        m, mm = res["median_s"], res.get("memory_mb", {})
        lines.append(
            f"| **{variant}** | median of {len(res['runs'])} | | {s(m.get('run_file'))} | "
            f"{s(m.get('first_clock'))} | {s(m.get('first_actuator'))} | "
            f"{s(m.get('first_drive'))} | **{s(m.get('first_moving'))}** | {s(m.get('down'))} | "
            f"| **{mb(mm.get('rss_mb'))}** | {mb(mm.get('pss_mb'))} |"
        )
    t = result.get("target")
    if t is not None:
        lines += [
            "",
            f"Target: {t['what']}: measured {s(t['first_moving_s'])} s, "
            f"{mb(t['rss_mb'])} MB -> **{'met' if t['met'] else 'missed'}**.",
        ]
    return [*lines, ""]
