"""What runtime commands check before they send anything (unit: no process, no bus):
``damn pub``'s key scheme (damn.topics.carried_by) and the header fields it fills."""

from __future__ import annotations

from typing import Any

import pytest

from damn.topics import carried_by

pytestmark = pytest.mark.unit


def test_the_key_scheme_says_which_types_a_key_carries() -> None:
    assert carried_by("damn/x/estop") == ("EStop",)
    assert carried_by("damn/x/event") == ("ModeEvent",)
    assert "TurnVotes" in (carried_by("damn/x/votes/turn/avoid") or ())
    assert carried_by("damn/x/hw/vehicle/cmd") == carried_by("damn/x/cmd/drive")
    assert carried_by("damn/x/sensor/scan") is None  # any: a sensor's own type
    assert carried_by("other/x/estop") is None


def test_pub_fills_the_header_fields_left_out() -> None:
    from damn.cli.bus import with_header
    from damn.messages import EStop, from_builtins

    obj = with_header({"type": "EStop", "engaged": True}, "h")
    msg = from_builtins(obj)
    assert isinstance(msg, EStop)
    assert msg.source == "cli@h"
    assert msg.stamp_ns > 0
    kept = with_header({"type": "EStop", "engaged": True, "source": "me", "stamp_ns": 5}, "h")
    assert (kept["source"], kept["stamp_ns"]) == ("me", 5)


def test_with_two_deployments_running_a_bare_command_asks_for_ns(
    tmp_path: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Issue #26: bare `damn ps` asked namespace default for 12 s, then failed."""
    import json
    import os

    from typer.testing import CliRunner

    from damn.cli import app

    monkeypatch.setenv("DAMN_RUN_DIR", str(tmp_path))
    monkeypatch.delenv("DAMN_NS", raising=False)
    for ns in ("alpha", "beta"):  # two live run files (this process's pid)
        (tmp_path / f"{ns}.json").write_text(json.dumps({"namespace": ns, "pid": os.getpid()}))
    for args in (["ps"], ["weights", "set", "turn", "avoid", "0.5"], ["mode", "set", "road"]):
        r = CliRunner().invoke(app, args)
        assert r.exit_code == 2, (args, r.output)
        assert "2 deployments run here (alpha, beta): pass --ns NAME" in r.output
