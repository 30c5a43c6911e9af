"""The ``damn-mcap/1`` layout's names and schemas (see :mod:`damn.record`).

The constants name the layout, the raw channels' topic suffix and the encodings;
:func:`json_schema` is the schema of a JSON channel and :func:`stamp_of` the
``publish_time`` a message carries. The recorder writes them, the reader expects them,
and ``damn view`` gives its live channels the same schemas.
"""

from __future__ import annotations

import copy
from typing import Any

import msgspec

from damn.messages import SCHEMA_VERSION, Message

LAYOUT = "damn-mcap/1"
"""The layout identifier written in the ``damn`` metadata record."""

RAW_SUFFIX = "#msgpack"
"""Appended to a key to name its raw channel's topic."""

RAW_ENCODING = "msgpack"
JSON_ENCODING = "json"
SCHEMA_ENCODING = "jsonschema"


def json_schema(type_: type[Message]) -> dict[str, Any]:
    """The self-contained JSON Schema of ``type_`` as its JSON channel shows it.

    ``$ref`` are inlined (damn types are not recursive), float32 ``bytes``
    fields become arrays of numbers (what :func:`to_builtins` emits) and
    ``X | None`` becomes ``"type": [X, "null"]``, which tools read more easily.
    """
    raw = msgspec.json.schema(type_)
    defs: dict[str, Any] = raw.get("$defs", {})
    out: dict[str, Any] = _inline(raw, defs)
    out.pop("$defs", None)
    out["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    out["$comment"] = (
        f"damn wire schema v{SCHEMA_VERSION}: the MessagePack type {type_.__name__} as "
        "damn.messages.to_builtins renders it (float32 arrays as numbers)"
    )
    return out


def _inline(node: Any, defs: dict[str, Any]) -> Any:
    if isinstance(node, list):
        return [_inline(x, defs) for x in node]
    if not isinstance(node, dict):
        return node
    if "$ref" in node:
        name = node["$ref"].rsplit("/", 1)[-1]
        target = _inline(copy.deepcopy(defs[name]), defs)
        extra = {k: _inline(v, defs) for k, v in node.items() if k not in ("$ref", "$defs")}
        return {**target, **extra}
    if node.get("type") == "string" and node.get("contentEncoding") == "base64":
        out: dict[str, Any] = {
            k: v for k, v in node.items() if k not in ("type", "contentEncoding", "default")
        }
        out["type"] = "array"
        out["items"] = {"type": "number"}
        out.setdefault("description", "float32 array (little-endian bytes on the wire)")
        if "default" in node:
            out["default"] = []
        return out
    result = {k: _inline(v, defs) for k, v in node.items() if k != "$defs"}
    any_of = result.get("anyOf")
    if isinstance(any_of, list) and len(any_of) == 2 and {"type": "null"} in any_of:
        other = next(x for x in any_of if x != {"type": "null"})
        if isinstance(other.get("type"), str):
            merged = {**other, **{k: v for k, v in result.items() if k != "anyOf"}}
            merged["type"] = [other["type"], "null"]
            return merged
    enum = result.get("enum")
    if "type" not in result and isinstance(enum, list) and all(isinstance(x, str) for x in enum):
        result["type"] = "string"
    return result


# --------------------------------------------------------------------------- writing


def stamp_of(msg: Any) -> int | None:
    """A message's own time (``stamp_ns``, or ``header.stamp_ns`` for votes), or None."""
    stamp = getattr(msg, "stamp_ns", None)
    if stamp is None:
        stamp = getattr(getattr(msg, "header", None), "stamp_ns", None)
    return stamp if isinstance(stamp, int) and not isinstance(stamp, bool) else None
