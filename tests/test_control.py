"""The control plane (damn.control): today's JSON requests decode to typed requests,
bad input is a clear ControlError, and each dispatcher -- the supervisor's control
server, the mode manager, a group process -- answers a malformed request with an
error and changes nothing."""

from __future__ import annotations

import asyncio
import io
import json
from pathlib import Path
from typing import Any

import msgspec
import pytest

from damn.control import (
    GROUP,
    MODES,
    SUPERVISOR,
    ControlError,
    Dispatch,
    Down,
    Logs,
    Ps,
    RequestCodec,
    SetMode,
    SetWeight,
    ShowModes,
    Start,
    StartNode,
    Stop,
    StopNode,
    Swap,
    SwapFailed,
    Time,
    encode,
)
from damn.deploy.spec import parse_deployment
from damn.deploy.supervisor import Supervisor
from damn.group import EVENT, Group
from damn.modes import ModeManager
from damn.transport import MemoryNetwork, MemoryTransport

from .test_modes import SPEC

pytestmark = pytest.mark.unit

# What the CLI, `damn top`, `damn doctor` and the supervisor send today, byte for byte.
WIRE: list[tuple[RequestCodec[Any], dict[str, Any], Any]] = [
    (SUPERVISOR, {"op": "ps"}, Ps()),
    (SUPERVISOR, {"op": "time"}, Time()),
    (SUPERVISOR, {"op": "down"}, Down()),
    (SUPERVISOR, {"op": "stop", "name": "b1"}, Stop(name="b1")),
    (SUPERVISOR, {"op": "start", "name": "b1"}, Start(name="b1")),
    (SUPERVISOR, {"op": "logs", "name": "b1", "lines": 5}, Logs(name="b1", lines=5)),
    (
        SUPERVISOR,
        {"op": "swap", "name": "a", "entry": None, "timeout": 4, "params": {"x": 1},
         "replace_params": True},
        Swap(name="a", timeout=4.0, params={"x": 1}, replace_params=True),
    ),
    (MODES, {"op": "show"}, ShowModes()),
    (MODES, {"op": "set_mode", "mode": "manual"}, SetMode(mode="manual")),
    (
        MODES,
        {"op": "set_weight", "arbiter": "turn", "behavior": "b", "value": 1},
        SetWeight(arbiter="turn", behavior="b", value=1.0),
    ),
    (GROUP, {"op": "start", "name": "n", "entry": "m:C", "params": {}},
     StartNode(name="n", entry="m:C", params={})),
    (GROUP, {"op": "stop", "name": "n"}, StopNode(name="n")),
]  # fmt: skip


@pytest.mark.parametrize(("codec", "sent", "want"), WIRE)
def test_todays_json_requests_decode_to_their_types(
    codec: RequestCodec[Any], sent: dict[str, Any], want: Any
) -> None:
    got = codec.decode(json.dumps(sent).encode())
    assert got == want
    assert codec.decode(encode(got)) == want  # and the typed request encodes back
    assert json.loads(encode(got))["op"] == sent["op"]


def test_an_empty_payload_is_the_default_request() -> None:
    assert SUPERVISOR.decode(b"") == Ps()
    assert MODES.decode(b"  ") == ShowModes()
    with pytest.raises(ControlError):
        GROUP.decode(b"")  # a group line always says what to do


@pytest.mark.parametrize(
    ("payload", "says"),
    [
        (b"not json", "malformed"),
        (b"[1]", "Expected `object`"),
        (b"{}", "missing required field `op`"),
        (b'{"op": "fly"}', "`$.op`"),
        (b'{"op": "stop"}', "missing required field `name`"),
        (b'{"op": "stop", "name": 3}', "`$.name`"),
        (b'{"op": "swap", "name": "a", "timeout": 0}', "`$.timeout`"),
        (b'{"op": "logs", "name": "a", "lines": -1}', "`$.lines`"),
    ],
)
def test_bad_requests_are_a_control_error_naming_the_field(payload: bytes, says: str) -> None:
    with pytest.raises(ControlError, match="bad request") as e:
        SUPERVISOR.decode(payload)
    assert says in str(e.value)


def test_a_dispatch_needs_a_handler_for_every_request_type() -> None:
    with pytest.raises(ValueError, match=r"missing for \['StopNode'\]"):
        Dispatch(GROUP, {StartNode: lambda r: r})
    with pytest.raises(ValueError, match=r"not requests: \['Ps'\]"):
        Dispatch(GROUP, {StartNode: id, StopNode: id, Ps: id})
    seen: list[Any] = []
    table = Dispatch(GROUP, {StartNode: seen.append, StopNode: seen.append})
    table(b'{"op": "stop", "name": "n"}')
    assert seen == [StopNode(name="n")]


def test_replies_are_tagged_and_keep_their_json_fields() -> None:
    out = json.loads(encode(SwapFailed(error="e", log="l")))
    assert out == {
        "reply": "swap_failed",
        "ok": False,
        "error": "e",
        "log": "l",
        "cycles": None,
        "cycles_without_command": None,
        "cycles_without_behavior": None,
        "handover_cycle": None,
    }


DEP = {
    "name": "c",
    "namespace": "c",
    "process": [{"name": "b1", "entry": "behaviors.scripted:Bump"}],
}


async def ask(sup: Supervisor, payload: bytes) -> dict[str, Any]:
    out: dict[str, Any] = json.loads(await sup.control_server.answer("", payload))
    return out


async def test_the_supervisor_answers_a_malformed_request_and_changes_nothing(
    tmp_path: Path,
) -> None:
    sup = Supervisor(parse_deployment(DEP), log_dir=tmp_path, echo=None)
    sup.add_child("b1")  # a slot, not started: nothing here runs a process
    before = msgspec.to_builtins(sup.ps_rows())
    for payload in (b"not json", b"{}", b'{"op": "fly"}', b'{"op": "stop", "name": 3}',
                    b'{"op": "swap", "name": "b1", "timeout": -1}'):  # fmt: skip
        r = await ask(sup, payload)
        assert r["ok"] is False, payload
        assert r["reply"] == "error"
        assert r["error"].startswith("bad request"), r
    r = await ask(sup, b'{"op": "logs", "name": "nobody"}')
    assert r == {"reply": "error", "ok": False, "error": "unknown process 'nobody'", "log": ""}
    assert msgspec.to_builtins(sup.ps_rows()) == before
    assert sup.children["b1"].state == "pending"
    assert sup.events == []
    r = await ask(sup, b"")  # an empty query is `ps`
    assert r["reply"] == "ps"
    assert [(row["name"], row["role"], row["state"]) for row in r["rows"]] == [
        ("b1", "behavior", "pending")
    ]
    assert r["rows"] == sup.ps()
    r = await ask(sup, b'{"op": "down"}')
    assert r == {"reply": "down", "ok": True}
    await asyncio.wait_for(sup.wait(), 5)  # down ends the supervisor's wait


def test_the_mode_manager_answers_a_malformed_request_and_changes_nothing() -> None:
    mm = ModeManager("modes", ns="t", modes=SPEC)
    mode, version, tables = mm.mode, mm.version, mm.tables()
    for payload in (b"not json", b'{"op": "set_mode"}', b'{"op": "set_mode", "mode": 1}',
                    b'{"op": "set_weight", "arbiter": "turn", "behavior": "avoid"}',
                    b'{"op": "jump"}'):  # fmt: skip
        r = json.loads(mm._control("", payload))
        assert r["ok"] is False, payload
        assert r["error"].startswith("bad request"), r
    assert (mm.mode, mm.version, mm.tables()) == (mode, version, tables)
    r = json.loads(mm._control("", b""))
    assert r == {"reply": "modes", "ok": True, "mode": mode, "version": version, "tables": tables}


async def test_a_group_answers_a_malformed_start_with_an_exited_event_only() -> None:
    out = io.StringIO()
    group = Group("g", MemoryTransport(MemoryNetwork()), events=out)
    for line in ("not json", "{}", '{"op": "stop"}', '{"op": "fly", "name": "a"}',
                 '{"op": "start", "name": "y", "params": []}'):  # fmt: skip
        assert group.request(line) is None
    events = [json.loads(x[len(EVENT) :]) for x in out.getvalue().splitlines()]
    assert events == [{"event": "exited", "name": "y", "code": 1, "error": "bad start request"}]
    assert group.nodes == {}
    assert group.tasks == {}


DOC = Path(__file__).resolve().parent.parent / "docs" / "protocol.md"


def documented(heading: str, field_column: int = 1) -> dict[str, set[str]]:
    """``op`` -> its fields, from the table under ``### heading`` of docs/protocol.md."""
    text = DOC.read_text().split(f"### {heading}\n", 1)[1].split("\n### ", 1)[0]
    out: dict[str, set[str]] = {}
    op = ""
    for line in text.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if not line.startswith("| ") or (cells[0] in ("`op`", "") and cells[1] in ("Field", "")):
            continue
        op = cells[0].strip("`") or op
        field = cells[field_column].strip("`")
        out.setdefault(op, set()).update({field} if field != "—" else set())
    return out


def in_code(codec: RequestCodec[Any]) -> dict[str, set[str]]:
    return {
        t.__struct_config__.tag: {f.name for f in msgspec.structs.fields(t)}  # type: ignore[attr-defined]
        for t in codec.types
    }


@pytest.mark.parametrize(
    ("heading", "codec"),
    [
        ("Supervisor requests", SUPERVISOR),
        ("Mode manager requests and replies", MODES),
        ("Group process requests and events", GROUP),
    ],
)
def test_the_protocol_document_lists_every_request_and_field(
    heading: str, codec: RequestCodec[Any]
) -> None:
    assert documented(heading) == in_code(codec)
