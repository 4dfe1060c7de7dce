"""`pa10` arm backend: the PA-10 servo controller over ARCNET (or UDP), velocity control.

Frames, their sources (mhipa10arc in naderman/orca-robotics; Linux arc-rawmode.c) and the
scaling are in `vfd_drivers.pa10.protocol`; the links in `vfd_drivers.pa10.link`.

Lifecycle (the start-up and shut-down sequences of mhipa10arc's driver.cpp):
* configure: open the link (with `emulator: {...}`, first start the emulator on a free
  loopback port: a thread of this process, or its own process with `process: true`), clear
  every axis' alarm ('A' for axes 1…7), start control ('S'), then start the sender thread.
  The thread sends a 'C' packet every `cycle_s` (2 ms), because the controller stops and
  brakes after 10 ms without one. Until activation those packets hold:
  servo power on, brake bit set, speed zero.
* activate: setpoint reset to zero speed at the current angles; the next 'C' packets clear
  the brake bit. No 'T' (brake release) is ever sent: mhipa10arc releases the brakes through
  the command's brake bit and never uses 'T'.
* write(Twist): a tool-tip twist in the base frame becomes joint speeds through the one
  PA-10 model (vfd_drivers.pa10.model: damped least squares, joint-limit and speed-limit
  handling). The sender repeats the latest speeds. If no write comes for
  `command_timeout_s`, it sends zero speed: the driver's own command watchdog.
* read(): ArmState from the latest reply: angles, speeds, torques and the tool pose (FK).
* safe stop: zero speed and brakes on. On a fault or close, also 'E' (stop control).
* faults: an alarm in a reply, no valid reply for `timeout_s`, a malformed frame, a reply
  whose joint angles lie beyond the joint limits by more than `angle_margin_rad` (the
  controller stops every axis at its limit: such a reply is corrupt, never a pose). The
  sender thread zeroes the command at once and the next read()/write() raises the fault.
* recover: 'A' for every axis, then 'S' and the holding sender again.

Replies are matched by sequence number (as mhipa10arc does); older replies are skipped. Each
cycle drops at most `link.DRAIN_MAX` stale frames and waits at most one cycle for its reply,
so datagrams from elsewhere (refused by the connected UDP socket anyway) or a flood cannot
stretch the command period without bound.

Efforts are the motor-side torques that the controller reports (counts/4096 × rated motor
torque). The gear ratios are not in the public sources, so the driver does not convert them
to link torques.
"""

from __future__ import annotations

import threading
import time

import numpy as np
from pydantic import Field, field_validator

from vfd_drivers.pa10 import protocol as P
from vfd_drivers.pa10.link import Link, open_link
from vfd_drivers.pa10.model import JOINT_NAMES, PA10, QDOT_MAX
from vfd_hal.device import Arm, Params
from vfd_hal.emulation import EmulatorParams, moved_to_emulator
from vfd_hal.errors import DeviceFault, DeviceTimeout
from vfd_hal.kinematics import matrix_to_quaternion
from vfd_hal.kinematics import warm_up as kinematics_warm_up
from vfd_hal.types import ArmState, Header, JointState, Pose, Twist

BASE_FRAMES = ("", "base", "base_link", "pa10_base")


class PA10EmulatorParams(EmulatorParams):
    """The PA-10 emulator (`vfd_drivers.pa10.emulator`) the driver starts on a free loopback
    port."""

    q0: list[float] | None = Field(None, description="start angles, rad (7); else the "
                                   "hardware-in-the-loop plant's, else the ready pose")
    watchdog_s: float = Field(0.010, gt=0, description="the emulated controller's command "
                              "watchdog, s (the real one: 10 ms)")
    process: bool = Field(False, description="run the emulator in its own process (keeps "
                          "its 2 ms cycle under a busy interpreter)")

    @field_validator("q0")
    @classmethod
    def _seven(cls, v: list[float] | None) -> list[float] | None:
        if v is not None and len(v) != 7:
            raise ValueError("needs 7 joint angles (rad)")
        return v


class PA10Params(Params):
    link: str = Field("udp://127.0.0.1:50210",
                      description="arcnet://IFACE (raw ARCNET, Linux) or udp://HOST:PORT")
    allow_remote: bool = Field(False, description="allow a non-loopback udp:// address")
    cycle_s: float = Field(0.002, gt=0, le=0.005, description="command cycle (controller: 2 ms)")
    timeout_s: float = Field(0.05, gt=0, description="fault after this long without a reply")
    command_timeout_s: float = Field(0.1, gt=0, description="zero speed without a write")
    qdot_limits: list[float] = Field(default_factory=lambda: QDOT_MAX.tolist(),
                                     description="joint speed limits, rad/s (7)")
    damping: float = Field(1e-3, ge=0, description="DLS damping factor")
    limit_margin: float = Field(0.1, gt=0, description="slow-down zone before a limit, rad")
    angle_margin_rad: float = Field(0.1, gt=0, le=1.0, description="a reported angle beyond "
                                    "a joint limit by more than this is a corrupt reply")
    controller_id: int = Field(P.CONTROLLER_ID, ge=1, le=255,
                               description="ARCNET node ID of the controller")
    host_id: int = Field(P.HOST_ID, ge=1, le=255, description="ARCNET node ID of this host")
    emulator: PA10EmulatorParams | None = Field(
        None, description="serve the link with the PA-10 emulator (`link` is then unused); "
        "absent or null: the real controller")
    frame_id: str = Field("base_link", description="base frame of states and twists")

    moved_keys = moved_to_emulator(emulate_q0="q0", emulate_watchdog_s="watchdog_s",
                                   emulate_process="process")

    @field_validator("qdot_limits")
    @classmethod
    def _seven_positive(cls, v: list[float]) -> list[float]:
        if len(v) != 7 or any(x <= 0 for x in v):
            raise ValueError("needs 7 positive joint speed limits (rad/s)")
        return v


class PA10Arm(Arm):
    """Mitsubishi PA-10-7C through its servo controller."""

    Params = PA10Params

    def __init__(self, params=None, context=None) -> None:
        super().__init__(params, context)
        self.emulator = None
        self._link: Link | None = None
        self._seq = P.Sequencer()
        self._io = threading.Lock()  # one exchange at a time on the link
        self._state_lock = threading.Lock()
        self._reply: P.ArmReply | None = None
        self._last_reply_t = 0.0
        self._cmd = np.zeros(7)
        self._cmd_t = 0.0
        self._brake = True
        self._error: DeviceFault | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.cycles = 0
        self.max_cycle_gap_s = 0.0  # longest time between two sent commands (diagnostics)

    # -- link exchange --------------------------------------------------------------------
    def _exchange(self, packet_fn, timeout: float | None = None) -> P.ArmReply | P.Packet:
        """Send the frame built by `packet_fn(seq)`; return the reply with the same seq."""
        timeout = self.params.timeout_s if timeout is None else timeout
        assert self._link is not None
        prm = self.params
        with self._io:
            seq = self._seq.next()
            packet = packet_fn(seq)
            self._link.drain()
            self._link.send(packet)
            deadline = time.monotonic() + timeout
            while True:
                raw = self._link.recv(max(0.0, deadline - time.monotonic()))
                if raw is None:
                    raise DeviceTimeout(f"no reply to {P.TYPES[packet[5:6]]!r} (seq {seq}) "
                                        f"on {self._link.description} within "
                                        f"{timeout * 1000:.0f} ms")
                reply = P.decode_reply(raw, controller=prm.controller_id, host=prm.host_id)
                if reply.seq == seq:
                    break  # else a stale reply to an earlier, timed-out packet
            if packet[5:6] == P.COMMAND and not isinstance(reply, P.ArmReply):
                raise P.ProtocolError(f"motion reply (seq {seq}) without a status block")
        if isinstance(reply, P.ArmReply):
            bad = reply.implausible_angles(PA10.lower, PA10.upper, prm.angle_margin_rad)
            if bad:
                raise P.ProtocolError("reply with implausible joint angles: "
                                      + "; ".join(bad))
            with self._state_lock:
                self._reply = reply
                self._last_reply_t = time.monotonic()
        return reply

    def _check_alarms(self, reply) -> None:
        if isinstance(reply, P.ArmReply):
            alarms = reply.alarms()
            if alarms:
                gap = self.max_cycle_gap_s * 1e3
                raise DeviceFault("controller alarm: " + "; ".join(alarms)
                                  + f" (longest gap between our commands so far: {gap:.1f} ms)")

    # -- sender thread --------------------------------------------------------------------
    def _start_sender(self) -> None:
        self._stop.clear()
        self._error = None
        self._last_reply_t = time.monotonic()
        self._thread = threading.Thread(target=self._sender, name="pa10-sender", daemon=True)
        self._thread.start()

    def _stop_sender(self) -> None:
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=5.0)
        self._thread = None

    def _sender(self) -> None:
        cycle = self.params.cycle_s
        next_t = time.monotonic()
        last_sent = next_t
        while not self._stop.is_set():
            now = time.monotonic()
            self.max_cycle_gap_s = max(self.max_cycle_gap_s, now - last_sent)
            last_sent = now
            with self._state_lock:
                stale = now - self._cmd_t > self.params.command_timeout_s
                qdot = np.zeros(7) if (stale or self._brake) else self._cmd.copy()
                brake = self._brake
            try:
                reply = self._exchange(lambda s, q=qdot, b=brake: self._frame(
                    P.motion_command(s, q, brake=b)), timeout=cycle)
                self.cycles += 1
                self._check_alarms(reply)
            except DeviceTimeout as exc:
                if time.monotonic() - self._last_reply_t > self.params.timeout_s:
                    self._fail(DeviceTimeout(f"{exc}; no valid reply for "
                                             f"{self.params.timeout_s * 1000:.0f} ms"))
                    return
            except DeviceFault as exc:
                self._fail(exc)
                return
            next_t += cycle
            delay = next_t - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
            else:
                next_t = time.monotonic()  # late: do not burst to catch up

    def _fail(self, exc: DeviceFault) -> None:
        with self._state_lock:
            self._cmd[:] = 0.0
            self._brake = True
            self._error = exc

    def _raise_pending(self) -> None:
        if self._error is not None:
            raise self._error

    # -- lifecycle hooks ------------------------------------------------------------------
    def _on_configure(self) -> None:
        link = self.params.link
        emu = self.params.emulator
        if emu is not None:
            from vfd_drivers.pa10.emulator import PA10Emulator

            # a hardware-in-the-loop plant (sim/hil.py) may give the start angles and wants
            # the emulator's joints
            q0 = emu.q0
            if q0 is None:
                q0 = self.context.shared.get("pa10.emulate_q0")
            if emu.process:
                from vfd_drivers.pa10.emulator import EmulatorProcess

                self.emulator = EmulatorProcess(q0, emu.watchdog_s)
            else:
                self.emulator = PA10Emulator(q0=q0, watchdog_s=emu.watchdog_s).start()
            self.context.shared["pa10.joints"] = self._joints_now
            link = self.emulator.url
        # the DLS kernel loaded now, not in the first write() while the sender holds the arm
        kinematics_warm_up()
        # a failure from here on is undone by the base class (_on_close tears down)
        self._link = open_link(link, allow_remote=self.params.allow_remote,
                               controller_id=self.params.controller_id,
                               host_id=self.params.host_id)
        self._brake = True
        self._start_control()
        self._cmd_t = time.monotonic()
        self._start_sender()

    def _frame(self, packet: bytes) -> bytes:
        """`packet` addressed from this host to the controller (node IDs from params)."""
        return bytes((self.params.host_id, self.params.controller_id)) + packet[2:]

    def _start_control(self) -> None:
        """'A' for every axis, then 'S' (mhipa10arc Driver::enable: clearAlarms,
        startMotionControl); a remaining alarm is a fault."""
        for axis in range(1, P.N_AXES + 1):
            self._exchange(lambda s, a=axis: self._frame(P.alarm_clear(s, a)))
        self._check_alarms(self._exchange(lambda s: self._frame(P.encode(P.START, s))))

    def _on_activate(self) -> None:
        self._raise_pending()
        with self._state_lock:
            self._cmd[:] = 0.0  # setpoint reset: zero speed at the current angles
            self._cmd_t = time.monotonic()
            self._brake = False  # the next 'C' packets clear the brake bit

    def _on_deactivate(self) -> None:
        with self._state_lock:
            self._brake = True

    def _safe_stop(self) -> None:
        with self._state_lock:
            self._cmd[:] = 0.0
            self._brake = True
        dead = self._error is not None or self._thread is None
        if self._link is not None and (dead or self.state.value in ("fault", "finalized")):
            self._stop_sender()
            try:
                self._exchange(lambda s: self._frame(P.encode(P.STOP, s)))
            except DeviceFault:
                pass  # the controller brakes on its own watchdog anyway

    def _on_recover(self) -> None:
        self._stop_sender()
        self._start_control()
        with self._state_lock:
            self._error = None
            self._cmd_t = time.monotonic()
        self._start_sender()

    def _on_close(self) -> None:
        self._stop_sender()
        if self._link is not None:
            try:
                self._exchange(lambda s: self._frame(P.encode(P.STOP, s)))
            except DeviceFault:
                pass
        self._teardown()

    def _teardown(self) -> None:
        if self._link is not None:
            self._link.close()
            self._link = None
        if self.emulator is not None:
            self.emulator.stop()
            self.emulator = None

    # -- data -----------------------------------------------------------------------------
    def joint_positions(self) -> np.ndarray:
        with self._state_lock:
            if self._reply is None:
                raise DeviceFault("no controller reply yet")
            return self._reply.angles()

    def _joints_now(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Angles and speeds of the latest reply (None before the first)."""
        with self._state_lock:
            reply = self._reply
        return None if reply is None else (reply.angles(), reply.speeds())

    def _read(self) -> ArmState:
        self._raise_pending()
        with self._state_lock:
            reply = self._reply
        if reply is None:
            raise DeviceFault("no controller reply yet")
        q = reply.angles()
        T = PA10.fk(q)
        header = Header(stamp=self.context.now(), seq=self.cycles, frame_id=self.params.frame_id)
        joints = JointState(list(JOINT_NAMES), q, reply.speeds(), reply.motor_torques(), header)
        pose = Pose(T[:3, 3].copy(), matrix_to_quaternion(T[:3, :3]), header)
        return ArmState(joints, pose, header)

    def identity(self) -> dict:
        """The link, the emulator, the cycle counters and the latest reply's status words
        (controller and per axis, raw and decoded). The PA-10 protocol carries no serial
        number or firmware version."""
        from vfd_drivers.pa10.model import ATTACHMENTS
        from vfd_hal.calibration import RigidTransform

        with self._state_lock:
            reply = self._reply
        out = {**super().identity(), "model": "Mitsubishi PA-10-7C servo controller",
               "link": self._link.description if self._link is not None else self.params.link,
               "emulated": self.params.emulator is not None, "cycle_s": self.params.cycle_s,
               "cycles": self.cycles, "max_cycle_gap_ms": round(self.max_cycle_gap_s * 1e3, 3),
               "units": {"position": "rad", "velocity": "rad/s",
                         "effort": "N·m at the motor (rated torque × counts/4096)",
                         "tool_pose": "m, xyzw"},
               "tool_frame": {"parent": "flange", **RigidTransform.from_matrix(
                   ATTACHMENTS["tool_tip"]).model_dump(exclude_none=True)},
               "brakes": "on" if self._brake else "released"}
        if reply is not None:
            out["status"] = {"controller": f"0x{reply.comm_status:04X}",
                             "axes": [f"0x{a.status:04X}" for a in reply.axes],
                             "alarms": reply.alarms()}
        return out

    def _write(self, command: Twist) -> None:
        self._raise_pending()
        if not isinstance(command, Twist):
            raise TypeError(f"write() takes a Twist, got {type(command).__name__}")
        if command.header.frame_id not in BASE_FRAMES + (self.params.frame_id,):
            raise ValueError(f"write(): twist must be in the base frame "
                             f"({self.params.frame_id!r}), got {command.header.frame_id!r}")
        qdot = PA10.twist_to_joint_velocity(
            self.joint_positions(), command.as_vector(), self.params.damping,
            np.asarray(self.params.qdot_limits), limit_margin=self.params.limit_margin)
        with self._state_lock:
            self._cmd = qdot
            self._cmd_t = time.monotonic()
