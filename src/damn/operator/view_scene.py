"""The view's scene: what :mod:`damn.operator.scene` computes, as Foxglove messages (layer 6).

:class:`SceneState` holds the newest of each input; :func:`scene_update` draws it as
one ``foxglove.SceneUpdate``. :func:`yaw_quaternion` and :func:`foxglove_timestamp`
are the conversions the view's transform channel shares with the scene.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

from damn.camera import HeadModel
from damn.clock import NS
from damn.extras import extra
from damn.messages import ArbiterReport, HeadState, Pose2D, RangeScan, unpack_f32
from damn.operator.scene import (
    Trajectory,
    arc,
    footprint_world,
    scan_world,
    to_world,
    vote_color,
)

with extra("view", "damn view"):
    from foxglove.messages import (
        ArrowPrimitive,
        Color,
        CubePrimitive,
        KeyValuePair,
        LinePrimitive,
        LinePrimitiveLineType,
        Point3,
        Pose,
        Quaternion,
        SceneEntity,
        SceneUpdate,
        TextPrimitive,
        Timestamp,
        TriangleListPrimitive,
        Vector3,
    )

__all__ = ["SceneState", "foxglove_timestamp", "scene_update", "yaw_quaternion"]


@dataclass
class SceneState:
    """What the scene is drawn from: the newest of each input."""

    pose: Pose2D | None = None
    trajectory: Trajectory = field(default_factory=Trajectory)
    scan: RangeScan | None = None
    turn: ArbiterReport | None = None
    head: HeadState | None = None
    mode: str = ""


def yaw_quaternion(theta: float) -> Quaternion:
    """The rotation by ``theta`` (rad, counterclockwise) about the z axis."""
    return Quaternion(x=0.0, y=0.0, z=math.sin(theta / 2), w=math.cos(theta / 2))


def _pose(x: float, y: float, z: float = 0.0, theta: float = 0.0) -> Pose:
    return Pose(position=Vector3(x=x, y=y, z=z), orientation=yaw_quaternion(theta))


def _color(rgba: tuple[float, float, float, float]) -> Color:
    return Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3])


def _points(xy: Iterable[Any], z: float) -> list[Point3]:
    return [Point3(x=float(p[0]), y=float(p[1]), z=z) for p in xy]


def foxglove_timestamp(ns: int) -> Timestamp:
    """A Foxglove timestamp of ``ns`` (ns since the Unix epoch)."""
    return Timestamp(sec=ns // NS, nsec=ns % NS)


def scene_update(
    st: SceneState, *, head_model: HeadModel | None, arc_length_m: float, now_ns: int
) -> SceneUpdate:
    """The scene as one ``foxglove.SceneUpdate`` (entities ``vehicle``, ``trajectory``,
    ``obstacles``, ``arcs``, ``camera``; each only once its input exists)."""
    ents: list[SceneEntity] = []
    frame = st.pose.frame if st.pose is not None else "odom"
    ts = foxglove_timestamp(now_ns)
    if st.pose is not None:
        p = st.pose
        label = f"{st.mode or '-'}"
        if st.turn is not None and st.turn.command is not None:
            label += f"  k={st.turn.command:+.3f}"
        ents.append(
            SceneEntity(
                timestamp=ts,
                frame_id=frame,
                id="vehicle",
                cubes=[
                    CubePrimitive(
                        pose=_pose(p.x, p.y, 0.25, p.theta),
                        size=Vector3(x=1.0, y=0.7, z=0.5),
                        color=Color(r=0.15, g=0.45, b=0.9, a=0.9),
                    )
                ],
                arrows=[
                    ArrowPrimitive(
                        pose=_pose(p.x, p.y, 0.55, p.theta),
                        shaft_length=0.7,
                        shaft_diameter=0.06,
                        head_length=0.25,
                        head_diameter=0.18,
                        color=Color(r=1.0, g=1.0, b=1.0, a=1.0),
                    )
                ],
                texts=[
                    TextPrimitive(
                        pose=_pose(p.x, p.y, 1.2),
                        billboard=True,
                        font_size=14.0,
                        scale_invariant=True,
                        color=Color(r=1.0, g=1.0, b=1.0, a=1.0),
                        text=label,
                    )
                ],
            )
        )
    if len(st.trajectory.points) >= 2:
        ents.append(
            SceneEntity(
                timestamp=ts,
                frame_id=frame,
                id="trajectory",
                lines=[
                    LinePrimitive(
                        type=LinePrimitiveLineType.LineStrip,
                        thickness=0.06,
                        points=_points(st.trajectory.points, 0.02),
                        color=Color(r=0.3, g=0.8, b=1.0, a=1.0),
                    )
                ],
            )
        )
    if st.scan is not None:
        hits = scan_world(st.scan)
        ents.append(
            SceneEntity(
                timestamp=ts,
                frame_id=st.scan.pose.frame,
                id="obstacles",
                cubes=[
                    CubePrimitive(
                        pose=_pose(float(x), float(y), 0.15),
                        size=Vector3(x=0.12, y=0.12, z=0.3),
                        color=Color(r=0.95, g=0.35, b=0.2, a=0.9),
                    )
                    for x, y in hits
                ],
            )
        )
    rep = st.turn
    origin = rep.pose if rep is not None and rep.pose is not None else st.pose
    if rep is not None and rep.space is not None and origin is not None:
        sp = rep.space
        fused = unpack_f32(rep.smoothed) if rep.smoothed else None
        lines = []
        for i in range(sp.n):
            k = sp.lo + i * (sp.hi - sp.lo) / (sp.n - 1)
            v = float(fused[i]) if fused is not None and i < fused.size else math.nan
            chosen = i == rep.chosen_bin
            lines.append(
                LinePrimitive(
                    type=LinePrimitiveLineType.LineStrip,
                    thickness=0.09 if chosen else 0.025,
                    points=_points(
                        to_world(arc(k, arc_length_m), origin), 0.05 if chosen else 0.04
                    ),
                    color=Color(r=1.0, g=1.0, b=0.2, a=1.0)
                    if chosen
                    else _color(vote_color(v, 0.85)),
                )
            )
        ents.append(
            SceneEntity(
                timestamp=ts,
                frame_id=origin.frame,
                id="arcs",
                lines=lines,
                metadata=[  # which cycle drew them (shown by Foxglove on hover)
                    KeyValuePair(key="arbiter", value=rep.arbiter),
                    KeyValuePair(key="seq", value=str(rep.seq)),
                    KeyValuePair(
                        key="command", value="" if rep.command is None else repr(rep.command)
                    ),
                ],
            )
        )
    if st.head is not None and head_model is not None and st.pose is not None:
        fp = footprint_world(head_model, st.head, st.pose)
        cx, cy = float(fp[:, 0].mean()), float(fp[:, 1].mean())
        tri: list[Point3] = []
        for j in range(len(fp)):  # a fan around the centroid
            a, b = fp[j], fp[(j + 1) % len(fp)]
            tri += [Point3(x=cx, y=cy, z=0.01), *_points([a, b], 0.01)]
        ents.append(
            SceneEntity(
                timestamp=ts,
                frame_id=frame,
                id="camera",
                triangles=[
                    TriangleListPrimitive(points=tri, color=Color(r=1.0, g=0.6, b=0.1, a=0.25))
                ],
                lines=[
                    LinePrimitive(
                        type=LinePrimitiveLineType.LineLoop,
                        thickness=0.04,
                        points=_points(fp, 0.02),
                        color=Color(r=1.0, g=0.6, b=0.1, a=0.9),
                    )
                ],
            )
        )
    return SceneUpdate(entities=ents)
