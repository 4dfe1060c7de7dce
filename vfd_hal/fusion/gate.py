"""Fusion gate (paper §V): a force (GLR) alarm is a detection only near the predicted line.

The paper activates the GLR test "at the moment in which p_c arrives to the discontinuity
line": p_c is the tool's contact point, fixed in the image (px), and the line is the laser's
discontinuity line moved from frame to frame by `vfd_hal.fusion.tracking.LineTracker`. Here
the GLR runs all the time (its alarms are always reported as `force_only_alarm`, so users see
what fusion removed) and the gate decides which alarms become detections.

Decision rule (what the paper leaves open, and why):

* distance: point-to-line distance from p_c to the tracked line (px), or, with
  `segment=True`, to the segment p1–p2 extended by `segment_margin_px` at each end (the laser
  only saw the discontinuity over the extent of the rings);
* time: the GLR crosses U some samples after the tool met the discontinuity, and meanwhile
  the (predicted) line has moved on. So an alarm at time t is accepted if the line was within
  `distance_px` of p_c at any time in [τ − time_tolerance_s, t], where τ is the GLR's
  estimated jump time (`use_jump_time=True`, clipped to `max_lookback_s` before t), or in
  [t − time_tolerance_s, t] without it. The line state is held between updates (piecewise
  constant), and a sign change of the signed distance between two consecutive updates counts
  as a crossing (distance 0): a fast line can jump over p_c between frames.

The alarm argument of `update` is duck-typed (`GlrSampleLike`): anything with `glr`, and
optionally `jump_time` (s), `jump` (N) and `alarm` (bool; False means "not an alarm", so the
detector's every sample may be passed). `vfd_hal.fusion.force.GlrSample` fits.
"""

from __future__ import annotations

import bisect
import math
from collections import deque
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from pydantic import BaseModel, ConfigDict, Field


class GlrSampleLike(Protocol):
    """The part of a GLR sample the gate reads."""

    glr: float


class GateConfig(BaseModel):
    """Where and when a GLR alarm counts as a detection. Units in the field names."""

    model_config = ConfigDict(extra="forbid")

    distance_px: float = Field(8.0, gt=0, description="max distance p_c ↔ line, px")
    segment: bool = Field(False, description="measure to the segment, not the infinite line")
    segment_margin_px: float = Field(0.0, ge=0, description="segment extension at each end, px")
    time_tolerance_s: float = Field(0.02, ge=0, description="slack before the jump time, s")
    use_jump_time: bool = Field(True, description="look back to the GLR's jump-time estimate")
    max_lookback_s: float = Field(0.5, gt=0, description="longest look-back from an alarm, s")
    max_crossing_px: float = Field(
        40.0, gt=0, description="a sign change of the p_c ↔ line distance between two updates "
        "counts as the line crossing p_c only if the line moved less than this, px")
    max_tool_distance_m: float = Field(
        0.01, gt=0, description="a detection also needs the tool (its measured pose) within "
        "this distance of the pooled laser line in the work plane: the image-space rule alone "
        "passes an alarm far from the line when the camera tilts it under p_c, m")
    zone_threshold_fraction: float = Field(
        1.0, gt=0, le=1, description="where p_c is on a pooled laser line, a GLR above this "
        "fraction of U is a detection (1: U itself, the paper's single threshold)")


@dataclass(frozen=True, slots=True)
class GateDecision:
    """What the gate made of one update. `force_only_alarm` is True for every GLR alarm;
    `detection` for those that passed the gate; `rejected` for those fusion removed."""

    t: float
    detection: bool
    force_only_alarm: bool
    distance_px: float | None          # p_c ↔ current line (None: no line)
    near_line: bool                    # distance_px ≤ distance_px threshold now
    window_distance_px: float | None   # closest approach within the alarm's time window
    glr: float | None = None
    jump_time: float | None = None
    jump: float | None = None
    crossing_t: float | None = None    # when the line was closest to p_c in the window (s)

    @property
    def rejected(self) -> bool:
        return self.force_only_alarm and not self.detection


def signed_distance(p_c, p1, p2) -> float:
    """Signed distance (px) of p_c from the line p1→p2 (positive on the left, image axes)."""
    d = np.asarray(p2, float) - np.asarray(p1, float)
    norm = math.hypot(d[0], d[1])
    if norm < 1e-12:
        raise ValueError(f"line: end points coincide ({p1}, {p2})")
    r = np.asarray(p_c, float) - np.asarray(p1, float)
    return float(d[0] * r[1] - d[1] * r[0]) / norm


def _finite2(p: np.ndarray) -> bool:
    """Both coordinates of a 2-vector finite (np.all(np.isfinite(p)) costs ~4 µs; this
    runs per force sample)."""
    return math.isfinite(p[0]) and math.isfinite(p[1])


def _measure(p_c: np.ndarray, line, cfg: GateConfig) -> tuple[float, float, bool]:
    """(distance, signed line distance, foot of the perpendicular within the extent)."""
    p1, p2 = (np.asarray(p, dtype=np.float64) for p in line)
    if p1.shape != (2,) or p2.shape != (2,) or not _finite2(p1) or not _finite2(p2):
        raise ValueError(f"line: expected two finite pixel points, got {line!r}")
    # The signed distance feeds the crossing test, so it must not depend on which end the
    # line finder calls p1: orient every line the same way (direction with v ≥ 0).
    d = p2 - p1
    if d[1] < 0 or (d[1] == 0 and d[0] < 0):
        p1, p2 = p2, p1
    s = signed_distance(p_c, p1, p2)
    if not cfg.segment:
        return abs(s), s, True
    d = p2 - p1
    length = float(np.hypot(*d))
    u = float((p_c - p1) @ d) / length           # along-line coordinate, px from p1
    lo, hi = -cfg.segment_margin_px, length + cfg.segment_margin_px
    if lo <= u <= hi:
        return abs(s), s, True
    end = p1 + d / length * (lo if u < lo else hi)
    return float(np.hypot(*(p_c - end))), s, False


class FusionGate:
    """Call `update` once per force sample (or per alarm check) with the current line."""

    def __init__(self, config: GateConfig | None = None) -> None:
        self.config = config or GateConfig()
        # (t, distance, signed distance, inside extent); None distance: no line at that time.
        self._history: deque[tuple[float, float | None, float, bool]] = deque()
        self.alarms = 0
        self.detections = 0

    def reset(self) -> None:
        self._history.clear()
        self.alarms = self.detections = 0

    def update(self, t: float, alarm: GlrSampleLike | None, line, p_c) -> GateDecision:
        """Record the line at time t (s) and judge `alarm` (None or a GLR sample).

        line: (p1, p2) pixel points of the tracked line, or None (no line known);
        p_c: the tool's contact point in the image (px).
        """
        cfg = self.config
        t = float(t)
        if not math.isfinite(t):
            raise ValueError(f"t: not finite ({t})")
        if self._history and t < self._history[-1][0]:
            raise ValueError(f"t: time went backwards ({t} < {self._history[-1][0]})")
        pc = np.asarray(p_c, dtype=np.float64)
        if pc.shape != (2,) or not _finite2(pc):
            raise ValueError(f"p_c: expected a finite pixel point (u, v), got {p_c!r}")

        if line is None:
            dist, rec = None, (t, None, 0.0, False)
        else:
            dist, signed, inside = _measure(pc, line, cfg)
            rec = (t, dist, signed, inside)
        self._history.append(rec)
        self._trim(t)
        near = dist is not None and dist <= cfg.distance_px

        is_alarm = alarm is not None and bool(getattr(alarm, "alarm", True))
        if not is_alarm:
            return GateDecision(t, False, False, dist, near, None)

        jump_time = _finite_or_none(getattr(alarm, "jump_time", None))
        start = t - cfg.time_tolerance_s
        if cfg.use_jump_time and jump_time is not None and jump_time <= t:
            start = min(start, jump_time - cfg.time_tolerance_s)
        start = max(start, t - cfg.max_lookback_s)
        closest, t_closest = self._closest(start)
        detection = closest is not None and closest <= cfg.distance_px
        self.alarms += 1
        self.detections += int(detection)
        return GateDecision(t, detection, True, dist, near, closest,
                            _finite_or_none(getattr(alarm, "glr", None)), jump_time,
                            _finite_or_none(getattr(alarm, "jump", None)), t_closest)

    def _trim(self, t: float) -> None:
        # Keep one record older than the look-back: it holds the line state at the window start.
        horizon = t - self.config.max_lookback_s
        h = self._history
        while len(h) > 1 and h[1][0] <= horizon:
            h.popleft()

    def _closest(self, start: float) -> tuple[float | None, float | None]:
        """Smallest p_c ↔ line distance over [start, now] and when it was reached; a
        crossing between two line states counts as distance 0, at the time interpolated
        between the two states' start times (the line held in between)."""
        recs = self._history
        times = [r[0] for r in recs]
        # The last record at or before `start` holds the line state at `start`.
        k = max(bisect.bisect_right(times, start) - 1, 0)
        best: float | None = None
        best_t: float | None = None
        state_t = recs[k][0]  # when the line took the state of the previous record
        for j in range(k, len(recs)):
            t_j, dist, signed, inside = recs[j]
            if j > k and (dist != recs[j - 1][1] or signed != recs[j - 1][2]):
                prev_state_t, state_t = state_t, t_j
            else:
                prev_state_t = None
            if dist is None:
                continue
            if best is None or dist < best:
                best, best_t = dist, state_t
            if j > k and prev_state_t is not None:
                _, pdist, psigned, pinside = recs[j - 1]
                # a crossing between two updates, not a line that turned through horizontal
                # (where the orientation above flips) or was replaced by a far one
                if (pdist is not None and pinside and inside and psigned * signed < 0
                        and abs(psigned) + abs(signed) <= self.config.max_crossing_px):
                    a = abs(psigned) / (abs(psigned) + abs(signed))
                    return 0.0, prev_state_t + a * (t_j - prev_state_t)
        return best, best_t


def _finite_or_none(x) -> float | None:
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None
