"""Figure 5: the picture draws the trajectory the path arbiter chose."""

from __future__ import annotations

import numpy as np
import pytest

from damn.figure5 import POSE, compute_figure5

pytestmark = pytest.mark.unit


def test_the_drawn_path_is_the_chosen_swerve() -> None:
    """The scene's winner is a swerve-and-return; the drawn path is that candidate's
    rollout (the one of maximum expected utility), not the plain arc at its curvature."""
    r = compute_figure5()
    assert r.decision["swerve"] == 1.0
    win = int(np.argmax(r.eu))
    assert win >= len(r.core.arcs)  # a swerve candidate
    assert r.core.swerves[win - len(r.core.arcs)] == pytest.approx(r.command.curvature)
    np.testing.assert_allclose(r.path, r.candidates[win])
    arc = r.candidates[int(np.argmin(np.abs(r.core.arcs - r.command.curvature)))]
    assert float(np.abs(r.path - arc).max()) > 1.0  # the plain arc runs elsewhere (m)
    # The swerve returns to the road (y = 0, 4 m wide): it ends within a metre of it.
    assert abs(float(r.path[-1, 1])) < 1.0
    assert r.path[0] == pytest.approx([POSE.x, POSE.y], abs=0.6)
