"""What the coordinating process records of a run for the summary and the plots.

It listens on the bus like any other subscriber: detections, GLR samples, wrenches, tool
poses, lines and every node's run events (`vfd/<cell>/*/events`), so it works the same
whether the nodes run in this process or in others.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from vfd_hal.messages import DetectionEvent, GlrSample, LineObservation, RunEvent
from vfd_hal.transport import Bus, key
from vfd_hal.types import LaserState, Pose, Wrench


def event_dict(m: RunEvent) -> dict:
    t = m.header.stamp
    return {"t_s": round(t, 6) if math.isfinite(t) else None, "source": m.source,
            "kind": m.kind, "severity": m.severity, "detail": m.detail}


@dataclass
class Recorder:
    """What the coordinating process keeps for the summary and the plots."""

    events: list[DetectionEvent] = field(default_factory=list)
    glr: list[tuple[float, float, bool]] = field(default_factory=list)
    wrench: list[tuple[float, ...]] = field(default_factory=list)  # t, fx, fy, fz, tx, ty, tz
    path: list[tuple[float, float, float, float]] = field(default_factory=list)
    lines: list[LineObservation] = field(default_factory=list)
    run_events: list[dict] = field(default_factory=list)
    laser: list[tuple[float, bool]] = field(default_factory=list)  # t, on
    lock: threading.Lock = field(default_factory=threading.Lock)
    csv: Any = None  # a recording.CsvStream: wrench.csv written as the samples come
    on_fatal: Callable[[RunEvent], None] | None = None

    @property
    def fz(self) -> list[tuple[float, float]]:
        """(t, f_z) of every wrench sample."""
        return [(w[0], w[3]) for w in self.wrench]

    def attach(self, bus: Bus, cell: str) -> None:
        def on_event(m: DetectionEvent) -> None:
            with self.lock:
                self.events.append(m)

        def on_glr(m: GlrSample) -> None:
            with self.lock:
                self.glr.append((m.header.stamp, m.glr, m.alarm))

        def on_wrench(m: Wrench) -> None:
            row = (m.header.stamp, *m.force.tolist(), *m.torque.tolist())
            with self.lock:
                self.wrench.append(row)
            if self.csv is not None:
                self.csv.write(row)

        def on_pose(m: Pose) -> None:
            with self.lock:
                self.path.append((m.header.stamp, *map(float, m.position)))

        def on_line(m: LineObservation) -> None:
            with self.lock:
                self.lines.append(m)

        def on_run_event(m: RunEvent) -> None:
            with self.lock:
                self.run_events.append(event_dict(m))
            if m.fatal and self.on_fatal is not None:
                self.on_fatal(m)

        def on_laser(m: LaserState) -> None:
            with self.lock:
                self.laser.append((m.header.stamp, bool(m.on)))

        bus.subscribe(f"vfd/{cell}/*/events", RunEvent, on_run_event)
        bus.subscribe(key(cell, "laser", "state"), LaserState, on_laser)
        bus.subscribe(key(cell, "detector", "event"), DetectionEvent, on_event)
        bus.subscribe(key(cell, "detector", "glr"), GlrSample, on_glr)
        bus.subscribe(key(cell, "ft", "wrench"), Wrench, on_wrench)
        bus.subscribe(key(cell, "arm", "pose"), Pose, on_pose)
        bus.subscribe(key(cell, "detector", "line"), LineObservation, on_line)
