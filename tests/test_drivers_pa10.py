"""PA-10 ARCNET protocol, controller emulator and the `pa10` driver against the emulator.

Byte vectors are written out by hand from mhipa10arc's message.cpp / response.h / mhidefs.h
(naderman/orca-robotics, src/hydrodrivers/hydromhipa10arcnet/) and the framing of Linux's
ARCNET raw mode (torvalds/linux drivers/net/arcnet/arc-rawmode.c, arcnet.c): a packet socket
carries the 4-byte hard header (source, destination, offset[0] = 256 − payload length,
offset[1]) and the payload (sequence, type, data). Sizes: S/T/E 6 bytes, A 8, C 50, a 'C'
reply 78.

Timing: the controller-watchdog test drives the emulator from a `ManualClock`, so it does
not depend on how fast this machine runs; the other emulator tests use a 0.5 s watchdog.
"""

from __future__ import annotations

import random
import socket
import threading
import time

import numpy as np
import pytest

from vfd_drivers.pa10 import protocol as P
from vfd_drivers.pa10.emulator import ControllerModel, PA10Emulator
from vfd_drivers.pa10.link import DRAIN_MAX, ArcnetLink
from vfd_drivers.pa10.model import PA10, READY_Q
from vfd_hal import open_device
from vfd_hal.device import State
from vfd_hal.emulation import ManualClock
from vfd_hal.errors import DeviceFault, ParamsError
from vfd_hal.testing import BackendContract, EmulatorFaults
from vfd_hal.types import Header, Twist


def stop_sender(arm) -> None:
    """Stop the driver's sender thread and wait until it has really ended."""
    thread = arm._thread
    arm._stop_sender()
    assert wait_for(lambda: thread is None or not thread.is_alive(), timeout=30.0)


def wait_for(cond, timeout=5.0, step=0.005):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(step)
    return cond()


# -- byte vectors --------------------------------------------------------------------------
def test_start_stop_brake_release_frames_are_six_bytes():
    assert P.encode(P.START, 0) == bytes.fromhex("FF FE FE B7 00 53")
    assert P.encode(P.STOP, 5) == bytes.fromhex("FF FE FE B7 05 45")
    assert P.encode(P.BRAKE_RELEASE, 1) == bytes.fromhex("FF FE FE B7 01 54")


def test_alarm_clear_frame_is_eight_bytes():
    assert P.alarm_clear(0x41, 3) == bytes.fromhex("FF FE FC B7 41 41 0003")
    assert P.decode_alarm_clear(P.decode(P.alarm_clear(0x41, 3))) == 3
    with pytest.raises(ValueError):
        P.alarm_clear(0, 8)


def test_motion_command_frame_is_fifty_bytes_with_the_speed_in_both_fields():
    qdot = [0.1, -0.1, 0, 0, 0, 0, 6.5536]  # 500, -500 counts; the last saturates to 32767
    pkt = P.motion_command(0x12, qdot)
    expected = bytes.fromhex(
        "FF FE D2 B7 12 43"            # hard header (offset 256 − 46 = 210), seq, 'C'
        "0002 01F4 01F4"               # S1: power on; torque field = speed field = 500
        "0002 FE0C FE0C"               # S2: −500
        "0002 0000 0000" "0002 0000 0000" "0002 0000 0000" "0002 0000 0000"
        "0002 7FFF 7FFF"               # W2: saturated
        "0000")                        # comm-CPU flags
    assert pkt == expected and len(pkt) == 50
    braked = P.motion_command(0, np.zeros(7), brake=True)
    assert braked[6:8] == bytes([0x00, 0x03])
    axes, comm = P.decode_motion_command(P.decode(pkt))
    assert [a.speed for a in axes][:2] == [500, -500] and comm == 0


# A 'C' reply as a packet socket hands it over: 78 bytes, offset[1] anything (here 0x5A).
REPLY_C = bytes.fromhex(
    "FE FF B6 5A 07 43"                # controller → host, offset 256 − 74 = 182, seq 7
    "0000 00032000 1388 1000"          # S1: 204800 counts = 90°, 1 rad/s, rated torque
    + "0000 FFFF0000 FFFF 0000" * 6    # others: −65536 counts = −28.8°, −2e-4 rad/s
    + "0004")                          # comm CPU: 100 V on


def test_reply_decoding_and_scaling():
    assert len(REPLY_C) == 78
    r = P.decode_reply(REPLY_C)
    assert r.seq == 7 and r.type == P.COMMAND
    assert r.angles()[0] == pytest.approx(np.pi / 2)
    assert r.angles()[1] == pytest.approx(np.deg2rad(-28.8))
    assert r.speeds()[0] == pytest.approx(1.0) and r.speeds()[1] == pytest.approx(-2e-4)
    assert r.motor_torques()[0] == pytest.approx(4.64)
    assert r.alarms() == [] and r.comm_status == 0x0004
    # the emulator's encoder gives the same bytes (offset[1] apart)
    axes = [P.AxisState(0, 204800, 5000, 4096)] + [P.AxisState(0, -65536, -1, 0)] * 6
    assert P.encode_reply(P.COMMAND, 7, axes, 0x0004, offset1=0x5A) == REPLY_C


def test_alarm_text_names_axis_and_code():
    axes = [P.AxisState(0, 0, 0, 0)] * 3 + [P.AxisState(0x0080 | P.ST_POS_LIMIT, 0, 0, 0)]
    axes += [P.AxisState(0, 0, 0, 0)] * 3
    r = P.decode_reply(P.encode_reply(P.COMMAND, 0, axes, 0x0050))
    text = "; ".join(r.alarms())
    assert "E1 (axis 4) alarm 0x0080 (position limit exceeded)" in text
    assert "0x0050" in text and "timed out" in text


def test_implausible_angles_are_named():
    r = P.decode_reply(REPLY_C[:8] + bytes.fromhex("7FFFFFFF") + REPLY_C[12:])
    bad = r.implausible_angles(PA10.lower, PA10.upper, 0.1)
    assert len(bad) == 1 and bad[0].startswith("S1 (axis 1) at 943718.4°")
    assert P.decode_reply(REPLY_C).implausible_angles(PA10.lower, PA10.upper, 0.1) == []


def test_sequence_wraps_at_0x7f():
    s = P.Sequencer()
    seqs = [s.next() for _ in range(130)]
    assert seqs[0] == 0 and seqs[127] == 0x7F and seqs[128] == 0 and max(seqs) == 0x7F


@pytest.mark.parametrize("raw, msg", [
    (bytes.fromhex("FE FF B6 00 07"), "shorter than its 6-byte header"),
    (REPLY_C[:40], "announces 74 payload bytes, it has 36"),
    (bytes.fromhex("FE FF FE 00 07 43"), "motion reply with 0 bytes"),
    (b"\x01" + REPLY_C[1:], "reply from 0x01"),
    (REPLY_C[:1] + b"\x10" + REPLY_C[2:], "to 0x10"),
])
def test_malformed_frames_raise_protocol_errors(raw, msg):
    with pytest.raises(P.ProtocolError, match=msg):
        P.decode_reply(raw)


def test_arcnet_link_keeps_only_the_controllers_frames():
    ours, card = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
    link = ArcnetLink("arc-test", sock=ours)
    try:
        link.send(P.encode(P.START, 3))
        assert card.recv(4096) == bytes.fromhex("FF FE FE B7 03 53")
        card.send(b"\x10" + REPLY_C[1:])  # another node
        card.send(REPLY_C[:1] + b"\x20" + REPLY_C[2:])  # to another node
        assert link.recv(0.05) is None
        card.send(REPLY_C)
        assert link.recv(0.05) == REPLY_C
    finally:
        link.close()
        card.close()


# -- controller model in controller time ---------------------------------------------------
def started_model(**kw) -> ControllerModel:
    m = ControllerModel(READY_Q.copy(), **kw)
    for axis in range(1, 8):
        m.handle(P.alarm_clear(axis - 1, axis), 0.0)
    m.handle(P.encode(P.START, 7), 0.0)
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


def test_model_holds_with_the_brake_bit_and_in_torque_mode():
    m = started_model()
    m.handle(P.motion_command(1, np.full(7, 0.2), brake=True), 0.0)
    m.handle(P.motion_command(2, np.full(7, 0.2), brake=True), 0.002)
    torque_mode = bytearray(P.motion_command(3, np.full(7, 0.2)))
    for i in range(7):
        torque_mode[6 + 6 * i + 1] |= P.CMD_TORQUE_MODE
    m.handle(bytes(torque_mode), 0.004)
    m.advance(0.006)
    assert np.allclose(m.q, READY_Q)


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
    m.handle(P.motion_command(2, [0.5, 0, 0, 0, 0, 0, 0]), 0.0)
    m.handle(P.motion_command(3, [0.5, 0, 0, 0, 0, 0, 0]), 0.004)
    assert m.q[0] == pytest.approx(PA10.upper[0])
    r = P.decode_reply(m.reply(P.COMMAND, 4))
    assert r.axes[0].alarm == P.ALARM_POSITION_LIMIT and r.axes[0].status & P.ST_POS_LIMIT
    m.handle(P.alarm_clear(5, 1), 0.005)
    assert not m.alarm and not m.control  # waits for 'S' again


def test_model_survives_any_frame():
    m = started_model()
    rng = random.Random(10)
    junk = [b"", b"\xff", bytes.fromhex("FF FE FE B7 00 41"),  # 'A' without its axis
            bytes.fromhex("FF FE FC B7 00 41 0009"),  # axis 9
            P.motion_command(0, np.zeros(7))[:30], bytes.fromhex("FF FE FE B7 80 53"),
            bytes.fromhex("FF FE FE B7 00 5A"), bytes.fromhex("FF 10 FE B7 00 53")]
    junk += [bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300)))
             for _ in range(500)]
    for raw in junk:
        assert m.handle(raw, 0.0) is None
    assert m.rejected == len(junk) and m.control
    assert m.handle(P.motion_command(1, np.zeros(7)), 0.0) is not None


# -- driver against the emulator ---------------------------------------------------------------
@pytest.fixture
def emulator():
    with PA10Emulator(watchdog_s=0.5) as emu:  # generous: the test machine is shared
        yield emu


def make_arm(url, **kw):
    params = dict(link=url, timeout_s=0.5, command_timeout_s=2.0)
    params.update(kw)
    return open_device("arm", "pa10", **params)


def test_start_up_and_shut_down_sequences(emulator):
    arm = make_arm(emulator.url)
    arm.configure()
    arm.activate()
    assert wait_for(lambda: len(emulator.model.history) > 12)
    arm.close()
    h = list(emulator.model.history)
    assert h[:8] == [P.ALARM_CLEAR] * 7 + [P.START]  # mhipa10arc: clearAlarms, then 'S'
    assert P.BRAKE_RELEASE not in h  # brakes are released by the 'C' brake bit
    assert set(h[8:-1]) == {P.COMMAND} and h[-1] == P.STOP


def test_driver_moves_as_commanded(emulator):
    arm = make_arm(emulator.url)
    arm.configure()
    try:
        s0 = arm.read()
        assert np.allclose(s0.joints.position, READY_Q, atol=1e-5)
        assert np.allclose(s0.tool_pose.position, [0.6, 0, 0], atol=1e-5)
        arm.activate()
        v = np.array([0.02, -0.01, 0.0])
        arm.write(Twist(v, [0.0, 0.0, 0.0]))
        assert wait_for(lambda: np.linalg.norm(arm.read().joints.position - READY_Q) > 2e-3)
        s1 = arm.read()
        # independent check: the tool-tip velocity of the reported joint speeds, by central
        # differences of the forward kinematics, is the commanded twist
        q, qd, h = s1.joints.position, s1.joints.velocity, 1e-4
        tip = (PA10.fk(q + h * qd)[:3, 3] - PA10.fk(q - h * qd)[:3, 3]) / (2 * h)
        assert np.allclose(tip, v, atol=5e-4)
        dp = s1.tool_pose.position - s0.tool_pose.position
        assert dp @ v / (np.linalg.norm(dp) * np.linalg.norm(v)) > 0.99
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
        assert wait_for(lambda: np.any(arm.read().joints.velocity != 0))
        assert wait_for(lambda: np.all(arm.read().joints.velocity == 0))
        assert arm.state is State.ACTIVE


def test_controller_watchdog_brakes_when_the_sender_stops():
    clock = ManualClock()
    with PA10Emulator(watchdog_s=0.010, clock=clock) as emu:
        arm = make_arm(emu.url)
        arm.configure()
        try:
            arm.activate()
            assert wait_for(lambda: emu.model.packets > 20)
            with emu.lock:  # controller time stands still: no watchdog whatever the load
                assert not emu.model.alarm and emu.model.control
            stop_sender(arm)  # the upper controller goes quiet
            clock.advance(0.008)
            assert wait_for(lambda: emu.model.time >= 0.008)
            assert not emu.model.alarm
            clock.advance(0.004)
            assert wait_for(lambda: emu.model.alarm)
            with emu.lock:
                m = emu.model
                assert m.braked_at - m.last_command_t <= 0.010 + m.cycle_s + 1e-9
                assert np.all(m.qdot == 0) and not m.control
        finally:
            arm.close()


class _TimesOutOnce:
    """The emulator's socket, whose next receive times out although a packet is queued (the
    moment between a receive's timeout and the thread's next look at the clock)."""

    def __init__(self, sock):
        self._sock, self.pending = sock, True

    def recvmsg(self, *a):
        if self.pending:
            self.pending = False
            raise TimeoutError
        return self._sock.recvmsg(*a)

    def __getattr__(self, name):
        return getattr(self._sock, name)


def test_a_stalled_emulator_judges_a_queued_command_by_its_arrival():
    """The emulator's thread stalls 50 ms (5 watchdog periods) right after a receive timed
    out, while the host's next command is already queued: no communication alarm, since the
    command arrived within the watchdog (a real controller is not stalled by our machine)."""
    emu = PA10Emulator(watchdog_s=0.010)  # not started: this test steps it by hand
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        emu.sock.settimeout(1.0)
        tx.sendto(P.encode(P.START, 1), emu.address)
        emu._step()
        tx.sendto(P.motion_command(2, np.zeros(7)), emu.address)
        emu._step()
        assert emu.model.control and not emu.model.alarm
        tx.sendto(P.motion_command(3, np.zeros(7)), emu.address)  # arrives now, queued
        time.sleep(0.002)
        real_now = emu.now
        emu.now = lambda: real_now() + 0.050  # the thread got the CPU back 50 ms later
        emu.sock = _TimesOutOnce(emu.sock)
        emu._step()                           # the timed-out receive
        assert not emu.model.alarm and emu.model.control
        emu.now = real_now
        emu._step()                           # the queued command, stamped by the kernel
        assert not emu.model.alarm and emu.model.control and emu.model.packets == 3
    finally:
        tx.close()
        emu.sock.close()


def test_joint_limit_alarm_faults_and_recovers():
    q0 = READY_Q.copy()
    q0[6] = PA10.upper[6] - 0.002
    with PA10Emulator(watchdog_s=0.5, q0=q0) as emu:
        arm = make_arm(emu.url)
        with arm:
            arm._cmd = np.array([0, 0, 0, 0, 0, 0, 0.5])  # bypass the driver's own limit guard
            arm._cmd_t = time.monotonic()
            assert wait_for(lambda: arm._error is not None)
            with pytest.raises(DeviceFault, match="W2 \\(axis 7\\).*position limit"):
                arm.write(Twist.zero())
            assert arm.state is State.FAULT
            arm.recover()
            assert not emu.model.alarm and arm.state is State.INACTIVE


def test_injected_alarm_faults(emulator):
    arm = make_arm(emulator.url)
    with arm:
        emulator.inject_alarm(2, 0x00E0)
        assert wait_for(lambda: arm._error is not None)
        with pytest.raises(DeviceFault, match="S2 \\(axis 2\\) alarm 0x00E0"):
            arm.read()


class ScriptedController(threading.Thread):
    """A UDP 'controller' answering every frame with the same hand-written 78-byte reply,
    its sequence number and type replaced by the command's."""

    def __init__(self, reply: bytes) -> None:
        super().__init__(daemon=True)
        self.reply = reply
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.url = f"udp://127.0.0.1:{self.sock.getsockname()[1]}"
        self.done = threading.Event()

    def run(self) -> None:
        while not self.done.is_set():
            try:
                raw, addr = self.sock.recvfrom(4096)
            except TimeoutError:
                continue
            self.sock.sendto(self.reply[:4] + raw[4:6] + self.reply[6:], addr)

    def stop(self) -> None:
        self.done.set()
        self.join()
        self.sock.close()


def test_reply_with_impossible_angles_faults():
    max_angles = REPLY_C[:6] + bytes.fromhex("0000 7FFFFFFF 0000 0000") * 7 + REPLY_C[-2:]
    ctl = ScriptedController(max_angles)
    ctl.start()
    try:
        arm = make_arm(ctl.url)
        with pytest.raises(DeviceFault, match="implausible joint angles: S1 \\(axis 1\\)"):
            arm.configure()
        assert arm.state is State.UNCONFIGURED  # undone; configure may be retried
        arm.close()
    finally:
        ctl.stop()


def test_emulator_survives_junk_and_serves_afterwards(emulator):
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rng = random.Random(3)
    junk = [bytes.fromhex("FF FE FE B7 00 41"), b"", b"\x00" * 3,
            bytes.fromhex("FF FE FC B7 00 41 00FF")]
    junk += [bytes(rng.randrange(256) for _ in range(rng.randrange(1, 200))) for _ in range(200)]
    for raw in junk:
        tx.sendto(raw, emulator.address)
    tx.close()
    assert wait_for(lambda: emulator.model.rejected >= len(junk))
    assert emulator.running and emulator.errors == 0
    with make_arm(emulator.url) as arm:
        assert np.allclose(arm.read().joints.position, READY_Q, atol=1e-5)


def test_link_takes_only_the_controllers_datagrams_and_drains_a_bounded_number(emulator):
    arm = make_arm(emulator.url)
    with arm:
        link = arm._link
        stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        for _ in range(2000):  # a flood from another port: the connected socket refuses it
            stranger.sendto(REPLY_C, link.local)
        stranger.close()
        stop_sender(arm)
        quiet_since = time.monotonic()  # late replies to the last cycles: let them all land
        while time.monotonic() - quiet_since < 0.5:
            if link.drain() > 0:
                quiet_since = time.monotonic()
            time.sleep(0.01)
        # 100 stale frames from the controller's own address: one drain drops DRAIN_MAX
        for _ in range(100):
            emulator.sock.sendto(REPLY_C, link.local)
        assert link.drain() == DRAIN_MAX
        n = DRAIN_MAX
        while (k := link.drain()) > 0:
            n += k
        assert n == 100  # none of the stranger's 2000 datagrams was queued


def test_emulator_param_runs_in_process_and_remote_needs_allow_remote():
    arm = open_device("arm", "pa10", emulator={"watchdog_s": 0.5}, timeout_s=0.5)
    with arm:
        assert arm.emulator is not None
        assert arm.identity()["emulated"] is True
        assert np.allclose(arm.read().joints.position, READY_Q, atol=1e-5)
        with pytest.raises(ValueError, match="base frame"):
            arm.write(Twist([0, 0, 0], [0, 0, 0], header=Header(frame_id="camera")))
    assert arm.emulator is None
    remote = open_device("arm", "pa10", link="udp://10.1.2.3:5000")
    with pytest.raises(DeviceFault, match="allow_remote"):
        remote.configure()


def test_emulator_starts_at_the_given_angles():
    q0 = [0.3, -0.2, 0.1, 1.2, -0.4, 0.5, 0.25]  # within every joint's limits
    with open_device("arm", "pa10", emulator={"q0": q0, "watchdog_s": 0.5},
                     timeout_s=0.5) as arm:
        np.testing.assert_allclose(arm.read().joints.position, q0, atol=1e-5)


@pytest.mark.parametrize(("flat", "hint"), [
    ({"emulate": True}, "`emulate: true` is now `emulator: {}`"),
    ({"emulate": False}, "`emulate: false` is no `emulator` key"),
    ({"emulate_q0": [0.0] * 7}, "`emulate_q0` moved to `emulator: {q0: …}`"),
    ({"emulate_watchdog_s": 0.5}, "`emulate_watchdog_s` moved to `emulator: {watchdog_s: …}`"),
    ({"emulate_process": True}, "`emulate_process` moved to `emulator: {process: …}`"),
])
def test_old_flat_emulator_keys_are_refused_with_what_replaced_them(flat, hint):
    key = next(iter(flat))
    with pytest.raises(ParamsError) as exc:
        open_device("arm", "pa10", **flat)
    assert f"arm backend 'pa10': {key}: " in str(exc.value)
    assert hint in str(exc.value)
    assert "unknown parameter" not in str(exc.value)


class TestPA10Contract(EmulatorFaults, BackendContract):
    """Silence, truncated replies, bad params, failing hooks, leftovers (vfd_hal.testing)."""

    KIND, BACKEND = "arm", "pa10"
    PARAMS = {"emulator": {"watchdog_s": 0.5}, "timeout_s": 0.5, "command_timeout_s": 2.0}
    BAD_PARAMS = [({"qdot_limits": [1.0] * 6}, "qdot_limits"),
                  ({"angle_margin_rad": 0.0}, "angle_margin_rad"),
                  ({"cycle_s": 0.01}, "cycle_s"),
                  ({"emulator": {"watchdog_s": 0.0}}, "emulator.watchdog_s: .*greater than 0"),
                  ({"emulator": {"q0": [0.0] * 6}}, "emulator.q0: .*7 joint angles"),
                  ({"emulator": {"no_such": 1}}, "emulator.no_such: unknown parameter")]
