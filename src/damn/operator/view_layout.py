"""The Foxglove layout of ``damn view`` (layer 6): the scene beside the turn arbiter's votes.

``docs/foxglove-layout.json`` is :func:`write_layout` for the demo (``damn view
--write-layout``).
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from damn.extras import extra
from damn.operator.view_channels import topics

with extra("view", "damn view"):
    import foxglove.layouts as fl

__all__ = ["DEMO_BEHAVIORS", "layout", "layout_json", "write_layout"]


DEMO_BEHAVIORS = ("avoid", "back_out", "follow_road", "planner", "seek_goal")
"""The demo's turn behaviors, for the shipped layout."""


def layout(
    ns: str = "demo",
    *,
    turn: str = "turn",
    speed: str = "speed",
    behaviors: Iterable[str] = DEMO_BEHAVIORS,
) -> fl.Layout:
    """The Foxglove layout: the 3D scene beside the turn arbiter's votes (this cycle),
    the commands and each behavior's contribution over time, the mode, the last report."""
    own = topics(ns)
    votes = f"{own['votes']}/{turn}"
    names = list(behaviors)
    prefix = f"damn/{ns}"
    scene = fl.ThreeDeePanel(
        title="scene",
        config=fl.ThreeDeeConfig(
            follow_tf="base_link",
            follow_mode="follow-position",
            camera_state=fl.ThreeDeeCameraState(perspective=False, distance=35.0),
            topics={
                own["scene"]: fl.BaseRendererSceneUpdateTopicSettings(visible=True),
            },
        ),
    )
    curves = fl.PlotPanel(
        title=f"votes of '{turn}', this cycle",
        config=fl.PlotConfig(
            x_axis_val="currentCustom",
            x_axis_path=fl.PlotXAxisPath(value=f"{votes}.options[:]"),
            x_axis_label="curvature (1/m, + left)",
            min_y_value=-1.05,
            max_y_value=1.05,
            paths=[
                fl.PlotSeries(
                    value=f"{votes}.smoothed[:]", label="fused", line_size=3.0, color="#ffffff"
                ),
                *(fl.PlotSeries(value=f"{votes}.votes.{n}[:]", label=n) for n in names),
            ],
        ),
    )
    commands = fl.PlotPanel(
        title="commands",
        config=fl.PlotConfig(
            paths=[
                fl.PlotSeries(value=f"{prefix}/cmd/{turn}.curvature", label="curvature (1/m)"),
                fl.PlotSeries(value=f"{prefix}/cmd/{speed}.speed", label="speed (m/s)"),
            ],
        ),
    )
    shares = fl.PlotPanel(
        title="contribution to the chosen option",
        config=fl.PlotConfig(
            paths=[fl.PlotSeries(value=f"{votes}.contribution.{n}", label=n) for n in names]
        ),
    )
    modes = fl.StateTransitionsPanel(
        title="mode",
        config=fl.StateTransitionsConfig(
            paths=[
                fl.StateTransitionsSeries(value=f"{prefix}/mode.mode", label="mode"),
                fl.StateTransitionsSeries(value=f"{prefix}/report/{turn}.status", label=f"{turn}"),
            ]
        ),
    )
    report = fl.RawMessagesPanel(
        title=f"report/{turn}", config=fl.RawMessagesConfig(topic_path=f"{prefix}/report/{turn}")
    )
    right = fl.SplitContainer(
        direction="column",
        items=[
            fl.SplitItem(proportion=1.3, content=curves),
            fl.SplitItem(proportion=1, content=commands),
            fl.SplitItem(proportion=1, content=shares),
            fl.SplitItem(proportion=0.5, content=modes),
        ],
    )
    return fl.Layout(
        content=fl.SplitContainer(
            direction="row",
            items=[
                fl.SplitItem(proportion=1.6, content=scene),
                fl.SplitItem(proportion=1.2, content=right),
                fl.SplitItem(proportion=0.7, content=report),
            ],
        )
    )


def layout_json(**kwargs: Any) -> str:
    """:func:`layout` as indented JSON (what ``docs/foxglove-layout.json`` holds)."""
    return json.dumps(json.loads(layout(**kwargs).to_json()), indent=2) + "\n"


def write_layout(path: Path, **kwargs: Any) -> None:
    """Write :func:`layout_json` (same arguments as :func:`layout`) to ``path``."""
    Path(path).write_text(layout_json(**kwargs))
