#!/usr/bin/env python3
"""A bus watcher for tests/test_field.py: one Zenoh client, one JSON line per sample of note.

Run inside a host's network namespace as a client of that host's router::

    python tests/field_watch.py --connect tcp/10.214.7.1:7447 --ns field --out watch.jsonl

It subscribes to everything of the namespace (``damn/<ns>/**``), decodes every sample with
damn's codec and checks its message type against the type its key carries
(``docs/protocol.md``'s key table; :data:`EXPECTED`). It writes, one JSON object a line
(``t``: the local receive time, ``time.time_ns()``, when the sample was taken off the
subscription):

- ``{"k": "clock", "t", "sim"}``: a ClockTick (``sim``: its simulated time, ns);
- ``{"k": "hw", "t", "v", "c", "s"}``: a DriveCommand on ``hw/vehicle/cmd`` (speed,
  curvature, stamp_ns), what the simulated actuator receives;
- ``{"k": "drive", "t", "v", "c", "s"}``: the drive arbiter's ``cmd/drive``;
- ``{"k": "vote", "t", "src", "s"}``: a vote (its behavior and stamp_ns);
- ``{"k": "report", "t", "a", "s", "b"}``: an ArbiterReport (arbiter, stamp, and
  ``{behavior: status}``);
- ``{"k": "wrong", "t", "key", "type", "expects"}``: a sample whose message type is not one
  its key carries, or a vote or report whose sender (``header.source``, ``arbiter``) is not
  the one its key names (a wrong-key delivery);
- ``{"k": "bad", "t", "key", "reason"}``: a payload damn's decoder refuses;
- ``{"k": "unknown", "t", "key", "type"}``: the first sample of a key no table entry covers;
- ``{"k": "open", "t"}`` once connected, ``{"k": "stats", "t", "n"}`` (samples per key) every
  2 s and at exit (SIGTERM / SIGINT).

Only damn's public API: :func:`damn.transport.open_zenoh`, :class:`damn.settings.ZenohSettings`,
:data:`damn.messages.ANY_CODEC` / :data:`damn.messages.MESSAGE_TYPES`, :class:`damn.topics.Topics`.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import signal
import sys
import time
from collections import Counter
from typing import IO, Any

from damn.messages import ANY_CODEC, MESSAGE_TYPES, WireError
from damn.settings import ZenohSettings
from damn.topics import Topics, keyexpr_matches
from damn.transport import Transport, open_zenoh

VOTES = ("TurnVotes", "SpeedVotes", "GridVotes", "RegionVotes", "UtilityVotes")


def expected_types(ns: str) -> list[tuple[str, frozenset[str]]]:
    """(key expression, message types it may carry), first match wins (docs/protocol.md)."""
    t = Topics(ns)
    p = t.prefix
    table: list[tuple[str, tuple[str, ...]]] = [
        (t.clock, ("ClockTick",)),
        (t.hw("vehicle", "cmd"), ("DriveCommand",)),
        (t.hw("vehicle", "state"), ("VehicleState",)),
        (t.hw("head", "cmd"), ("PanTiltCommand",)),
        (t.hw("head", "state"), ("HeadState",)),
        (f"{p}/hw/*/cmd", ("DriveCommand", "PanTiltCommand")),
        (f"{p}/hw/*/state", ("VehicleState", "HeadState")),
        (t.state("head"), ("HeadState",)),
        (f"{p}/state/*", ("VehicleState",)),
        (f"{p}/sensor/*", ("RangeScan",)),
        (t.sim_status, ("SimStatus",)),
        (t.cmd("drive"), ("DriveCommand",)),
        (t.cmd("turn"), ("TurnCommand",)),
        (t.cmd("speed"), ("SpeedCommand",)),
        (t.cmd("regard"), ("PanTiltCommand",)),
        (f"{p}/cmd/*", ("TurnCommand", "SpeedCommand", "DriveCommand", "PanTiltCommand")),
        (f"{p}/report/*", ("ArbiterReport",)),
        (f"{p}/votes/turn/*", ("TurnVotes",)),
        (f"{p}/votes/speed/*", ("SpeedVotes",)),
        (f"{p}/votes/regard/*", ("RegionVotes",)),
        (f"{p}/votes/*/*", VOTES),
        (f"{p}/weights/*", ("WeightTable",)),
        (t.mode, ("ModeState",)),
        (t.events, ("ModeEvent",)),
        (t.estop, ("EStop",)),
        (f"{p}/handover/*/*", ("Handover",)),
        (f"{p}/teleop/*", ("TeleopCommand",)),
    ]
    for _, types in table:
        unknown = set(types) - set(MESSAGE_TYPES)
        assert not unknown, unknown
    return [(k, frozenset(v)) for k, v in table]


class Watcher:
    def __init__(self, out: IO[str], ns: str) -> None:
        self.out = out
        self.table = expected_types(ns)
        self.cache: dict[str, frozenset[str] | None] = {}
        self.counts: Counter[str] = Counter()
        self.hw_key = Topics(ns).hw("vehicle", "cmd")
        self.drive_key = Topics(ns).cmd("drive")

    def write(self, rec: dict[str, Any]) -> None:
        self.out.write(json.dumps(rec, separators=(",", ":")) + "\n")
        self.out.flush()

    def expects(self, key: str) -> frozenset[str] | None:
        if key not in self.cache:
            self.cache[key] = next((v for k, v in self.table if keyexpr_matches(k, key)), None)
        return self.cache[key]

    def sample(self, key: str, payload: bytes) -> None:
        t = time.time_ns()
        self.counts[key] += 1
        try:
            msg = ANY_CODEC.decode(payload)
        except WireError as e:
            self.write({"k": "bad", "t": t, "key": key, "reason": e.reason})
            return
        name = type(msg).__name__
        want = self.expects(key)
        if want is None:
            if self.counts[key] == 1:
                self.write({"k": "unknown", "t": t, "key": key, "type": name})
        elif name not in want:
            self.write({"k": "wrong", "t": t, "key": key, "type": name, "expects": sorted(want)})
            return
        # Keys that carry one type for many senders name the sender: check it too.
        named = key.rpartition("/")[2]
        sender = msg.header.source if name in VOTES else getattr(msg, "arbiter", named)
        if sender != named:
            self.write({"k": "wrong", "t": t, "key": key, "type": f"{name} of {sender}"})
            return
        if name == "ClockTick":
            self.write({"k": "clock", "t": t, "sim": msg.stamp_ns})
        elif name == "DriveCommand" and key in (self.hw_key, self.drive_key):
            kind = "hw" if key == self.hw_key else "drive"
            self.write({"k": kind, "t": t, "v": msg.speed, "c": msg.curvature, "s": msg.stamp_ns})
        elif name in VOTES:
            h = msg.header
            self.write({"k": "vote", "t": t, "src": h.source, "s": h.stamp_ns})
        elif name == "ArbiterReport":
            self.write(
                {
                    "k": "report",
                    "t": t,
                    "a": msg.arbiter,
                    "s": msg.stamp_ns,
                    "b": {b.name: b.status for b in msg.behaviors},
                }
            )

    def stats(self) -> None:
        self.write({"k": "stats", "t": time.time_ns(), "n": dict(self.counts)})


async def open_with_retry(settings: ZenohSettings, timeout_s: float) -> Transport:
    end = time.monotonic() + timeout_s
    while True:
        try:
            return open_zenoh(settings)
        except ConnectionError:
            if time.monotonic() > end:
                raise
            await asyncio.sleep(0.2)


async def main(args: argparse.Namespace, out: IO[str]) -> None:
    loop = asyncio.get_running_loop()
    task = asyncio.current_task()
    assert task is not None
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, task.cancel)
    settings = ZenohSettings(
        mode="client",
        connect=args.connect,
        multicast_scouting=False,
        lease_s=args.lease,
        connect_retry_s=0.5,
    )
    w = Watcher(out, args.ns)
    transport = await open_with_retry(settings, args.open_timeout)
    sub = transport.subscribe(f"{Topics(args.ns).prefix}/**", capacity=1 << 17)
    w.write({"k": "open", "t": time.time_ns()})
    next_stats = time.monotonic() + 2.0
    try:
        while True:
            try:
                key, payload = await asyncio.wait_for(sub.inbox.recv(), 0.5)
            except TimeoutError:
                pass
            else:
                w.sample(key, payload)
                for key, payload in sub.inbox.drain():
                    w.sample(key, payload)
            if time.monotonic() >= next_stats:
                w.stats()
                next_stats = time.monotonic() + 2.0
    except asyncio.CancelledError:
        pass
    finally:
        w.stats()
        with contextlib.suppress(Exception):
            transport.close()


def parse(argv: list[str]) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--connect", action="append", required=True, help="router endpoint")
    ap.add_argument("--ns", required=True, help="damn namespace")
    ap.add_argument("--out", required=True, help="JSON-lines file (appended)")
    ap.add_argument("--lease", type=float, default=1.0, help="Zenoh lease (s)")
    ap.add_argument("--open-timeout", type=float, default=60.0, help="give up connecting (s)")
    return ap.parse_args(argv)


if __name__ == "__main__":
    arguments = parse(sys.argv[1:])
    with open(arguments.out, "a", encoding="utf-8") as out_file:
        asyncio.run(main(arguments, out_file))
