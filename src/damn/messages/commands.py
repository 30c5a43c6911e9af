"""Commands: what arbiters and operators send on (an arbiter's decision, teleoperation,
hot-swap hand-over, emergency stop). Layer 2; see :mod:`damn.messages`.
"""

from __future__ import annotations

from damn.kinds import check_kind_name
from damn.wire import (
    Message,
    WireError,
    check_finite,
)

# --------------------------------------------------------------------------- commands


class Command(Message, frozen=True, kw_only=True):
    """An arbiter's decision over any command space: one value per axis, by kind
    (``{"heading": 0.31, "speed": 1.2}``; units those of the kinds, :mod:`damn.kinds`).

    The built-in spaces keep their own commands on the wire (``TurnCommand`` is a
    Command with ``{"curvature": k}``, ``DriveCommand`` with ``{"curvature": k,
    "speed": v}``; ``docs/protocol.md``)."""

    source: str
    seq: int
    stamp_ns: int
    values: dict[str, float]
    instance: str = ""  # the sending process ("host:pid"): a bridge follows the newest

    def check(self) -> None:
        if not self.values:
            raise WireError("schema", "Command.values is empty")
        for kind, value in self.values.items():
            try:
                check_kind_name(kind)
            except ValueError as e:
                raise WireError("schema", str(e)) from None
            check_finite(f"values[{kind}]", value)


class TurnCommand(Message, frozen=True, kw_only=True):
    """The turn arbiter's decision: curvature (1/m, positive turns left)."""

    source: str
    seq: int
    stamp_ns: int
    curvature: float
    instance: str = ""  # the sending process ("host:pid"): a bridge follows the newest

    def check(self) -> None:
        check_finite("curvature", self.curvature)


class SpeedCommand(Message, frozen=True, kw_only=True):
    """The speed arbiter's decision: forward speed (m/s)."""

    source: str
    seq: int
    stamp_ns: int
    speed: float
    instance: str = ""  # the sending process ("host:pid"): a bridge follows the newest

    def check(self) -> None:
        check_finite("speed", self.speed)


class DriveCommand(Message, frozen=True, kw_only=True):
    """A complete steering command for a vehicle bridge: curvature and speed."""

    source: str
    seq: int
    stamp_ns: int
    curvature: float
    speed: float
    instance: str = ""  # the sending process ("host:pid"): a bridge follows the newest

    def check(self) -> None:
        check_finite("drive", self.curvature, self.speed)


class PanTiltCommand(Message, frozen=True, kw_only=True):
    """Where the camera head should point: pan (positive left) and tilt (positive
    down), rad, vehicle frame."""

    source: str
    seq: int
    stamp_ns: int
    pan: float
    tilt: float
    instance: str = ""  # the sending process ("host:pid"); a bridge follows the newest

    def check(self) -> None:
        check_finite("pan/tilt", self.pan, self.tilt)


class TeleopCommand(Message, frozen=True, kw_only=True):
    """An operator's request: desired curvature (1/m) and speed (m/s).

    A teleoperation behavior turns it into votes, so obstacle avoidance still
    has its say while an operator drives.
    """

    source: str
    stamp_ns: int
    curvature: float
    speed: float

    def check(self) -> None:
        check_finite("teleop", self.curvature, self.speed)


class Handover(Message, frozen=True, kw_only=True):
    """A hot swap of a process that drives hardware (a bridge): from now on the process
    ``instance`` of ``role``/``name`` drives; the other one under that name stops sending
    (without a final stop command), the named one starts from the measured state."""

    role: str
    name: str
    instance: str
    stamp_ns: int


class EStop(Message, frozen=True, kw_only=True):
    """Emergency stop. ``engaged=True`` latches in every bridge until a release."""

    engaged: bool
    source: str
    stamp_ns: int
    reason: str = ""
