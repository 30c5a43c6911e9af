"""The view's own channels: their topics and the schemas of its JSON channels (layer 6).

:func:`topics` names the channels :class:`damn.operator.view.LiveView` adds to the bus's
keys (the scene, the transform, the vote curves) and the layout refers to;
:data:`VOTES_SCHEMA` is the schema of a vote-curves channel and :func:`damn_schema`
that of a damn key's channel (the recording's JSON twin schema, titled by type).
"""

from __future__ import annotations

from typing import Any

from damn.messages import MESSAGE_TYPES
from damn.record import json_schema

__all__ = ["VOTES_SCHEMA", "damn_schema", "topics"]

VOTES_SCHEMA: dict[str, Any] = {
    "title": "damn.VoteCurves",
    "type": "object",
    "description": "One arbiter cycle, plot-ready (damn.operator.scene.vote_curves)",
    "properties": {
        "arbiter": {"type": "string"},
        "seq": {"type": "integer"},
        "stamp_ns": {"type": "integer"},
        "status": {"type": "string"},
        "mode": {"type": "string"},
        "options": {"type": "array", "items": {"type": "number"}},
        "weighted": {"type": "array", "items": {"type": "number"}},
        "smoothed": {"type": "array", "items": {"type": "number"}},
        "command": {"type": ["number", "null"]},
        "chosen_bin": {"type": "integer"},
        "votes": {
            "type": "object",
            "additionalProperties": {"type": "array", "items": {"type": "number"}},
        },
        "weights": {"type": "object", "additionalProperties": {"type": "number"}},
        "status_of": {"type": "object", "additionalProperties": {"type": "string"}},
        "max_speed": {"type": "object", "additionalProperties": {"type": "number"}},
        "contribution": {"type": "object", "additionalProperties": {"type": "number"}},
    },
}
"""The JSON Schema of ``view/<ns>/votes/<arbiter>``."""


def damn_schema(type_name: str) -> dict[str, Any]:
    """The schema of the live channel of a damn key carrying ``type_name`` messages:
    :func:`damn.record.json_schema` of the type, titled ``damn.<Type>``."""
    return {**json_schema(MESSAGE_TYPES[type_name]), "title": f"damn.{type_name}"}


def topics(ns: str) -> dict[str, str]:
    """The view's own topics for namespace ``ns``: ``scene``, ``tf``, ``votes`` (a prefix)."""
    return {"scene": f"view/{ns}/scene", "tf": f"view/{ns}/tf", "votes": f"view/{ns}/votes"}
