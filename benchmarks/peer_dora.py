"""The chain on dora-rs: Python nodes in a dataflow, and their orchestration.

What a dora developer would write for the same system: one Python node per process
of damn's chain, wired in a dataflow descriptor (generated per (N, mode), below), with
the application logic of :mod:`benchmarks.peer_common` (so only the runtime and the
middleware differ from damn's chain):

- every message is the damn wire message (msgspec, float32 vote arrays) sent as raw
  bytes (dora carries them as an Arrow ``UInt8Array``); one output per behavior, one
  arbiter input per behavior (as damn's keys);
- dora defaults: input queues of 10 (drop oldest), ``dora/timer/millis/...`` inputs
  for the fixed rates. The probe checks its random change instants on a 1 ms timer
  and the on-arrival arbiter its 2 ms deferral on another: ``node.next(timeout=...)``
  would be the natural way, but a timed-out ``next()`` can block for good in
  dora-rs (dora-rs/dora#1057; we saw whole dataflows stall with it). On-arrival mode
  cycles on the vote input, at most every 2 ms, with a 50 Hz fallback timer.

``dora run`` (the daemon in isolation, no coordinator) runs inside a private network
namespace with only loopback. A dataflow's set of nodes is fixed, so one run is one
(N, mode): the behaviors start with it, unlike the ROS 2 and damn chains, which add
behaviors as N grows and restart only the arbiter; measurement starts after the same
settling rule (fused commands of two levels seen).

Child roles (in ``.venv-peers-dora``, started by ``dora run``): ``python -m
benchmarks.peer_dora {behavior,arbiter,bridge,recorder} ...``.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import threading
import time
from pathlib import Path
from typing import Any

from benchmarks import ROOT, Children
from benchmarks.chain import (
    ARBITER_RATE_HZ,
    BRIDGE_RATE_HZ,
    PROBE,
    SPEED_BEHAVIOR,
    arbiter_on_arrival,
    background_desired,
    background_names,
)
from benchmarks.peer_common import (
    VOTE_RATE_HZ,
    ArbiterLogic,
    BridgeLogic,
    Feed,
    ProbeSchedule,
    RecorderLogic,
    VoteSender,
    measure_window,
    peer_env,
    run_role,
)

DORA_VENV = ROOT / ".venv-peers-dora"
FEED_ENV = "DAMN_PEER_FEED"  # the recorder's output file
PIDS_ENV = "DAMN_PEER_PIDS"  # every node appends "<group> <pid>" here


# --------------------------------------------------------------------------- dora nodes


def _value(event: dict[str, Any]) -> bytes:
    return bytes(event["value"].to_numpy().tobytes())


def _start(group: str) -> Any:
    from dora import Node

    node = Node()
    path = os.environ.get(PIDS_ENV)
    if path:
        with open(path, "a") as f:
            f.write(f"{group} {os.getpid()}\n")
    return node


def _inputs(node: Any) -> Any:
    """Yield (input id, event) until STOP or the end of the stream."""
    while True:
        ev = node.next()
        if ev is None or ev["type"] == "STOP":
            return
        if ev["type"] == "INPUT":
            yield ev["id"], ev


def dora_behavior(name: str, kind: str, desired: float, seed: int) -> None:
    """A turn behavior (``probe`` or ``bump``) or the fixed speed behavior."""
    node = _start("behaviors")
    sender = VoteSender(name)
    if kind == "probe":  # the random change instants, checked on a 1 ms timer
        probe = ProbeSchedule(sender, seed)
        due = time.monotonic() + probe.interval()
        for _id, _ev in _inputs(node):
            if time.monotonic() >= due:
                node.send_output("votes", probe.next_vote())
                due = time.monotonic() + probe.interval()
        return
    shape = sender.bump(desired) if kind == "bump" else None
    for _id, _ev in _inputs(node):  # the tick timer
        node.send_output("votes", sender.speed() if shape is None else sender.turn(shape))


def dora_arbiter(n: int, mode: str) -> None:
    node = _start("arbiter")
    logic = ArbiterLogic(n, mode)
    sources = {input_id("turn", s): (0, s) for s in logic.sources[0]} | {
        input_id("speed", s): (1, s) for s in logic.sources[1]
    }
    deferred: float | None = None  # monotonic time of a deferred on-arrival cycle

    def cycle() -> None:
        for out, data in logic.cycle():
            node.send_output(out, data)

    # No node.next(timeout=...): in dora-rs a timed-out next() can block for good
    # (dora-rs/dora#1057). A deferred cycle waits for the 1 ms "defer" timer instead.
    for input_name, ev in _inputs(node):
        if input_name == "tick":
            if logic.tick_due():
                cycle()
        elif input_name != "defer":
            core, source = sources[input_name]
            delay = logic.offer(core, source, _value(ev))
            if delay == 0.0:
                deferred = None
                cycle()
            elif delay is not None and deferred is None:
                deferred = time.monotonic() + delay
        if deferred is not None and time.monotonic() >= deferred:
            deferred = None
            cycle()


def dora_bridge(mode: str) -> None:
    node = _start("bridge")
    logic = BridgeLogic(mode)
    for input_name, ev in _inputs(node):
        if input_name == "drive":
            now = logic.on_drive(_value(ev))
            if now is not None:
                node.send_output("cmd", now)
        else:  # the control cycle's timer
            node.send_output("cmd", logic.cycle())


def dora_recorder() -> None:
    node = _start("recorder")
    logic = RecorderLogic()
    with open(os.environ[FEED_ENV], "a") as out:
        for input_name, ev in _inputs(node):
            if input_name == "flush":
                out.flush()
            elif input_name == "probe":
                out.write(logic.probe(_value(ev)))
            else:
                out.write(logic.command("a" if input_name == "act" else "d", _value(ev)))


def child_main(argv: list[str] | None = None) -> None:
    run_role(
        "python -m benchmarks.peer_dora",
        argv,
        dora_behavior,
        dora_arbiter,
        dora_bridge,
        dora_recorder,
    )


# --------------------------------------------------------------------------- the dataflow


def input_id(arbiter: str, source: str) -> str:
    return f"{arbiter}_{source}"


def millis(rate_hz: float) -> str:
    return f"dora/timer/millis/{round(1000 / rate_hz)}"


def dataflow(n: int, mode: str, python: str) -> dict[str, Any]:
    """The descriptor of the chain with ``n`` turn behaviors (YAML is a superset of JSON)."""

    def node(node_id: str, args: list[str], inputs: dict[str, str], outputs: list[str]) -> Any:
        spec: dict[str, Any] = {
            "id": node_id,
            "path": python,
            "args": " ".join(["-m", "benchmarks.peer_dora", *args]),
        }
        if inputs:
            spec["inputs"] = inputs
        if outputs:
            spec["outputs"] = outputs
        return spec

    tick = {"tick": millis(VOTE_RATE_HZ)}
    probe_args = ["behavior", "--name", PROBE, "--kind", "probe", "--seed", "1"]
    speed_args = ["behavior", "--name", SPEED_BEHAVIOR, "--kind", "speed"]
    nodes = [
        node(PROBE, probe_args, {"tick": "dora/timer/millis/1"}, ["votes"]),  # change instants
        node(SPEED_BEHAVIOR, speed_args, tick, ["votes"]),
    ]
    for i, name in enumerate(background_names(n), start=1):
        desired = str(background_desired(i))
        nodes.append(
            node(name, ["behavior", "--name", name, "--desired", desired], tick, ["votes"])
        )
    arbiter_inputs = {input_id("turn", s): f"{s}/votes" for s in [PROBE, *background_names(n)]}
    arbiter_inputs[input_id("speed", SPEED_BEHAVIOR)] = f"{SPEED_BEHAVIOR}/votes"
    arbiter_inputs["tick"] = millis(ARBITER_RATE_HZ)
    if arbiter_on_arrival(mode):
        arbiter_inputs["defer"] = "dora/timer/millis/1"  # the 2 ms deferral's clock
    recorder_inputs = {
        "act": "bridge/cmd",
        "drive": "drive/drive",
        "probe": f"{PROBE}/votes",
        "flush": "dora/timer/millis/10",
    }
    bridge_inputs = {"drive": "drive/drive", "tick": millis(BRIDGE_RATE_HZ)}
    arbiter_args = ["arbiter", "--n", str(n), "--mode", mode]
    nodes += [
        node("drive", arbiter_args, arbiter_inputs, list(ArbiterLogic.OUTPUTS)),
        node("bridge", ["bridge", "--mode", mode], bridge_inputs, ["cmd"]),
        node("recorder", ["recorder"], recorder_inputs, []),
    ]
    return {"nodes": nodes}


# --------------------------------------------------------------------------- orchestration


class DoraChain:
    """One ``dora run`` per (N, mode), in a network namespace, and the recorder's feed."""

    def __init__(self, kids: Children, netns: Any) -> None:
        self.kids = kids
        self.netns = netns
        self.python = str(DORA_VENV / "bin" / "python")
        self.dora = str(DORA_VENV / "bin" / "dora")

    def measure(self, n: int, mode: str, window_s: float) -> dict[str, Any]:
        tag = f"dora-{n}-{mode}"
        # Absolute: dora runs each node in the descriptor's directory.
        files = {k: (self.kids.log_dir / f"{tag}.{k}").resolve() for k in ("yml", "feed", "pids")}
        for p in files.values():
            p.unlink(missing_ok=True)
        files["yml"].write_text(json.dumps(dataflow(n, mode, self.python), indent=1))
        files["feed"].touch()
        env = peer_env(
            ("DORA_",),
            **{FEED_ENV: str(files["feed"]), PIDS_ENV: str(files["pids"])},
            VIRTUAL_ENV=str(DORA_VENV),
            PATH=f"{DORA_VENV / 'bin'}{os.pathsep}{os.environ.get('PATH', '')}",
        )
        argv = self.netns.argv(self.dora, "run", str(files["yml"]), "--log-level", "warn")
        proc = self.kids.spawn(tag, argv, program=(), base_env=env)
        feed, stop = Feed(), threading.Event()
        reader = threading.Thread(target=_tail, args=(files["feed"], feed, stop), daemon=True)
        reader.start()
        try:
            return measure_window(
                feed,
                n,
                mode,
                window_s,
                procs=lambda: _groups(files["pids"]),
                alive=lambda: proc.poll() is None,
                what=f"dora chain (see {self.kids.log_dir}/{tag}.log)",
                settle_timeout_s=90.0,
            )
        finally:
            stop.set()
            _stop_dataflow(self.kids, proc)
            reader.join(timeout=5)


def _tail(path: Path, feed: Feed, stop: threading.Event) -> None:
    """Feed the recorder's lines as they are written (whole lines only)."""
    with path.open("rb") as f:
        rest = b""
        while not stop.is_set():
            chunk = f.read()
            if not chunk:
                time.sleep(0.01)
                continue
            lines = (rest + chunk).split(b"\n")
            rest = lines.pop()
            for line in lines:
                feed.line(line)


def _groups(path: Path) -> dict[str, list[int]]:
    groups: dict[str, list[int]] = {"arbiter": [], "bridge": [], "behaviors": [], "recorder": []}
    with contextlib.suppress(FileNotFoundError):
        for line in path.read_text().splitlines():
            group, _, pid = line.partition(" ")
            if group in groups and pid.isdigit():
                groups[group].append(int(pid))
    return groups


def _stop_dataflow(kids: Children, proc: subprocess.Popen[bytes]) -> None:
    """Ctrl-C (SIGINT) to ``dora run``: it stops its nodes; then its whole process group."""
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            os.kill(proc.pid, signal.SIGINT)
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(timeout=15)
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, signal.SIGKILL)  # stragglers of the session this run started
    kids.kill(proc)


if __name__ == "__main__":
    child_main()
