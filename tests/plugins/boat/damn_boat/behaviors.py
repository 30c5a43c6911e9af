"""Two helm behaviors over heading x speed (no sensor: a bearing to hold, a shoal to keep
off), written against damn's public API only."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

import damn_boat  # noqa: F401 - registers the heading kind
from damn.behavior import Behavior, Inputs


def _angle(a: NDArray[np.float64]) -> NDArray[np.float64]:
    """Angles wrapped to [-pi, pi)."""
    return np.asarray((a + math.pi) % (2 * math.pi) - math.pi, dtype=np.float64)


class HoldBearing(Behavior[NDArray[np.float64]]):
    """Prefers ``bearing`` (rad) at ``cruise`` (m/s): a Gaussian bump over both axes,
    widths ``width_rad`` and ``width_mps``."""

    default_arbiter = "helm"

    def __init__(
        self,
        name: str,
        *,
        bearing: float = 0.0,
        cruise: float = 2.0,
        width_rad: float = 0.5,
        width_mps: float = 1.0,
        **kwargs: Any,
    ) -> None:
        super().__init__(name, **kwargs)
        heading, speed = self.space.mesh
        dh = _angle(heading - bearing)
        self._votes = (
            2 * np.exp(-(dh**2) / (2 * width_rad**2) - (speed - cruise) ** 2 / (2 * width_mps**2))
            - 1
        )

    def vote(self, inputs: Inputs) -> NDArray[np.float64]:
        return self._votes


class AvoidShoal(Behavior[NDArray[np.float64]]):
    """Votes -1 for headings within ``half_width_rad`` of a shoal's bearing, at any speed,
    and 0 elsewhere."""

    default_arbiter = "helm"

    def __init__(
        self, name: str, *, shoal: float = 0.3, half_width_rad: float = 0.35, **kwargs: Any
    ) -> None:
        super().__init__(name, **kwargs)
        heading, _ = self.space.mesh
        self._votes = np.where(np.abs(_angle(heading - shoal)) <= half_width_rad, -1.0, 0.0)

    def vote(self, inputs: Inputs) -> NDArray[np.float64]:
        return self._votes
