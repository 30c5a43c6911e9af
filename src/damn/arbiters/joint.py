"""Joint curvature-speed arbitration (MOOS-IvP's joint decision space, on DAMN votes):
behaviors vote GridVotes over every (curvature, speed) pair, the core fuses them
(:func:`damn.fusion.fuse2d`) and sends one DriveCommand. Host it as
``core = "damn.arbiters.joint:JointCore"`` in an arbiter process named ``drive``."""

from __future__ import annotations

import numpy as np
from pydantic import Field

from damn.fusion import fuse2d
from damn.messages import DriveCommand, GridVotes, Pose2D, pack_f32, space_spec
from damn.spaces import GridSpace, curvature_space, speed_space

from .core import ArbiterCore, CoreConfig, Decision


class JointConfig(CoreConfig):
    """The grid (curvature bins by speed bins) and its smoothing, besides the weights."""

    curvature_bins: int = Field(51, ge=3, le=1000)
    max_curvature: float = Field(0.125, gt=0, allow_inf_nan=False)
    speed_bins: int = Field(16, ge=3, le=1000)
    max_speed: float = Field(1.5, gt=0, allow_inf_nan=False)
    smoothing_sigma_bins: float = Field(1.0, ge=0, allow_inf_nan=False)
    interpolate: bool = True


class JointCore(ArbiterCore):
    """Fuses GridVotes over curvature x speed; publishes a DriveCommand on ``cmd/<name>``."""

    vote_type = GridVotes
    command_type = DriveCommand
    config_type = JointConfig
    replayable = True  # a pure function of the store, the config, the time and the pose
    config: JointConfig

    def __init__(self, name: str, config: JointConfig | dict[str, object] | None = None) -> None:
        super().__init__(name, config)
        c = self.config
        self.grid = GridSpace(
            curvature_space(c.curvature_bins, c.max_curvature),
            speed_space(c.speed_bins, c.max_speed),
        )
        self.axes = [space_spec(self.grid.x), space_spec(self.grid.y)]

    def speaks(self, msg: GridVotes) -> bool:
        return [msg.x, msg.y] == self.axes

    def accepts(self, space: object) -> str | None:
        mine = (
            isinstance(space, GridSpace) and [space_spec(space.x), space_spec(space.y)] == self.axes
        )
        return None if mine else f"votes over {space}, not arbiter {self.name!r}'s {self.grid}"

    def decide(self, now_ns: int, pose: Pose2D | None) -> Decision:
        self.seq += 1
        entries, valid = self.entries(now_ns, pose)
        if not valid:
            rep = self.report(now_ns, "no_valid_votes", behaviors=entries, axes=self.axes)
            return Decision.single(self.name, None, rep, [])
        c, names = self.config, [n for n, *_ in valid]
        votes = np.stack([kept.msg.array() for _, kept, _ in valid])
        sigma, weights = c.smoothing_sigma_bins, [w for *_, w in valid]
        r = fuse2d(self.grid, votes, weights, sigma_bins=sigma, interpolate=c.interpolate)
        (k, v), (ik, iv) = r.command, r.peak_index
        cmd = DriveCommand(source=self.name, seq=self.seq, stamp_ns=now_ns, curvature=k, speed=v)
        rep = self.report(
            now_ns,
            "ok",
            behaviors=entries,
            axes=self.axes,
            weighted=pack_f32(r.weighted.ravel()),
            smoothed=pack_f32(r.smoothed.ravel()),
            chosen_index=[ik, iv],
            decision={"curvature": k, "speed": v},
            latency_s=self.latency(now_ns, names),
        )
        return Decision({self.name: cmd}, [rep], names)
