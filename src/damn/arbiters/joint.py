"""Joint curvature-speed arbitration (MOOS-IvP's joint decision space, on DAMN votes):
behaviors vote GridVotes over every (curvature, speed) pair, the core fuses them (the
fusion over any space, :class:`~damn.arbiters.space.SpaceCore`) and sends one
DriveCommand. Host it as ``core = "damn.arbiters.joint:JointCore"`` in an arbiter
process named ``drive``."""

from __future__ import annotations

from typing import Any

from pydantic import Field

from damn.messages import DriveCommand, GridVotes, Message, space_spec
from damn.spaces import GridSpace, Space, curvature_space, speed_space

from .core import CoreConfig
from .space import SpaceCore


class JointConfig(CoreConfig):
    """The grid (curvature bins by speed bins) and its smoothing, besides the weights."""

    curvature_bins: int = Field(51, ge=3, le=1000)
    max_curvature: float = Field(0.125, gt=0, allow_inf_nan=False)
    speed_bins: int = Field(16, ge=3, le=1000)
    max_speed: float = Field(1.5, gt=0, allow_inf_nan=False)
    smoothing_sigma_bins: float = Field(1.0, ge=0, allow_inf_nan=False)
    interpolate: bool = True


class JointCore(SpaceCore):
    """Fuses GridVotes over curvature x speed; publishes a DriveCommand on ``cmd/<name>``."""

    vote_type = GridVotes
    command_type = DriveCommand
    config_type = JointConfig
    config: JointConfig

    def __init__(self, name: str, config: JointConfig | dict[str, Any] | None = None) -> None:
        super().__init__(name, config)

    def make_space(self) -> Space:
        c = self.config
        self.grid = GridSpace(
            curvature_space(c.curvature_bins, c.max_curvature),
            speed_space(c.speed_bins, c.max_speed),
        )
        return Space.of(self.grid)

    def command(self, values: dict[str, float], now_ns: int) -> Message:
        return DriveCommand(
            source=self.name,
            seq=self.seq,
            stamp_ns=now_ns,
            curvature=values["curvature"],
            speed=values["speed"],
        )

    def safe_command(self, now_ns: int) -> Message | None:
        """Every (curvature, speed) vetoed: stop."""
        return DriveCommand(
            source=self.name, seq=self.seq, stamp_ns=now_ns, curvature=0.0, speed=0.0
        )

    def speaks(self, msg: GridVotes) -> bool:  # type: ignore[override]
        return [msg.x, msg.y] == self.axes

    def accepts(self, space: object) -> str | None:
        mine = (
            isinstance(space, GridSpace) and [space_spec(space.x), space_spec(space.y)] == self.axes
        )
        return None if mine else f"votes over {space}, not arbiter {self.name!r}'s {self.grid}"
