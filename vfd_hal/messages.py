"""The project's own messages: GLR samples, discontinuity lines, detection events.

Device samples live in `vfd_hal.types`; these are what the detector publishes. Their wire
layouts (`vfd_msgs/msg/*`, CDR in the ROS 2 style) are in `vfd_hal.codec` and
docs/readme/transport.md. `CameraInfo` carries an image's intrinsics on its own key, as in
ROS 2 (`sensor_msgs/msg/CameraInfo`), because `sensor_msgs/Image` has no room for them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from vfd_hal.types import CameraIntrinsics, Header

LineKind = Literal["detected", "tracked"]
EventKind = Literal["fused", "force_only"]
LINE_KINDS: tuple[str, ...] = ("detected", "tracked")
EVENT_KINDS: tuple[str, ...] = ("fused", "force_only")
SEVERITIES: tuple[str, ...] = ("info", "warning", "fatal")


def _vec(v, n: int | None, name: str) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64)
    if a.ndim != 1 or (n is not None and a.shape[0] != n):
        want = f"({n},)" if n is not None else "(N,)"
        raise ValueError(f"{name}: expected shape {want}, got {a.shape}")
    return a


def _kind(value: str, allowed: tuple[str, ...], name: str) -> str:
    if value not in allowed:
        raise ValueError(f"{name}: expected one of {allowed}, got {value!r}")
    return value


@dataclass(slots=True)
class GlrSample:
    """One GLR test output (paper §III): statistic, estimated jump time (s) and size.

    `jump` has one entry per filtered force component; `jump_time` is NaN when no jump is
    estimated. `alarm` is `glr > threshold`.
    """

    glr: float
    jump_time: float
    jump: np.ndarray
    alarm: bool
    threshold: float
    header: Header = field(default_factory=Header)

    def __post_init__(self) -> None:
        self.jump = _vec(self.jump, None, "GlrSample.jump")
        self.glr, self.jump_time = float(self.glr), float(self.jump_time)
        self.threshold, self.alarm = float(self.threshold), bool(self.alarm)


@dataclass(slots=True)
class LineObservation:
    """A discontinuity line in the image through p1 and p2 (pixels, (u, v)).

    `kind` is "detected" (found by the structured-light pipeline, paper §IV) or "tracked"
    (predicted from the previous line by the homography, paper §V). `valid` is False when
    no line exists in this frame (p1, p2 and residual are then meaningless).
    """

    p1: np.ndarray
    p2: np.ndarray
    kind: LineKind = "detected"
    valid: bool = True
    residual_px: float = 0.0
    header: Header = field(default_factory=Header)

    def __post_init__(self) -> None:
        self.p1 = _vec(self.p1, 2, "LineObservation.p1")
        self.p2 = _vec(self.p2, 2, "LineObservation.p2")
        self.kind = _kind(self.kind, LINE_KINDS, "LineObservation.kind")  # type: ignore[assignment]
        self.valid, self.residual_px = bool(self.valid), float(self.residual_px)


@dataclass(slots=True)
class DetectionEvent:
    """A detected discontinuity: "fused" (GLR alarm confirmed by the line) or "force_only".

    `position` is the tool position (m) in the world/base frame at `t_s`; `distance_px` is
    the image distance between the contact point and the line (NaN if there is no line).
    """

    kind: EventKind
    t_s: float
    glr: float
    jump: np.ndarray
    position: np.ndarray
    distance_px: float = float("nan")
    header: Header = field(default_factory=Header)

    def __post_init__(self) -> None:
        self.kind = _kind(self.kind, EVENT_KINDS, "DetectionEvent.kind")  # type: ignore[assignment]
        self.jump = _vec(self.jump, None, "DetectionEvent.jump")
        self.position = _vec(self.position, 3, "DetectionEvent.position")
        self.t_s, self.glr, self.distance_px = float(self.t_s), float(self.glr), float(
            self.distance_px)


@dataclass(slots=True)
class CameraInfo:
    """An image's intrinsics with a stamp, published beside the image (`camera/info`)."""

    intrinsics: CameraIntrinsics
    header: Header = field(default_factory=Header)


@dataclass(slots=True)
class ClockTick:
    """A lockstep tick (coordinator → node process) or its acknowledgement (node →
    coordinator): `header.stamp` is the simulated time of the tick, `header.frame_id` the
    node it is for. A negative stamp tells the node process to stop. `keys`/`counts`: how
    many messages the sender has put on each key so far; the receiver waits until it has
    them all (zenoh delivers large, fragmented messages on another thread, so arrival
    order alone does not say that)."""

    header: Header = field(default_factory=Header)
    keys: list[str] = field(default_factory=list)
    counts: list[int] = field(default_factory=list)

    def __post_init__(self) -> None:
        if len(self.keys) != len(self.counts):
            raise ValueError("ClockTick: keys and counts differ in length")


@dataclass(slots=True)
class RunEvent:
    """Something a node reports about the run: health (features acquired or lost, contact
    reached or lost, a pre-flight check), safety (a protective stop, an e-stop, a lost
    node) or a fault. `source` is the reporting node, `kind` a short machine-readable name
    (e.g. ``contact``, ``features_lost``, ``protective_stop``), `detail` a sentence for a
    person. A ``fatal`` event ends the run with the status named by `kind`."""

    source: str
    kind: str
    detail: str = ""
    severity: str = "info"
    header: Header = field(default_factory=Header)

    def __post_init__(self) -> None:
        self.severity = _kind(self.severity, SEVERITIES, "RunEvent.severity")

    @property
    def fatal(self) -> bool:
        return self.severity == "fatal"
