"""PA-10 ARCNET protocol, controller emulator and the `pa10` driver against the emulator."""

from __future__ import annotations

import time

import numpy as np
import pytest

from vfd_drivers.pa10 import protocol as P
from vfd_drivers.pa10.emulator import ControllerModel, PA10Emulator
from vfd_drivers.pa10.model import PA10, READY_Q
from vfd_hal import open_device
from vfd_hal.device import State
from vfd_hal.errors import BackendError, DeviceFault, DeviceTimeout
from vfd_hal.types import Header, Twist


def wait_for(cond, timeout=3.0, step=0.005):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(step)
    return False


# -- byte vectors derived from mhipa10arc message.cpp / mhidefs.h (see protocol.py) -----------
def test_start_packet_bytes():
    pkt = P.encode(P.START, 0)
    assert len(pkt) == 256
    assert pkt[:6] == bytes([0xFF, 0xFE, 254, 0xB7, 0x00, ord("S")])
    assert pkt[6:] == bytes(250)
    assert P.encode(P.STOP, 5)[:6] == bytes([0xFF, 0xFE, 254, 0xB7, 5, ord("E")])
    assert P.encode(P.BRAKE_RELEASE, 1)[5:6] == b"T"


def test_motion_command_bytes():
    qdot = [0.1, -0.1, 0, 0, 0, 0, 6.5536]  # 500, -500 counts; the last saturates to 32767
    pkt = P.motion_command(0x12, qdot)
    assert pkt[:6] == bytes([0xFF, 0xFE, 210, 0xB7, 0x12, ord("C")])
    assert pkt[6:12] == bytes([0x00, 0x02, 0x00, 0x00, 0x01, 0xF4])  # power on, trq 0, spd 500
    assert pkt[12:18] == bytes([0x00, 0x02, 0x00, 0x00, 0xFE, 0x0C])  # -500
    assert pkt[42:48] == bytes([0x00, 0x02, 0x00, 0x00, 0x7F, 0xFF])
    assert pkt[48:50] == bytes(2) and pkt[50:] == bytes(206)
    braked = P.motion_command(0, np.zeros(7), brake=True)
    assert braked[6:8] == bytes([0x00, 0x03])
    axes, comm = P.decode_motion_command(P.decode(pkt))
    assert [a.speed for a in axes][:2] == [500, -500] and comm == 0


def test_alarm_clear_bytes():
    pkt = P.alarm_clear(0x41, 3)
    assert pkt[:8] == bytes([0xFF, 0xFE, 252, 0xB7, 0x41, ord("A"), 0x00, 0x03])
    assert P.decode_alarm_clear(P.decode(pkt)) == 3
    with pytest.raises(ValueError):
        P.alarm_clear(0, 8)


def test_reply_decoding_and_scaling():
    axes = [P.AxisState(0, 204800, 5000, 4096)] + [P.AxisState(0, -819200, -1, 0)] * 6
    raw = P.encode_reply(P.COMMAND, 7, axes, 0x0004)
    assert raw[:6] == bytes([0xFE, 0xFF, 182, 0xB7, 7, ord("C")])
    assert raw[6:16] == bytes([0, 0, 0x00, 0x03, 0x20, 0x00, 0x13, 0x88, 0x10, 0x00])
    r = P.decode_reply(raw)
    assert r.angles()[0] == pytest.approx(np.pi / 2)  # 204800 × 360/819200 ° = 90°
    assert r.angles()[1] == pytest.approx(-2 * np.pi)
    assert r.speeds()[0] == pytest.approx(1.0) and r.speeds()[1] == pytest.approx(-2e-4)
    assert r.motor_torques()[0] == pytest.approx(4.64)
    assert r.alarms() == []


def test_alarm_text_names_axis_and_code():
    axes = [P.AxisState(0, 0, 0, 0)] * 3 + [P.AxisState(0x0080 | P.ST_POS_LIMIT, 0, 0, 0)]
    axes += [P.AxisState(0, 0, 0, 0)] * 3
    r = P.decode_reply(P.encode_reply(P.COMMAND, 0, axes, 0x0050))
    text = "; ".join(r.alarms())
    assert "E1 (axis 4) alarm 0x0080 (position limit exceeded)" in text
    assert "0x0050" in text and "timed out" in text


def test_sequence_wraps_at_0x7f():
    s = P.Sequencer()
    seqs = [s.next() for _ in range(130)]
    assert seqs[0] == 0 and seqs[127] == 0x7F and seqs[128] == 0 and max(seqs) == 0x7F


@pytest.mark.parametrize("raw, msg", [
    (b"\xfe\xff" + bytes(98), "100 bytes"),
    (bytes([0xFE, 0xFF, 182, 0xB6, 0, ord("C")]) + bytes(250), "byte 3"),
    (bytes([0xFE, 0xFF, 182, 0xB7, 0x80, ord("C")]) + bytes(250), "sequence"),
    (bytes([0xFE, 0xFF, 182, 0xB7, 0, ord("Z")]) + bytes(250), "unknown type"),
    (bytes([0xFE, 0xFF, 240, 0xB7, 0, ord("C")]) + bytes(250), "motion reply"),
    (bytes([0x01, 0xFF, 182, 0xB7, 0, ord("C")]) + bytes(250), "reply from 0x01"),
])
def test_malformed_packets_raise_protocol_errors(raw, msg):
    with pytest.raises(P.ProtocolError, match=msg):
        P.decode_reply(raw)


# -- controller model in controller time ---------------------------------------------------------
def started_model(**kw) -> ControllerModel:
    m = ControllerModel(READY_Q.copy(), **kw)
    m.handle(P.encode(P.START, 0), 0.0)
    m.handle(P.encode(P.BRAKE_RELEASE, 1), 0.0)
    return m


def test_model_integrates_speed_commands():
    m = started_model()
    qd = np.array([0.1, -0.2, 0.0, 0.05, 0.0, 0.0, 0.3])
    t = 0.0
    for k in range(50):  # 100 ms of commands at the 2 ms cycle
        m.handle(P.motion_command(k % 128, qd), t)
        t += 0.002
    m.advance(t)
    assert np.allclose(m.q - READY_Q, qd * 0.1, atol=2e-4 * 0.1 + 1e-9)


def test_model_watchdog_brakes_within_10_ms():
    m = started_model()
    m.handle(P.motion_command(2, np.full(7, 0.1)), 0.0)
    m.advance(0.008)
    assert not m.alarm and np.all(m.qdot != 0)
    m.advance(0.014)
    assert m.alarm and np.all(m.qdot == 0)
    assert m.braked_at is not None and 0.010 <= m.braked_at <= 0.012
    reply = P.decode_reply(m.reply(P.COMMAND, 3))
    assert all(a.alarm == P.ALARM_COMM_TIMEOUT for a in reply.axes)
    assert reply.comm_status & P.ALARM_MASK == P.COMM_ALARM_COMM_TIMEOUT


def test_model_joint_limit_raises_alarm_and_stops():
    q0 = READY_Q.copy()
    q0[0] = PA10.upper[0] - 0.001
    m = ControllerModel(q0)
    m.handle(P.encode(P.START, 0), 0.0)
    m.handle(P.encode(P.BRAKE_RELEASE, 1), 0.0)
    m.handle(P.motion_command(2, [0.5, 0, 0, 0, 0, 0, 0]), 0.0)
    m.handle(P.motion_command(3, [0.5, 0, 0, 0, 0, 0, 0]), 0.004)
    assert m.q[0] == pytest.approx(PA10.upper[0])
    r = P.decode_reply(m.reply(P.COMMAND, 4))
    assert r.axes[0].alarm == P.ALARM_POSITION_LIMIT and r.axes[0].status & P.ST_POS_LIMIT
    m.handle(P.alarm_clear(5, 1), 0.005)
    assert not m.alarm and not m.control  # waits for 'S' again


def test_model_ignores_motion_before_brake_release():
    m = ControllerModel(READY_Q.copy())
    m.handle(P.encode(P.START, 0), 0.0)
    m.handle(P.motion_command(1, np.full(7, 0.2)), 0.0)
    m.handle(P.motion_command(2, np.full(7, 0.2)), 0.002)
    assert np.allclose(m.q, READY_Q)


# -- driver against the emulator ---------------------------------------------------------------
@pytest.fixture
def emulator():
    with PA10Emulator(watchdog_s=0.5) as emu:  # generous: the test machine is shared
        yield emu


def make_arm(url, **kw):
    params = dict(link=url, timeout_s=0.5, command_timeout_s=2.0)
    params.update(kw)
    return open_device("arm", "pa10", **params)


def test_driver_moves_consistently_with_the_jacobian(emulator):
    arm = make_arm(emulator.url)
    arm.configure()
    try:
        s0 = arm.read()
        assert np.allclose(s0.joints.position, READY_Q, atol=1e-5)
        assert np.allclose(s0.tool_pose.position, [0.6, 0, 0], atol=1e-5)
        arm.activate()
        twist = np.array([0.02, -0.01, 0.0, 0.0, 0.0, 0.0])
        arm.write(Twist(twist[:3], twist[3:]))
        assert wait_for(lambda: np.linalg.norm(arm.read().joints.position - READY_Q) > 2e-3)
        s1 = arm.read()
        dq = s1.joints.position - READY_Q
        # the joint motion is the model's answer to the twist (same direction)
        qd = PA10.twist_to_joint_velocity(READY_Q, twist)
        cos = dq @ qd / (np.linalg.norm(dq) * np.linalg.norm(qd))
        assert cos > 0.99
        dp = s1.tool_pose.position - s0.tool_pose.position
        assert dp @ twist[:3] / (np.linalg.norm(dp) * np.linalg.norm(twist[:3])) > 0.99
        assert np.allclose(s1.joints.velocity, qd, atol=1e-3)
        arm.stop()
        assert wait_for(lambda: np.all(arm.read().joints.velocity == 0))
        arm.deactivate()
        assert arm.state is State.INACTIVE
    finally:
        arm.close()
    assert arm.state is State.FINALIZED
    assert not emulator.model.control  # 'E' on close


def test_driver_watchdog_zeroes_stale_commands(emulator):
    arm = make_arm(emulator.url, command_timeout_s=0.05)
    with arm:
        arm.write(Twist([0.02, 0, 0], [0, 0, 0]))
        assert wait_for(lambda: np.any(arm.read().joints.velocity != 0), timeout=3.0)
        assert wait_for(lambda: np.all(arm.read().joints.velocity == 0), timeout=3.0)
        assert arm.state is State.ACTIVE


def test_controller_watchdog_brakes_when_the_sender_stops():
    with PA10Emulator(watchdog_s=0.010) as emu:
        arm = make_arm(emu.url)
        arm.configure()
        try:
            arm.activate()
            arm._stop_sender()  # the upper controller goes quiet
            assert wait_for(lambda: emu.model.alarm, timeout=2.0)
            with emu.lock:
                m = emu.model
                assert m.braked_at - m.last_command_t <= 0.010 + m.cycle_s + 1e-9
                assert np.all(m.qdot == 0)
        finally:
            arm.close()


def test_emulator_silence_faults_with_timeout(emulator):
    arm = make_arm(emulator.url, timeout_s=0.1)
    with arm:
        emulator.silence = True
        assert wait_for(lambda: arm._error is not None, timeout=3.0)
        with pytest.raises(DeviceTimeout, match="no reply"):
            arm.read()
        assert arm.state is State.FAULT
        emulator.silence = False
        arm.recover()
        assert arm.state is State.INACTIVE
        arm.activate()
        assert arm.state is State.ACTIVE


def test_joint_limit_alarm_faults_and_recovers():
    q0 = READY_Q.copy()
    q0[6] = PA10.upper[6] - 0.002
    with PA10Emulator(watchdog_s=0.5, q0=q0) as emu:
        arm = make_arm(emu.url)
        with arm:
            arm._cmd = np.array([0, 0, 0, 0, 0, 0, 0.5])  # bypass the driver's own limit guard
            arm._cmd_t = time.monotonic()
            assert wait_for(lambda: arm._error is not None, timeout=3.0)
            with pytest.raises(DeviceFault, match="W2 \\(axis 7\\).*position limit"):
                arm.write(Twist.zero())
            assert arm.state is State.FAULT
            arm.recover()
            assert not emu.model.alarm and arm.state is State.INACTIVE


def test_malformed_reply_faults(emulator):
    arm = make_arm(emulator.url)
    with arm:
        emulator.malformed = True
        assert wait_for(lambda: arm._error is not None, timeout=3.0)
        with pytest.raises(DeviceFault, match="100 bytes"):
            arm.read()


def test_injected_alarm_faults(emulator):
    arm = make_arm(emulator.url)
    with arm:
        emulator.inject_alarm(2, 0x00E0)
        assert wait_for(lambda: arm._error is not None, timeout=3.0)
        with pytest.raises(DeviceFault, match="S2 \\(axis 2\\) alarm 0x00E0"):
            arm.read()


def test_emulate_param_runs_in_process_and_bad_params_fail():
    arm = open_device("arm", "pa10", emulate=True, emulate_watchdog_s=0.5, timeout_s=0.5)
    with arm:
        assert arm.emulator is not None
        assert np.allclose(arm.read().joints.position, READY_Q, atol=1e-5)
        with pytest.raises(ValueError, match="base frame"):
            arm.write(Twist([0, 0, 0], [0, 0, 0], header=Header(frame_id="camera")))
    assert arm.emulator is None
    remote = open_device("arm", "pa10", link="udp://10.1.2.3:5000")
    with pytest.raises(DeviceFault, match="allow_remote"):
        remote.configure()
    with pytest.raises(BackendError, match="qdot_limits"):
        open_device("arm", "pa10", qdot_limits=[1.0] * 6)
