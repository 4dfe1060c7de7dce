"""Foxglove messages for the live view: image annotations and the 3-D scene (pure builders).

The camera image gets the structured-light pipeline drawn in (paper §IV): the ring
poly-lines (cyan), their interest points (yellow), the discontinuity line from the bus
(`detector/line`: green when detected, orange when tracked, paper §V) and the contact point
p_c (red circle). The 3-D scene (frame `world`): the tool path, the tool, the detections
(fused: green, force-only: orange) and the ground truth where a scenario is known.

Message types: the Foxglove well-known schemas (`foxglove.ImageAnnotations`,
`foxglove.SceneUpdate`, `foxglove.Log`) as the foxglove-sdk builds them
(https://docs.foxglove.dev/docs/visualization/message-schemas).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from foxglove.messages import (
    CircleAnnotation,
    Color,
    CubePrimitive,
    ImageAnnotations,
    LinePrimitive,
    LinePrimitiveLineType,
    Point2,
    Point3,
    PointsAnnotation,
    PointsAnnotationType,
    Pose,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    SpherePrimitive,
    TextAnnotation,
    TextPrimitive,
    Timestamp,
    Vector3,
)

from vfd_hal.fusion.light import LightResult
from vfd_hal.messages import DetectionEvent, LineObservation

WORLD = "world"
CYAN, YELLOW, GREEN, ORANGE, RED, GREY, BLUE = (
    Color(r=0.0, g=0.9, b=1.0, a=0.9), Color(r=1.0, g=0.9, b=0.0, a=1.0),
    Color(r=0.1, g=0.9, b=0.2, a=1.0), Color(r=1.0, g=0.55, b=0.0, a=1.0),
    Color(r=1.0, g=0.1, b=0.1, a=1.0), Color(r=0.6, g=0.6, b=0.6, a=0.8),
    Color(r=0.2, g=0.5, b=1.0, a=1.0))
EVENT_COLORS = {"fused": GREEN, "force_only": ORANGE}


def timestamp(ns: int) -> Timestamp:
    ns = max(0, int(ns))
    return Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)


def _p2(p) -> Point2:
    return Point2(x=float(p[0]), y=float(p[1]))


def _p3(p) -> Point3:
    return Point3(x=float(p[0]), y=float(p[1]), z=float(p[2]))


def _at(p) -> Pose:
    return Pose(position=Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2])),
                orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))


def image_annotations(stamp_ns: int, result: LightResult | None,
                      line: LineObservation | None, p_c: np.ndarray | None,
                      glr: float | None = None, threshold: float | None = None
                      ) -> ImageAnnotations:
    """The annotations of one camera frame (pixel coordinates, as the image)."""
    ts = timestamp(stamp_ns)
    points: list[PointsAnnotation] = []
    circles: list[CircleAnnotation] = []
    texts: list[TextAnnotation] = []
    if result is not None:
        for pl in result.polylines:
            kind = PointsAnnotationType.LineLoop if pl.closed else PointsAnnotationType.LineStrip
            points.append(PointsAnnotation(timestamp=ts, type=kind,
                                           points=[_p2(p) for p in pl.points],
                                           outline_color=CYAN, thickness=1.0))
        if len(result.interest_points):
            points.append(PointsAnnotation(
                timestamp=ts, type=PointsAnnotationType.Points,
                points=[_p2(p) for p in result.interest_points], outline_color=YELLOW,
                fill_color=YELLOW, thickness=4.0))
    if line is not None and line.valid:
        color = GREEN if line.kind == "detected" else ORANGE
        points.append(PointsAnnotation(timestamp=ts, type=PointsAnnotationType.LineList,
                                       points=[_p2(line.p1), _p2(line.p2)],
                                       outline_color=color, thickness=2.0))
        texts.append(TextAnnotation(timestamp=ts, position=_p2(line.p1), text=line.kind,
                                    font_size=10.0, text_color=color))
    if p_c is not None:
        circles.append(CircleAnnotation(timestamp=ts, position=_p2(p_c), diameter=8.0,
                                        thickness=2.0, outline_color=RED))
    if glr is not None and threshold is not None:
        texts.append(TextAnnotation(timestamp=ts, position=Point2(x=4.0, y=12.0),
                                    text=f"GLR {glr:.0f} / U {threshold:.0f}", font_size=10.0,
                                    text_color=RED if glr > threshold else GREY))
    return ImageAnnotations(circles=circles, points=points, texts=texts)


def scene_update(stamp_ns: int, path: Sequence[np.ndarray], events: Sequence[DetectionEvent],
                 truth: Sequence[dict]) -> SceneUpdate:
    """The whole 3-D scene (entities replace their namesakes in the panel)."""
    ts = timestamp(stamp_ns)
    entities = []
    if len(path) >= 2:
        entities.append(SceneEntity(
            timestamp=ts, frame_id=WORLD, id="tool_path",
            lines=[LinePrimitive(type=LinePrimitiveLineType.LineStrip, thickness=2.0,
                                 scale_invariant=True, points=[_p3(p) for p in path],
                                 color=BLUE)]))
    if len(path):
        entities.append(SceneEntity(
            timestamp=ts, frame_id=WORLD, id="tool",
            spheres=[SpherePrimitive(pose=_at(path[-1]), size=Vector3(x=0.004, y=0.004,
                                                                      z=0.004), color=RED)]))
    for i, e in enumerate(events):
        size = 0.006 if e.kind == "fused" else 0.003
        entities.append(SceneEntity(
            timestamp=ts, frame_id=WORLD, id=f"detection/{i}",
            spheres=[SpherePrimitive(pose=_at(e.position), size=Vector3(x=size, y=size, z=size),
                                     color=EVENT_COLORS[e.kind])],
            texts=[TextPrimitive(pose=_at(e.position + np.array([0.0, 0.0, 0.008])),
                                 billboard=True, font_size=12.0, scale_invariant=True,
                                 color=EVENT_COLORS[e.kind],
                                 text=f"{e.kind} t={e.t_s:.3f} s GLR {e.glr:.0f}")]))
    for i, g in enumerate(truth):
        entities.append(SceneEntity(
            timestamp=ts, frame_id=WORLD, id=f"ground_truth/{i}",
            cubes=[CubePrimitive(pose=_at(g["position_m"]),
                                 size=Vector3(x=0.003, y=0.003, z=0.003), color=GREY)]))
    return SceneUpdate(entities=entities)
