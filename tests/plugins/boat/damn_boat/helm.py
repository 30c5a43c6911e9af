"""The helm core: heading x speed votes fused with the heading axis circular.

Heading options are ``n`` evenly spaced angles from ``lo`` to ``hi`` that close the
circle (``hi + step`` is ``lo + 2 pi``), so smoothing along heading wraps around
instead of replicating the end options, and a peak next to the seam interpolates
across it. Speed (m/s) is an ordinary axis. Publishes a damn ``Command`` with
``{"heading": rad, "speed": m/s}`` on ``cmd/<name>``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from pydantic import model_validator

import damn_boat  # noqa: F401 - registers the heading kind
from damn.arbiters.space import SpaceConfig, SpaceCore
from damn.fusion import FusionResultND, interpolate_peak_nd, smooth_nd, weighted_sum


class HelmConfig(SpaceConfig):
    """A SpaceConfig whose first axis is a full circle of headings."""

    @model_validator(mode="after")
    def _circle(self) -> HelmConfig:
        h = self.space[0]
        if h.kind != "heading":
            raise ValueError(f"the first axis must be heading, got {h.kind!r}")
        step = (h.hi - h.lo) / (h.n - 1)
        if not math.isclose(h.hi - h.lo + step, 2 * math.pi, rel_tol=1e-6):
            raise ValueError("the heading axis must close the circle: hi - lo + step == 2 pi")
        return self


class HelmCore(SpaceCore):
    """SpaceCore with circular smoothing and interpolation along heading."""

    config_type = HelmConfig

    def fuse(
        self,
        votes: np.ndarray[Any, Any],
        weights: list[float],
        veto: np.ndarray[Any, Any] | None = None,
    ) -> FusionResultND:
        shape = self.space.shape
        fused = weighted_sum(votes.reshape(len(weights), -1), weights).reshape(shape)
        sigmas = self.sigma if isinstance(self.sigma, tuple) else (self.sigma,) * len(shape)
        # Wrap the heading axis: smooth three turns side by side, keep the middle one.
        n = shape[0]
        tiled = np.concatenate([fused, fused, fused], axis=0)
        smoothed = np.ascontiguousarray(smooth_nd(tiled, sigmas)[n : 2 * n])
        # A vetoed option is never the peak (-inf), nor moves the offset (its parabola has none).
        choose = smoothed if veto is None else np.where(veto, -np.inf, smoothed)
        peak = interpolate_peak_nd(np.concatenate([choose[-1:], choose, choose[:1]]))
        index = (peak.index[0] - 1) % n, *peak.index[1:]
        position = list(peak.position)
        position[0] -= 1.0
        if not self.config.interpolate:
            position = [float(i) for i in index]
        h = self.space.axes[0]
        heading = h.lo + (h.hi - h.lo) * (position[0] / (n - 1))
        heading = (heading + math.pi) % (2 * math.pi) - math.pi
        rest = tuple(a.value_at(f) for a, f in zip(self.space.axes[1:], position[1:], strict=True))
        fused.flags.writeable = False
        smoothed.flags.writeable = False
        return FusionResultND(
            weighted=fused,
            smoothed=smoothed,
            peak_index=index,
            peak_position=tuple(position),
            command=(heading, *rest),
            score=float(smoothed[index]),
        )
