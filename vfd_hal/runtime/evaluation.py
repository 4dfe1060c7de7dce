"""Scoring detections against the scenario's ground truth.

A detection is a true positive when it lies within `match_distance_mm` (in the base plane)
of a ground-truth crossing that no earlier detection has claimed; every other detection is a
false positive; every unclaimed ground-truth point is a false negative. Localisation error
is the in-plane distance of each true positive to its ground-truth point.

Delay: a true positive's time minus the moment the tool tip actually crossed the
discontinuity line, found in the arm's measured poses (`actual_crossings`: the first sign
change of the tip's signed distance to the line, interpolated between the two poses around
it). The planned crossing time (the ground truth's `t_s`) is used only where no measured
path is given or the tip never crossed: the tool lags its plan, so delays from the plan come
out too small, even negative. `delay_ms` takes the detection's `t_s` (the GLR's estimated
jump time: when the detector says the tool met the discontinuity); `alarm_delay_ms` its
`alarm_t_s` where the detection has one (when the detector could say it: the alarm).
"""

from __future__ import annotations

import math

import numpy as np


def actual_crossings(scenario, path: list[tuple[float, float, float, float]] | np.ndarray,
                     T_world_base: np.ndarray | None = None) -> list[float | None]:
    """For each ground-truth crossing of `scenario`, the time (s) at which the tool tip first
    crossed the discontinuity line, from the measured path [(t, x, y, z) in the base frame];
    None where it never did (or the surface has no line)."""
    truth = scenario.ground_truth()
    p = np.asarray(sorted(path), dtype=np.float64).reshape(-1, 4)
    if not truth or len(p) < 2:
        return [None] * len(truth)
    T = np.eye(4) if T_world_base is None else np.asarray(T_world_base, dtype=np.float64)
    xyz = p[:, 1:] @ T[:3, :3].T + T[:3, 3]
    s = scenario.surface_model().signed_distance_to_line(xyz[:, 0], xyz[:, 1])
    nonzero = np.flatnonzero(s)
    if len(nonzero) == 0:
        return [None] * len(truth)
    first = int(nonzero[0])
    crossed = np.flatnonzero(np.sign(s[first:]) == -np.sign(s[first]))
    if len(crossed) == 0:
        return [None] * len(truth)
    i = first + int(crossed[0])                  # s[i − 1] and s[i] on opposite sides (or 0)
    a = s[i - 1] / (s[i - 1] - s[i])
    t = float(p[i - 1, 0] + a * (p[i, 0] - p[i - 1, 0]))
    return [t] + [None] * (len(truth) - 1)  # one straight line: the path crosses it once


def evaluate(detections: list[dict], truth: list[dict], match_distance_mm: float,
             crossings: list[float | None] | None = None) -> dict:
    """{tp, fp, fn, localization_error_mm, delay_ms, alarm_delay_ms} of `detections`
    (dicts with t_s, position_m and optionally alarm_t_s) against `truth`; `crossings`
    (one per truth point, s or None) are the actual crossing times."""
    claimed = [False] * len(truth)
    tp, fp, errors, delays, alarm_delays = 0, 0, [], [], []
    for d in sorted(detections, key=lambda d: d["t_s"]):
        best, best_dist = None, math.inf
        for i, g in enumerate(truth):
            if claimed[i]:
                continue
            dist = 1e3 * math.dist(d["position_m"][:2], g["position_m"][:2])
            if dist < best_dist:
                best, best_dist = i, dist
        if best is not None and best_dist <= match_distance_mm:
            claimed[best] = True
            tp += 1
            errors.append(round(best_dist, 3))
            t0 = crossings[best] if crossings is not None and crossings[best] is not None \
                else truth[best]["t_s"]
            delays.append(round(1e3 * (d["t_s"] - t0), 3))
            if d.get("alarm_t_s") is not None:
                alarm_delays.append(round(1e3 * (d["alarm_t_s"] - t0), 3))
        else:
            fp += 1
    return {"tp": tp, "fp": fp, "fn": claimed.count(False),
            "localization_error_mm": errors, "delay_ms": delays,
            "alarm_delay_ms": alarm_delays}
