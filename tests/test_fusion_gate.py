"""Fusion gate (paper §V): GLR alarms become detections only near the tracked line."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from vfd_hal.fusion.force import ForceDetectorConfig, ForceJumpDetector
from vfd_hal.fusion.gate import FusionGate, GateConfig, signed_distance

P_C = np.array([160.0, 200.0])   # tool contact point in the image
SPEED = 100.0                    # px/s: the line sweeps down the image
T_CROSS = 1.6                    # the line reaches p_c: v(t) = 40 + 100 t = 200


@dataclass
class Sample:
    glr: float
    jump_time: float = float("nan")
    jump: float = 0.0
    alarm: bool = True


def line_at(t: float):
    """The tracked line as the camera (100 Hz) sees it: held between frames."""
    v = 40.0 + SPEED * (np.floor(t * 100.0 + 1e-9) / 100.0)
    return (np.array([20.0, v]), np.array([300.0, v + 2.0]))


def run(gate: FusionGate, alarms: dict[int, Sample], t_end: float, line=line_at):
    """Feed the gate at 1 kHz; return the decisions at the alarm samples."""
    out = {}
    for k in range(int(round(t_end * 1000)) + 1):
        t = k / 1000.0
        d = gate.update(t, alarms.get(k), line(t), P_C)
        if k in alarms:
            out[k] = d
    return out


def test_alarm_far_from_line_is_force_only_and_at_line_is_detection():
    gate = FusionGate(GateConfig(distance_px=8.0))
    d = run(gate, {500: Sample(1500.0), 1600: Sample(2500.0, jump_time=1.598, jump=-3.0)}, 1.7)
    far, at = d[500], d[1600]
    assert far.force_only_alarm and not far.detection and far.rejected
    assert far.distance_px == pytest.approx(109.0, abs=1.0)
    assert at.force_only_alarm and at.detection and not at.rejected
    assert at.distance_px < 2.0 and at.near_line
    assert at.glr == 2500.0 and at.jump == -3.0 and at.jump_time == 1.598
    assert (gate.alarms, gate.detections) == (2, 1)


def test_late_alarm_is_accepted_through_the_jump_time_estimate():
    # GLR crosses U 150 ms after the tool met the edge: the line is now 15 px past p_c.
    late = {1750: Sample(1200.0, jump_time=1.60)}
    with_jt = run(FusionGate(GateConfig(distance_px=8.0)), late, 1.8)[1750]
    assert with_jt.distance_px == pytest.approx(16.0, abs=1.0)
    assert with_jt.detection and with_jt.window_distance_px < 2.0
    without = run(FusionGate(GateConfig(distance_px=8.0, use_jump_time=False)), late, 1.8)[1750]
    assert without.rejected and without.window_distance_px > 12.0
    # A jump time older than the look-back does not open the window further.
    capped = run(FusionGate(GateConfig(distance_px=8.0, max_lookback_s=0.05)), late, 1.8)[1750]
    assert capped.rejected


def test_line_jumping_over_p_c_between_frames_counts_as_crossing():
    def fast_line(t: float):
        v = 185.0 if t < 1.0 else 215.0  # 30 px in one frame, 15 px either side of p_c
        return (np.array([20.0, v]), np.array([300.0, v]))

    gate = FusionGate(GateConfig(distance_px=8.0, time_tolerance_s=0.01))
    d = run(gate, {1005: Sample(1100.0)}, 1.01, line=fast_line)[1005]
    assert d.distance_px == pytest.approx(15.0)
    assert d.window_distance_px == 0.0 and d.detection


def test_segment_extent():
    def short_line(t: float):
        return (np.array([0.0, 200.0]), np.array([50.0, 200.0]))  # on p_c's row, far left

    alarm = {100: Sample(1100.0)}
    assert run(FusionGate(GateConfig()), alarm, 0.1, short_line)[100].detection
    seg = run(FusionGate(GateConfig(segment=True)), alarm, 0.1, short_line)[100]
    assert seg.rejected and seg.distance_px == pytest.approx(110.0)
    wide = run(FusionGate(GateConfig(segment=True, segment_margin_px=105.0)), alarm, 0.1,
               short_line)[100]
    assert wide.detection and wide.distance_px == pytest.approx(5.0)


def test_no_line_and_non_alarm_samples():
    gate = FusionGate()
    d = gate.update(0.0, Sample(5000.0), None, P_C)
    assert d.rejected and d.distance_px is None and d.window_distance_px is None
    quiet = gate.update(0.001, Sample(5000.0, alarm=False), line_at(T_CROSS), P_C)
    assert not quiet.force_only_alarm and not quiet.detection and quiet.near_line
    assert gate.alarms == 1


def test_signed_distance_and_bad_input():
    assert signed_distance([0.0, 5.0], [0.0, 0.0], [10.0, 0.0]) == pytest.approx(5.0)
    assert signed_distance([0.0, -5.0], [0.0, 0.0], [10.0, 0.0]) == pytest.approx(-5.0)
    gate = FusionGate()
    with pytest.raises(ValueError, match="p_c"):
        gate.update(0.0, None, None, [1.0, 2.0, 3.0])
    gate.update(1.0, None, None, P_C)
    with pytest.raises(ValueError, match="backwards"):
        gate.update(0.5, None, None, P_C)
    with pytest.raises(ValueError, match="coincide"):
        gate.update(1.1, None, ([5.0, 5.0], [5.0, 5.0]), P_C)
    for bad in (float("nan"), float("inf"), -float("inf")):
        with pytest.raises(ValueError, match="p_c"):
            gate.update(1.2, None, None, [bad, 2.0])
        with pytest.raises(ValueError, match="line"):
            gate.update(1.2, None, ([5.0, bad], [9.0, 5.0]), P_C)
        with pytest.raises(ValueError, match="line"):
            gate.update(1.2, None, ([5.0, 5.0], [bad, 5.0]), P_C)


def test_friction_burst_rejected_real_step_detected_with_glr():
    """End to end with the Kalman+GLR detector: a friction-like burst while the line is far
    from p_c is a force-only alarm; the step met when the line passes p_c is the detection."""
    rng = np.random.default_rng(42)
    fs = 1000
    t = np.arange(int(2.0 * fs)) / fs
    fz = 10.0 + rng.normal(0.0, 0.05, t.size)
    burst = (t >= 0.5) & (t < 0.53)                          # stick-slip: 30 ms, 150 Hz
    fz[burst] += 1.5 * np.sign(np.sin(2 * np.pi * 150 * (t[burst] - 0.5))) + 1.0
    fz[t >= T_CROSS] -= 2.0                                   # the tool drops over the step
    det = ForceJumpDetector(ForceDetectorConfig(rate_hz=fs, measurement_noise=0.05))
    gate = FusionGate(GateConfig(distance_px=8.0))
    decisions = []
    for ti, f in zip(t, fz, strict=True):
        s = det.update(float(ti), [0.0, 0.0, f])
        d = gate.update(float(ti), s, line_at(float(ti)), P_C)
        if d.force_only_alarm:
            decisions.append(d)
    rejected = [d for d in decisions if d.rejected]
    detected = [d for d in decisions if d.detection]
    assert len(rejected) >= 1 and all(0.5 <= d.t < 0.6 for d in rejected)
    assert len(detected) == 1
    assert T_CROSS <= detected[0].t < T_CROSS + 0.05
    assert detected[0].jump == pytest.approx(-2.0, abs=0.3)


def test_swapped_line_ends_are_not_a_crossing():
    """A line finder may return the ends in either order from frame to frame."""
    from vfd_hal.fusion.gate import FusionGate, GateConfig

    class A:
        glr, jump_time, jump, alarm = 1500.0, 0.95, 2.0, True

    gate = FusionGate(GateConfig(distance_px=8))
    pc = (100.0, 120.0)
    for k in range(10):
        u = 160.0 - k  # a vertical line 50-60 px right of p_c, moving slowly left
        line = ((u, 60.0), (u, 160.0)) if k % 2 else ((u, 160.0), (u, 60.0))
        gate.update(0.9 + 0.01 * k, None, line, pc)
    d = gate.update(1.0, A(), ((150.0, 160.0), (150.0, 60.0)), pc)
    assert d.force_only_alarm and not d.detection
    assert d.window_distance_px > 45


def test_a_far_line_replaced_by_one_across_p_c_is_not_a_crossing():
    """`max_crossing_px`: the tracked line at +30 px, then a newly detected one at −30 px
    (another line, or the tracker's line replaced by the laser's): the sign of the p_c ↔ line
    distance flips, but nothing passed p_c, so an alarm then is no detection. The same flip
    over 30 px (15 px either side, one frame) is a crossing, timed where the line passed p_c."""
    def jump(far: float):
        def line(t: float):
            v = P_C[1] - far if t < 1.0 else P_C[1] + far  # horizontal line above, then below
            return (np.array([20.0, v]), np.array([300.0, v]))
        return line

    cfg = GateConfig(distance_px=8.0, time_tolerance_s=0.05, max_crossing_px=40.0)
    swapped = run(FusionGate(cfg), {1005: Sample(1100.0)}, 1.01, line=jump(30.0))[1005]
    assert swapped.force_only_alarm and not swapped.detection
    assert swapped.window_distance_px == pytest.approx(30.0)
    crossed = run(FusionGate(cfg), {1005: Sample(1100.0)}, 1.01, line=jump(15.0))[1005]
    assert crossed.detection and crossed.window_distance_px == 0.0
    # the line held +15 px from the window's start (t ≈ 0.955) and −15 px from t = 1.0: the
    # interpolated passage is half way between the two states' start times (±1 sample)
    assert crossed.crossing_t == pytest.approx(0.5 * (0.955 + 1.0), abs=1.5e-3)
