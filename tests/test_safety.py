"""Arm safety logic: watchdog, speed limits, two-level force limit, e-stop."""

from __future__ import annotations

import numpy as np

from vfd_hal.runtime.safety import ArmSafety, SafetyState


def make() -> ArmSafety:
    return ArmSafety(watchdog_s=0.05, max_linear_mps=0.05, max_angular_rps=0.3,
                     force_warn_n=30.0, force_stop_n=60.0)


def test_watchdog_zeroes_a_stale_command_and_resumes_on_a_fresh_one():
    s = make()
    v = np.array([0.01, 0, 0, 0, 0, 0])
    assert np.allclose(s.filter(0.0, v), 0)  # nothing ever commanded
    s.command_received(0.0)
    assert np.allclose(s.filter(0.04, v), v)
    assert np.allclose(s.filter(0.051, v), 0)  # 51 ms without a command
    assert s.state is SafetyState.WATCHDOG
    assert [e.kind for e in s.events] == ["watchdog"]
    s.command_received(0.06)
    assert np.allclose(s.filter(0.06, v), v) and s.state is SafetyState.OK


def test_speed_limit_scales_the_whole_twist_keeping_direction():
    s = make()
    s.command_received(0.0)
    v = np.array([0.08, 0.06, 0.0, 0.0, 0.0, 0.1])  # |v| = 0.1 m/s: twice the limit
    out = s.filter(0.0, v)
    assert np.linalg.norm(out[:3]) == np.float64(0.05)
    assert np.allclose(out / np.linalg.norm(out), v / np.linalg.norm(v))
    w = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.6])
    assert np.isclose(np.linalg.norm(s.filter(0.0, w)[3:]), 0.3)


def test_force_warning_then_latched_protective_stop():
    s = make()
    s.command_received(0.0)
    v = np.array([0.0, 0.0, -0.01, 0.0, 0.0, 0.0])
    s.check_force(0.0, np.array([0.0, 0.0, -35.0]))
    s.check_force(0.001, np.array([0.0, 0.0, -36.0]))  # same episode: one warning
    assert [e.kind for e in s.events] == ["force_warning"]
    assert np.allclose(s.filter(0.001, v), v)  # a warning does not stop
    s.check_force(0.002, np.array([0.0, 45.0, -45.0]))  # |F| = 63.6 N
    assert s.state is SafetyState.PROTECTIVE_STOP and s.latched
    s.command_received(0.003)
    s.check_force(0.003, np.zeros(3))
    assert np.allclose(s.filter(0.003, v), 0)  # latched until reset
    s.reset()
    s.command_received(0.004)
    assert np.allclose(s.filter(0.004, v), v)


def test_estop_latches():
    s = make()
    s.command_received(0.0)
    s.estop(0.01)
    s.command_received(0.02)
    assert np.allclose(s.filter(0.02, np.ones(6) * 0.01), 0)
    assert s.events[-1].kind == "estop"


def test_force_warning_rearms_once_the_force_is_back_below_the_limit():
    """One warning per episode above force_warn_n: a second episode warns again."""
    s = make()
    forces = [35.0, 36.0, 20.0, 10.0, 31.0, 32.0, 25.0, 40.0]  # three episodes above 30 N
    for i, f in enumerate(forces):
        s.check_force(i * 1e-3, np.array([0.0, 0.0, -f]))
    warnings = [e for e in s.events if e.kind == "force_warning"]
    assert [round(e.t_s, 3) for e in warnings] == [0.0, 0.004, 0.007]
    assert "|F| = 31.0 N" in warnings[1].detail
