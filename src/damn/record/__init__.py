"""Recording and replay of damn traffic as MCAP files (``damn record`` / ``damn replay``).

A recording is evidence: every sample the recorder received is kept
bit-exactly, including payloads that do not decode. It is also a file that
common tools open: Foxglove shows the decoded fields and plots them.

File layout (``damn-mcap/1``)
-----------------------------

For every Zenoh key that carried at least one sample, the file has:

- **one raw channel**: topic ``<key>#msgpack`` (``#`` never occurs in a Zenoh
  key, so it cannot collide with a real key), message encoding ``msgpack``,
  no schema (schema id 0), channel metadata ``{"damn.key": <key>,
  "damn.role": "raw"}``. It holds *every* sample, byte for byte as received,
  decodable or not. Replay reads only these channels.
- **one JSON channel per message type seen on the key** (normally exactly
  one): topic ``<key>``, message encoding ``json``, schema
  ``damn.<Type>`` (schema encoding ``jsonschema``), channel metadata
  ``{"damn.key": <key>, "damn.role": "json", "damn.type": <Type>}``. It holds
  the samples that decoded, as :func:`damn.messages.to_builtins` renders them
  (float32 arrays become arrays of numbers, rounded to 6 decimals). The schema
  is :func:`msgspec.json.schema` of the type, made self-contained (``$ref``
  inlined, the top level an ``"object"``), with the float32 ``bytes`` fields
  declared as ``{"type": "array", "items": {"type": "number"}}`` and
  ``X | None`` fields as ``"type": [X, "null"]``.

A sample's raw message and its JSON twin (if it decoded) have the same
``log_time``, ``publish_time`` and ``sequence``:

- ``log_time``: when the recorder took the sample off its subscription (ns
  since the Unix epoch, wall clock);
- ``publish_time``: the message's own stamp (``stamp_ns``, or
  ``header.stamp_ns`` for votes) when it has one, else ``log_time``; on
  simulated time this is simulated time;
- ``sequence``: the sample's index in the recording (0, 1, 2, ... modulo 2**32).

Messages are written in receive order (the file order is the receive order;
replay follows it). Two metadata records: ``damn`` (written first: layout,
key expression, wire schema version, damn version, start time) and
``damn.stats`` (written on close: counts, undecodable samples per reason,
samples the subscription dropped on overflow). Chunks are zstd-compressed and
flushed at least every ``flush_interval_s`` so a killed recorder loses little;
``mcap recover`` repairs such a file, and :class:`Reading` (the one reader of
recordings: replay, summaries, CSV and the operator's tools all use it) reads
what precedes the damage.
"""

from __future__ import annotations

from damn.extras import require

# A robot that only drives does not need mcap. Checked here, before any submodule is
# imported, so ``import damn.record`` without it always fails with the one-line error
# (the submodules import mcap directly).
require("record", "recordings")

from damn.record.export import export_csv, summarize  # noqa: E402
from damn.record.layout import LAYOUT, RAW_SUFFIX, json_schema, stamp_of  # noqa: E402
from damn.record.reading import Reading, Sample, samples  # noqa: E402
from damn.record.recorder import OnMessage, RecordStats, record  # noqa: E402
from damn.record.replaying import ReplayStats, ns_remap, replay  # noqa: E402

__all__ = [
    "LAYOUT",
    "RAW_SUFFIX",
    "OnMessage",
    "Reading",
    "RecordStats",
    "ReplayStats",
    "Sample",
    "export_csv",
    "json_schema",
    "ns_remap",
    "record",
    "replay",
    "samples",
    "stamp_of",
    "summarize",
]
