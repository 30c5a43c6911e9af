"""Teleoperation as behaviors: the operator's wishes become votes, not commands.

An operator's :class:`~damn.messages.TeleopCommand` (desired curvature and speed) is turned
into votes, so obstacle avoidance and the speed limits still have their say while a person
drives. Freshness is judged on the node's clock: a command older than ``timeout_s`` (the
operator stopped sending) means no opinion.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from behaviors.seek_goal import clip_to_space, default_bump_width, positive
from damn import Inputs, SpeedBehavior, TurnBehavior, bump
from damn.clock import NS
from damn.messages import TeleopCommand


def fresh_command(inputs: Inputs, now_ns: int, timeout_s: float) -> TeleopCommand | None:
    """The latest operator command if it is at most ``timeout_s`` old (or at most that far in
    the future, to tolerate small clock offsets) at ``now_ns``, else None."""
    cmd = inputs.get("teleop")
    if not isinstance(cmd, TeleopCommand):
        return None
    if abs(now_ns - cmd.stamp_ns) > timeout_s * NS:
        return None
    return cmd


class Teleop(TurnBehavior):
    """Votes a Gaussian bump around the operator's requested curvature while it is fresh.

    Input: ``TeleopCommand`` on ``damn/<ns>/teleop/<operator>``. The requested curvature is
    clipped into the turn space. When there is no command, or the last one is older than
    ``timeout_s`` on the node clock (``clock.now_ns() - cmd.stamp_ns``), votes None.

    Params:
        operator: the operator's name (key chunk), default ``"operator"``.
        timeout_s: how long a command stays valid (s), default 0.5.
        width: bump width (1/m); default ``0.15 * max_curvature`` -- narrower than the
            autonomous behaviors', an operator means the arc they ask for.
        bins, max_curvature, rate_hz (default 10 Hz), ttl_s, ... : see TurnBehavior.
    """

    def __init__(
        self,
        name: str,
        *,
        operator: str = "operator",
        timeout_s: float = 0.5,
        width: float | None = None,
        **kwargs: Any,
    ) -> None:
        super().__init__(name, **kwargs)
        self.operator = operator
        self.timeout_s = positive(timeout_s, "timeout_s")
        self.width = default_bump_width(
            self.space, 0.15 * self.space.hi if width is None else width
        )

    def inputs(self) -> dict[str, tuple[str, Any]]:
        return {**super().inputs(), "teleop": (self.topics.teleop(self.operator), TeleopCommand)}

    def vote(self, inputs: Inputs) -> NDArray[np.float64] | None:
        cmd = fresh_command(inputs, self.clock.now_ns(), self.timeout_s)
        if cmd is None:
            return None
        return bump(self.space, clip_to_space(self.space, cmd.curvature), self.width)


class TeleopSpeed(SpeedBehavior):
    """Accepts at most the operator's requested speed while the command is fresh.

    Votes ``clip(cmd.speed, 0, max_speed)`` m/s (a reverse request counts as 0: stop) while
    the last ``TeleopCommand`` is at most ``timeout_s`` old on the node clock; else None.

    Params:
        operator: the operator's name (key chunk), default ``"operator"``.
        timeout_s: how long a command stays valid (s), default 0.5.
        bins, max_speed (m/s), rate_hz (default 10 Hz), ttl_s, ... : see SpeedBehavior.
    """

    def __init__(
        self, name: str, *, operator: str = "operator", timeout_s: float = 0.5, **kwargs: Any
    ) -> None:
        super().__init__(name, **kwargs)
        self.operator = operator
        self.timeout_s = positive(timeout_s, "timeout_s")

    def inputs(self) -> dict[str, tuple[str, Any]]:
        return {**super().inputs(), "teleop": (self.topics.teleop(self.operator), TeleopCommand)}

    def vote(self, inputs: Inputs) -> float | None:
        cmd = fresh_command(inputs, self.clock.now_ns(), self.timeout_s)
        if cmd is None or not math.isfinite(cmd.speed):
            return None
        return float(min(max(cmd.speed, 0.0), self.space.hi))
