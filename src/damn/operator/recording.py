"""Reading a recording sample by sample, in receive order (layer 6).

A recording (:mod:`damn.record`, layout ``damn-mcap/1``) keeps every sample the
recorder received on a raw channel, byte for byte, in the order it received
them. The operator's tools read those raw channels only, through the one reader
of recordings, :class:`damn.record.Reading`: :func:`samples` yields them (key,
the recorder's ``log_time``, the payload), :func:`decoded` also decodes them
(samples that do not decode are skipped), and :func:`split_key` takes a key
apart into its namespace and the rest (``damn/demo/cmd/turn`` ->
``("demo", "cmd/turn")``).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from damn.messages import ANY_CODEC, Message, WireError
from damn.record import Sample, samples, stamp_of
from damn.topics import ROOT

__all__ = ["Sample", "decoded", "samples", "split_key", "stamp_of"]


def decoded(path: Path, keep: Callable[[str], bool] | None = None) -> Iterator[tuple[Sample, Any]]:
    """:func:`samples` with each payload decoded; samples that do not decode are skipped."""
    for s in samples(path, keep):
        try:
            msg: Message = ANY_CODEC.decode(s.data)
        except WireError:
            continue
        yield s, msg


def split_key(key: str) -> tuple[str, str] | None:
    """``damn/<ns>/<rest>`` -> ``(ns, rest)``; None for a key outside ``damn/``."""
    parts = key.split("/", 2)
    if len(parts) < 3 or parts[0] != ROOT:
        return None
    return parts[1], parts[2]
