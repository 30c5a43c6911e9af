"""What a recording holds: its summary (``damn record --info``) and CSV export.

Both read the file through :class:`damn.record.Reading`: :func:`summarize` counts the
samples per key and type, :func:`export_csv` flattens one key's decoded messages into
numeric columns.
"""

from __future__ import annotations

import csv
from pathlib import Path
from typing import IO, Any

from damn.clock import NS
from damn.messages import ANY_CODEC, WireError, to_builtins
from damn.record.reading import Reading


def summarize(path: Path) -> dict[str, Any]:
    """What a recording holds, for ``damn record --info FILE``.

    Returns ``{"path", "layout", "keyexpr", "messages", "bad", "start_ns",
    "end_ns", "duration_s", "truncated", "metadata", "keys"}`` where ``keys``
    maps each recorded key to ``{"messages", "bad", "types": {Type: n},
    "start_ns", "end_ns", "duration_s", "rate_hz"}``. Counts come from the
    raw channels; ``bad`` are samples that did not decode.
    """
    reading = Reading(Path(path), twins=True)
    keys: dict[str, dict[str, Any]] = {}
    total = 0
    for message in reading:
        entry = keys.setdefault(
            message.key,
            {"messages": 0, "decoded": 0, "types": {}, "start_ns": None, "end_ns": None},
        )
        if message.twin is None:
            total += 1
            entry["messages"] += 1
            t = message.log_ns
            entry["start_ns"] = t if entry["start_ns"] is None else min(entry["start_ns"], t)
            entry["end_ns"] = t if entry["end_ns"] is None else max(entry["end_ns"], t)
        else:
            name = message.twin
            entry["types"][name] = entry["types"].get(name, 0) + 1
            entry["decoded"] += 1
    out_keys: dict[str, dict[str, Any]] = {}
    for key in sorted(keys):
        e = keys[key]
        if not e["messages"]:  # a JSON channel without raw twin: not our layout
            e["messages"] = e["decoded"]
        span = ((e["end_ns"] or 0) - (e["start_ns"] or 0)) / NS
        out_keys[key] = {
            "messages": e["messages"],
            "bad": max(0, e["messages"] - e["decoded"]),
            "types": dict(sorted(e["types"].items())),
            "start_ns": e["start_ns"],
            "end_ns": e["end_ns"],
            "duration_s": span,
            "rate_hz": (e["messages"] - 1) / span if span > 0 else None,
        }
    starts = [e["start_ns"] for e in out_keys.values() if e["start_ns"] is not None]
    ends = [e["end_ns"] for e in out_keys.values() if e["end_ns"] is not None]
    meta = reading.metadata
    info = meta.get("damn", {})
    start_ns = min(starts) if starts else None
    end_ns = max(ends) if ends else None
    return {
        "path": str(path),
        "layout": info.get("layout"),
        "keyexpr": info.get("keyexpr"),
        "messages": total,
        "bad": sum(e["bad"] for e in out_keys.values()),
        "start_ns": start_ns,
        "end_ns": end_ns,
        "duration_s": (
            (end_ns - start_ns) / NS if start_ns is not None and end_ns is not None else 0.0
        ),
        "truncated": reading.truncated,
        "metadata": meta,
        "keys": out_keys,
    }


# --------------------------------------------------------------------------- CSV


def export_csv(path: Path, key: str, out_csv: Path | IO[str]) -> int:
    """Write the numeric fields of every decodable sample on ``key`` as CSV rows.

    Columns: ``log_time_ns``, ``publish_time_ns``, ``t_s`` (seconds since the
    key's first sample), ``type``, then every number or boolean of the message
    flattened (``header.pose.x``, ``votes[0]`` ... ``votes[50]``,
    ``weights.avoid``), in first-seen order; a field a row lacks is empty.
    Decodes the raw channel (not the rounded JSON). Returns the row count.
    """
    rows: list[dict[str, Any]] = []
    columns: dict[str, None] = dict.fromkeys(["log_time_ns", "publish_time_ns", "t_s", "type"])
    first: int | None = None
    for message in Reading(Path(path), lambda k: k == key):
        try:
            msg = ANY_CODEC.decode(message.data)
        except WireError:
            continue
        if first is None:
            first = message.log_ns
        row: dict[str, Any] = {
            "log_time_ns": message.log_ns,
            "publish_time_ns": message.publish_ns,
            "t_s": (message.log_ns - first) / NS,
            "type": type(msg).__name__,
        }
        _flatten(to_builtins(msg), "", row)
        for name in row:
            columns.setdefault(name, None)
        rows.append(row)
    if isinstance(out_csv, (str, Path)):
        with Path(out_csv).open("w", newline="") as f:
            _write_rows(f, list(columns), rows)
    else:
        _write_rows(out_csv, list(columns), rows)
    return len(rows)


def _write_rows(f: IO[str], columns: list[str], rows: list[dict[str, Any]]) -> None:
    w = csv.DictWriter(f, fieldnames=columns, restval="", extrasaction="ignore")
    w.writeheader()
    w.writerows(rows)


def _flatten(obj: Any, prefix: str, row: dict[str, Any]) -> None:
    if isinstance(obj, bool):
        row[prefix] = int(obj)
    elif isinstance(obj, (int, float)):
        row[prefix] = obj
    elif isinstance(obj, dict):
        for k, v in obj.items():
            if prefix == "" and k in ("type", "v"):
                continue  # the type has its own column; v is the schema version
            _flatten(v, f"{prefix}.{k}" if prefix else str(k), row)
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            _flatten(v, f"{prefix}[{i}]", row)
    # strings and None are not numeric: left out
