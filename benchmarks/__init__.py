"""The damn benchmark suite: ``python -m benchmarks [--quick] [--out DIR]``.

Sections (each a module with ``run(scale, out) -> dict``):

- :mod:`benchmarks.bus_hop`: one bus hop, typed damn vs raw zenoh-python, two processes;
- :mod:`benchmarks.fusion_cost`: fusion and full arbiter-cycle cost, in-process;
- :mod:`benchmarks.regard_cost`: the field-of-regard arbiter's cycle, in-process;
- :mod:`benchmarks.path_cost`: the path arbiter's cycle, in-process;
- :mod:`benchmarks.behavior_cost`: one vote of the demo's avoid behavior, in-process;
- :mod:`benchmarks.arbiter_capacity`: votes/s an arbiter process ingests at 100 Hz;
- :mod:`benchmarks.chain`: vote-to-actuator latency, N behavior processes -> drive
  arbiter -> bridge -> actuator;
- :mod:`benchmarks.startup`: ``damn up deployments/demo.toml`` -> first actuator command;
- :mod:`benchmarks.peers` (opt-in, ``make bench-peers``): the chain on ROS 2 vs damn.

This package module holds what the sections share: the scales (full, quick, tiny),
loopback ports, child processes (spawned, never forked; killed by pid and reaped),
latency statistics and /proc CPU accounting. It imports neither zenoh nor damn, so
the child entry points (``python -m benchmarks.bus_hop ...``) start light.
"""

from __future__ import annotations

import contextlib
import json
import os
import platform
import select
import signal
import socket
import statistics
import subprocess
import sys
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
CLK_TCK = os.sysconf("SC_CLK_TCK")


@dataclass(frozen=True)
class Scale:
    """How much work each section does; ``full`` is the default run."""

    name: str
    rtt_n: int  # measured round trips per message type
    rtt_warmup: int
    rtt_repeats: int  # raw/typed pairs, interleaved; rtt_n is split among them
    tp_msgs: int  # messages per throughput phase
    fusion_target_s: float  # wall time of one timing repeat
    fusion_repeats: int
    capacity_window_s: float  # measurement window of one arbiter-capacity run
    capacity_generators: tuple[int, ...]  # load-generator processes per unpinned run
    capacity_pinned: bool  # also run arbiter-on-CPU-0, generators-on-CPU-1
    raw_channel: bool  # also run the FifoChannel raw variant of the round trip
    profile: bool  # profile the arbiter if the capacity target is missed


SCALES: dict[str, Scale] = {
    "full": Scale("full", 2000, 300, 5, 500_000, 0.02, 7, 4.0, (1, 2), True, True, True),
    "quick": Scale("quick", 300, 100, 3, 50_000, 0.005, 5, 1.5, (1,), False, True, False),
    "tiny": Scale("tiny", 30, 10, 1, 2_000, 0.0005, 2, 0.6, (1,), False, False, False),
}


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def pin_self(cpu: int | None) -> None:
    """Pin this process to one CPU before any thread starts (threads inherit it)."""
    if cpu is not None:
        os.sched_setaffinity(0, {cpu})


def pin_tree(pid: int, cpus: set[int]) -> None:
    """Pin every thread of a running process (threads it starts later inherit it)."""
    with contextlib.suppress(FileNotFoundError):
        for tid in os.listdir(f"/proc/{pid}/task"):
            with contextlib.suppress(ProcessLookupError, FileNotFoundError):
                os.sched_setaffinity(int(tid), cpus)


def latency_stats(samples_ns: Sequence[int]) -> dict[str, float]:
    """p50/p90/p99/max/mean of round-trip samples, in microseconds."""
    if not samples_ns:
        raise ValueError("no samples")
    s = sorted(samples_ns)
    n = len(s)

    def pct(p: float) -> float:
        return s[min(n - 1, round(p / 100 * (n - 1)))] / 1e3

    return {
        "n": n,
        "p50_us": pct(50),
        "p90_us": pct(90),
        "p99_us": pct(99),
        "max_us": s[-1] / 1e3,
        "mean_us": statistics.fmean(s) / 1e3,
    }


# --------------------------------------------------------------------------- processes


class Children:
    """Child processes of one benchmark: spawned (fork+exec, no preexec Python),
    each in its own session; :meth:`close` kills the survivors by pid and reaps all."""

    def __init__(self, log_dir: Path) -> None:
        self.log_dir = log_dir
        self.procs: list[subprocess.Popen[bytes]] = []
        log_dir.mkdir(parents=True, exist_ok=True)

    def spawn(
        self,
        name: str,
        args: Sequence[str],
        *,
        env: dict[str, str] | None = None,
        stdin_pipe: bool = False,
        program: Sequence[str] | None = None,
        base_env: dict[str, str] | None = None,
    ) -> subprocess.Popen[bytes]:
        """Start ``PROGRAM ARGS`` (by default this Python, with the repository on its
        path); stdout is piped (results), stderr goes to ``<name>.log``. ``base_env``
        replaces this process's environment (used as given); ``env`` is added on top."""
        if base_env is None:
            full_env = dict(os.environ)
            full_env["PYTHONUNBUFFERED"] = "1"
            full_env["PYTHONPATH"] = os.pathsep.join(
                p for p in (str(ROOT), full_env.get("PYTHONPATH", "")) if p
            )
        else:
            full_env = dict(base_env)
        if env:
            full_env.update(env)
        argv = [*((sys.executable,) if program is None else program), *args]
        with (self.log_dir / f"{name}.log").open("wb") as err:
            proc = subprocess.Popen(
                argv,
                cwd=ROOT,
                env=full_env,
                stdin=subprocess.PIPE if stdin_pipe else subprocess.DEVNULL,
                stdout=subprocess.PIPE,
                stderr=err,
                start_new_session=True,
            )
        self.procs.append(proc)
        return proc

    def result(self, proc: subprocess.Popen[bytes], timeout: float) -> Any:
        """Wait for ``proc`` to end and parse the JSON on the last line of its stdout.

        A piped stdin is closed first: children that run until stdin closes then finish.
        """
        if proc.stdin is not None:
            with contextlib.suppress(OSError):
                proc.stdin.close()
            proc.stdin = None
        try:
            out, _ = proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.kill(proc)
            raise RuntimeError(f"child {proc.args!r} timed out after {timeout} s") from None
        lines = [ln for ln in out.decode(errors="replace").splitlines() if ln.strip()]
        if proc.returncode != 0 or not lines:
            raise RuntimeError(
                f"child {proc.args!r} failed (exit {proc.returncode}); see {self.log_dir}"
            )
        return json.loads(lines[-1])

    def wait_ready(self, proc: subprocess.Popen[bytes], timeout: float = 20.0) -> None:
        """Wait for the child's ``ready`` line on stdout (killed if it does not come)."""
        assert proc.stdout is not None
        ready, _, _ = select.select([proc.stdout], [], [], timeout)
        line = proc.stdout.readline() if ready else b""
        if line.strip() != b"ready":
            self.kill(proc)
            raise RuntimeError(f"{proc.args!r} did not get ready (see {self.log_dir})")

    def stop(self, proc: subprocess.Popen[bytes], timeout: float = 5.0) -> None:
        """Stop politely (close its stdin if piped, else SIGTERM), then SIGKILL; reap."""
        if proc.stdin is not None and not proc.stdin.closed:
            with contextlib.suppress(OSError):
                proc.stdin.close()
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(timeout=timeout)
        if proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(proc.pid, signal.SIGTERM)
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(timeout=timeout)
        self.kill(proc)

    def kill(self, proc: subprocess.Popen[bytes]) -> None:
        if proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(proc.pid, signal.SIGKILL)
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(timeout=10)

    def close(self) -> None:
        for proc in self.procs:
            self.kill(proc)
            for stream in (proc.stdin, proc.stdout):
                if stream is not None:
                    with contextlib.suppress(OSError):
                        stream.close()
        self.procs.clear()


@contextlib.contextmanager
def children(log_dir: Path) -> Iterator[Children]:
    kids = Children(log_dir)
    try:
        yield kids
    finally:
        kids.close()


def emit(result: Any) -> None:
    """A child's result: one JSON line on stdout."""
    sys.stdout.write(json.dumps(result) + "\n")
    sys.stdout.flush()


# --------------------------------------------------------------------------- /proc


def _stat_fields(path: str) -> list[str]:
    with open(path) as f:
        text = f.read()
    return text[text.rindex(")") + 2 :].split()  # fields from #3 (state) on


def cpu_seconds(pid: int) -> float:
    """CPU time of a process (its live threads), in seconds, to the nanosecond: the sum of
    each thread's ``schedstat`` run time. ``stat``'s user + system time counts in clock
    ticks (10 ms): a quiet process measured over a one-second window read 0.0 (used
    where ``schedstat`` is missing)."""
    try:
        total = 0
        for tid in os.listdir(f"/proc/{pid}/task"):
            with (
                contextlib.suppress(FileNotFoundError),  # a thread that just ended
                open(f"/proc/{pid}/task/{tid}/schedstat") as sched,
            ):
                total += int(sched.read().split()[0])
        return total / 1e9
    except (FileNotFoundError, IndexError, ValueError):
        f = _stat_fields(f"/proc/{pid}/stat")
        return (int(f[11]) + int(f[12])) / CLK_TCK


def thread_cpu(pid: int) -> dict[str, float]:
    """CPU seconds per thread name (same names summed; the main thread is ``main``).

    Threads that Rust starts without a name inherit the process name (``python``).
    """
    out: dict[str, float] = {}
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            with open(f"/proc/{pid}/task/{tid}/comm") as f:
                name = "main" if int(tid) == pid else f.read().strip()
            fields = _stat_fields(f"/proc/{pid}/task/{tid}/stat")
        except (FileNotFoundError, ProcessLookupError):
            continue
        out[name] = out.get(name, 0.0) + (int(fields[11]) + int(fields[12])) / CLK_TCK
    return out


def machine() -> dict[str, Any]:
    """What this ran on."""
    model = ""
    with contextlib.suppress(OSError), open("/proc/cpuinfo") as f:
        for line in f:
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    mem_gb = 0.0
    with contextlib.suppress(OSError), open("/proc/meminfo") as f:
        for line in f:
            if line.startswith("MemTotal"):
                mem_gb = int(line.split()[1]) / 1024 / 1024
                break
    versions: dict[str, str] = {}
    from importlib import metadata

    for pkg in ("eclipse-zenoh", "msgspec", "numpy", "uvloop"):
        with contextlib.suppress(metadata.PackageNotFoundError):
            versions[pkg] = metadata.version(pkg)
    return {
        "cpus": os.cpu_count() or 0,
        "cpu_model": model,
        "mem_gb": round(mem_gb, 1),
        "kernel": platform.release(),
        "python": platform.python_version(),
        "versions": versions,
    }
