"""What runtime commands check before they send anything (unit: no process, no bus):
``damn pub``'s key scheme (damn.topics.carried_by) and the header fields it fills."""

from __future__ import annotations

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
