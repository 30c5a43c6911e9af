"""Replay: a recording's raw samples published again on their keys (``damn replay``).

:func:`replay` keeps the recorded gaps (divided by a speed), can filter keys, move them
into another namespace (:func:`ns_remap`) and loop; :class:`ReplayStats` counts what it
published.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from damn.clock import NS
from damn.record.reading import Reading
from damn.topics import keyexpr_matches
from damn.transport.base import Kind, RawPublisher, Transport


@dataclass
class ReplayStats:
    """What :func:`replay` published: samples, per original key, and full passes."""

    path: Path
    messages: int = 0
    passes: int = 0
    keys: dict[str, int] = field(default_factory=dict)
    skipped: int = 0  # raw samples left out by the key filter
    truncated: bool = False

    def as_dict(self) -> dict[str, Any]:
        return {
            "path": str(self.path),
            "messages": self.messages,
            "passes": self.passes,
            "keys": dict(self.keys),
            "skipped": self.skipped,
            "truncated": self.truncated,
        }


def _speed_ok(speed: float) -> None:
    if not (math.isfinite(speed) and speed >= 0):
        raise ValueError(f"speed must be a finite number >= 0, got {speed}")


def _kind_for(key: str) -> Kind:
    """Command keys (``damn/<ns>/cmd/*``, ``damn/<ns>/clock``) get the express, real-time QoS."""
    parts = key.split("/")
    if len(parts) >= 3 and parts[0] == "damn" and parts[2] in ("cmd", "clock"):
        return "command"
    return "data"


def ns_remap(ns: str) -> Callable[[str], str]:
    """A ``remap`` for :func:`replay` that moves ``damn/<any>/...`` keys into namespace ``ns``.

    Replaying into another namespace lets a recording run beside a live system
    without either seeing the other. Keys outside ``damn/`` are left as they are.
    """

    def remap(key: str) -> str:
        parts = key.split("/", 2)
        if len(parts) >= 2 and parts[0] == "damn":
            parts[1] = ns
            return "/".join(parts)
        return key

    return remap


async def replay(
    transport: Transport,
    path: Path,
    *,
    speed: float = 1.0,
    keyexpr_filter: str | None = None,
    loop: bool = False,
    remap: Callable[[str], str] | None = None,
    on_publish: Callable[[str, bytes], None] | None = None,
) -> ReplayStats:
    """Republish the raw samples of a recording on their original keys, in order.

    The gaps between samples are the recorded ones (``log_time``) divided by
    ``speed``; ``speed=0`` publishes as fast as possible. ``keyexpr_filter``
    (a Zenoh key expression, matched against the *recorded* key) keeps only
    matching samples; ``remap`` changes the key each is published on (e.g.
    :func:`ns_remap`). With ``loop`` the file is replayed again and again until
    cancelled. Payloads are published unchanged, bit for bit.

    Note that Zenoh publishers drop under congestion: at ``speed=0`` over a
    real network a slow subscriber may miss samples.
    """
    _speed_ok(speed)
    ev_loop = asyncio.get_running_loop()
    stats = ReplayStats(path=Path(path))
    publishers: dict[str, RawPublisher] = {}
    try:
        while True:
            reading = Reading(Path(path))
            first_log: int | None = None
            start = ev_loop.time()
            since_yield = 0
            with contextlib.closing(iter(reading)) as messages:
                for message in messages:
                    key = message.key
                    if keyexpr_filter is not None and not keyexpr_matches(keyexpr_filter, key):
                        stats.skipped += 1
                        continue
                    if first_log is None:
                        first_log = message.log_ns
                    if speed > 0:
                        due = start + max(0, message.log_ns - first_log) / NS / speed
                        delay = due - ev_loop.time()
                        if delay > 0:
                            await asyncio.sleep(delay)
                            since_yield = 0
                    target = remap(key) if remap is not None else key
                    pub = publishers.get(target)
                    if pub is None:
                        pub = transport.publisher(target, kind=_kind_for(target))
                        publishers[target] = pub
                    data = message.data
                    pub.put(data)
                    if on_publish is not None:
                        on_publish(target, data)
                    stats.messages += 1
                    stats.keys[key] = stats.keys.get(key, 0) + 1
                    since_yield += 1
                    if since_yield >= 64:
                        since_yield = 0
                        await asyncio.sleep(0)
            stats.truncated = stats.truncated or reading.truncated
            stats.passes += 1
            if not loop or first_log is None:  # nothing to loop over: stop
                break
            await asyncio.sleep(0)
    finally:
        for pub in publishers.values():
            pub.close()
    return stats
