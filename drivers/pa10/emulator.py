"""An emulated PA-10 servo controller on the UDP link (one datagram per ARCNET frame).

`ControllerModel` is the controller's behaviour with time passed in (pure, testable in
controller time). `PA10Emulator` runs it in a thread (`vfd_hal.emulation.ThreadedEmulator`)
on a loopback UDP port, timed by the monotonic clock (kernel receive timestamps) or by an
injected clock (`clock=`, e.g. a `ManualClock`) for deterministic tests.

Behaviour (see protocol.py for the sources; mhipa10arc's driver.cpp gives the sequence a real
host uses: 'A' for every axis, then 'S', then a 'C' every cycle, 'E' at the end):
* Frames are ARCNET frames as a packet socket carries them: 6 bytes for S/T/E, 8 for A, 50
  for C, and a 78-byte reply whose offset byte is set as the kernel sets it; the reply's
  offset[1] is `junk_byte` (undefined on a real card). A reply goes to the command's
  source node.
* Frames not addressed to the controller, or malformed in any way (too short, wrong length
  for the offset byte, unknown type, sequence > 0x7F, an 'A' without its axis number, a 'C'
  of the wrong size), are dropped and counted in `rejected`; the controller keeps serving.
* 'S' starts control with the brakes on. 'C' sets per-axis speed commands; an axis moves
  only under control, with servo power on and the brake bit clear in the command. Torque
  mode needs dynamics the emulator does not have: such an axis holds. 'T' (brake release)
  is answered but moves nothing (mhipa10arc never sends it). 'E' stops control, zeroes the
  speeds and applies the brakes. 'A' clears one axis' alarm; once no axis has an alarm, the
  controller's own alarm clears too and it waits for 'S'.
* Every valid command gets a reply carrying the 7-axis status block, with the command's
  sequence number and type.
* The speeds are integrated at the 2 ms cycle.
* Joint limits: an axis that would pass its limit stops at the limit. Its status gets the
  limit bit and alarm 0x0080. Every axis then stops and brakes.
* Watchdog: under control, no 'C' for `watchdog_s` (10 ms) of controller time stops and
  brakes every axis. Each axis gets alarm 0x0FF0 and the controller gets 0x0050.
* Fault injection: `silence()`, `malform_next(n)` (truncated replies), `inject_alarm(axis,
  code)`.
Torques are reported as 0: the emulator has no dynamics.
"""

from __future__ import annotations

import select
import socket
import struct
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from vfd_drivers.pa10 import protocol as P
from vfd_drivers.pa10.model import PA10, READY_Q
from vfd_hal.emulation import EmulatorProcess as BaseEmulatorProcess
from vfd_hal.emulation import ThreadedEmulator

CYCLE_S = 0.002
WATCHDOG_S = 0.010


@dataclass
class ControllerModel:
    """PA-10 controller state machine and joint integrator, driven by explicit time."""

    q: np.ndarray = field(default_factory=lambda: READY_Q.copy())
    watchdog_s: float = WATCHDOG_S
    cycle_s: float = CYCLE_S
    lower: np.ndarray = field(default_factory=lambda: PA10.lower.copy())
    upper: np.ndarray = field(default_factory=lambda: PA10.upper.copy())

    def __post_init__(self) -> None:
        self.q = np.asarray(self.q, dtype=float).copy()
        self.qdot = np.zeros(P.N_AXES)
        self.cmd = np.zeros(P.N_AXES)
        self.cmd_active = np.zeros(P.N_AXES, dtype=bool)
        self.axis_alarm = np.zeros(P.N_AXES, dtype=int)
        self.limit_bits = np.zeros(P.N_AXES, dtype=int)
        self.comm_alarm = 0
        self.control = False
        self.brakes_released = False
        self.last_command_t: float | None = None
        self.time = 0.0
        self.braked_at: float | None = None  # controller time of the last forced stop
        self.packets = 0
        self.rejected = 0  # frames dropped as malformed or not for the controller
        self.junk_byte = 0x00  # offset[1] of replies: undefined on a real card
        self.history: deque[bytes] = deque(maxlen=512)  # types of the valid frames, in order

    @property
    def alarm(self) -> bool:
        return bool(self.comm_alarm or self.axis_alarm.any())

    def _brake(self, now: float, *, end_control: bool = False) -> None:
        if end_control:  # an alarm ends control: the host must clear it and send 'S' again
            self.control = False
        self.cmd[:] = 0.0
        self.cmd_active[:] = False
        self.qdot[:] = 0.0
        self.brakes_released = False
        self.braked_at = now

    def advance(self, now: float) -> None:
        """Integrate from the last time to `now` in cycle steps; apply limits and watchdog."""
        while self.time + self.cycle_s <= now + 1e-12:
            t = self.time + self.cycle_s
            if (self.control and self.last_command_t is not None
                    and t - self.last_command_t > self.watchdog_s + 1e-12):
                self.axis_alarm[:] = P.ALARM_COMM_TIMEOUT
                self.comm_alarm = P.COMM_ALARM_COMM_TIMEOUT
                self.control = False
                self._brake(t)
            moving = self.control and self.brakes_released and not self.alarm
            self.qdot = np.where(self.cmd_active, self.cmd, 0.0) if moving else np.zeros(7)
            q_new = self.q + self.qdot * self.cycle_s
            over = (q_new > self.upper) | (q_new < self.lower)
            if over.any():
                q_new = np.clip(q_new, self.lower, self.upper)
                self.limit_bits = np.where(q_new >= self.upper, P.ST_POS_LIMIT, 0) | np.where(
                    q_new <= self.lower, P.ST_NEG_LIMIT, 0)
                self.axis_alarm[over] = P.ALARM_POSITION_LIMIT
                self._brake(t, end_control=True)
            self.q = q_new
            self.time = t

    def handle(self, raw: bytes, now: float) -> bytes | None:
        """Process one host frame at controller time `now`; the reply (None if dropped)."""
        self.advance(now)
        try:
            pkt = P.decode(raw)
            if pkt.receiver != P.CONTROLLER_ID:
                raise P.ProtocolError(f"frame for node 0x{pkt.receiver:02X}")
            if pkt.type == P.ALARM_CLEAR:
                axis = P.decode_alarm_clear(pkt)
                if not 1 <= axis <= P.N_AXES:
                    raise P.ProtocolError(f"alarm clear of axis {axis}")
            elif pkt.type == P.COMMAND:
                axes, _comm = P.decode_motion_command(pkt)
            elif pkt.data:
                raise P.ProtocolError(f"{pkt.type!r} with {len(pkt.data)} bytes of data")
        except P.ProtocolError:
            self.rejected += 1  # a real controller drops frames it cannot parse
            return None
        self.packets += 1
        self.history.append(pkt.type)
        if pkt.type == P.START and not self.alarm:
            self.control = True
            self.cmd[:] = 0.0
            self.cmd_active[:] = False
            self.last_command_t = now
        elif pkt.type == P.STOP:
            self.control = False
            self._brake(now)
        elif pkt.type == P.ALARM_CLEAR:
            self.axis_alarm[axis - 1] = 0
            self.limit_bits[axis - 1] = 0
            if not self.axis_alarm.any():
                self.comm_alarm = 0
        elif pkt.type == P.COMMAND:
            self.last_command_t = now
            for i, a in enumerate(axes):
                on = bool(a.status & P.CMD_POWER_ON) and not a.status & P.CMD_BRAKE_ON
                torque_mode = bool(a.status & P.CMD_TORQUE_MODE)
                self.cmd_active[i] = on and not torque_mode and self.control
                self.cmd[i] = a.speed * P.RADS_PER_SPEED_COUNT if self.cmd_active[i] else 0.0
            self.brakes_released = bool(self.cmd_active.any())
        return self.reply(pkt.type, pkt.seq, receiver=pkt.sender)

    def reply(self, kind: bytes, seq: int, receiver: int = P.HOST_ID) -> bytes:
        axes = []
        for i in range(P.N_AXES):
            status = int(self.axis_alarm[i]) | int(self.limit_bits[i])
            if not self.control:
                status |= P.ST_POWER_OFF
            axes.append(P.AxisState(status, int(round(self.q[i] / P.RAD_PER_COUNT)),
                                    int(round(self.qdot[i] / P.RADS_PER_SPEED_COUNT)), 0))
        comm = self.comm_alarm | 0x0004 | 0x0008 | 0x2000  # 100 V on, e-stop & limit sw. open
        return P.encode_reply(kind, seq, axes, comm, receiver=receiver, offset1=self.junk_byte)


class PA10Emulator(ThreadedEmulator):
    """The controller model behind a loopback UDP socket, in a background thread.

    `clock` (seconds, e.g. a `vfd_hal.emulation.ManualClock`) replaces the monotonic clock
    and the kernel's receive timestamps: controller time then moves only with that clock.
    """

    thread_name = "pa10-emulator"

    def __init__(self, port: int = 0, *, q0=None, watchdog_s: float = WATCHDOG_S,
                 cycle_s: float = CYCLE_S, host: str = "127.0.0.1", clock=None) -> None:
        super().__init__()
        self.model = ControllerModel(READY_Q.copy() if q0 is None else np.asarray(q0, float),
                                     watchdog_s=watchdog_s, cycle_s=cycle_s)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host, port))
        self.sock.settimeout(cycle_s)
        self._clock = clock
        # kernel receive timestamps: the watchdog judges packets by when they arrived, not by
        # when this (Python) thread got round to them, so emulator scheduling delays on a
        # busy machine do not fake a silent host
        self._stamped = clock is None and hasattr(socket, "SO_TIMESTAMPNS")
        if self._stamped:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_TIMESTAMPNS, 1)
        self._wall_offset = time.time() - time.monotonic()
        self.address = self.sock.getsockname()
        self.url = f"udp://{self.address[0]}:{self.address[1]}"
        self.lock = self._lock  # tests read the model under it
        self._t0 = time.monotonic() if clock is None else clock()

    def now(self) -> float:
        t = time.monotonic() if self._clock is None else self._clock()
        return t - self._t0

    def inject_alarm(self, axis: int, code: int) -> None:
        """Raise alarm `code` on `axis` (1 … 7): the controller stops and brakes."""
        with self._lock:
            self.model.advance(self.now())
            self.model.axis_alarm[axis - 1] = code
            self.model._brake(self.model.time, end_control=True)

    def _step(self) -> None:
        try:
            raw, anc, _flags, addr = self.sock.recvmsg(4096, 64)
        except TimeoutError:
            now = self.now()
            # this thread may have lost the CPU between the timed-out receive and `now`: a
            # packet that came in meanwhile is judged by its own arrival time on the next
            # step, never by a `now` taken after it (a stalled emulator is no silent host)
            if select.select([self.sock], [], [], 0.0)[0]:
                return
            with self._lock:
                self.model.advance(now)
            return
        except OSError:
            if self._stop.is_set():
                return
            raise
        arrived = self.now()
        for level, kind, data in anc:
            if level == socket.SOL_SOCKET and kind == socket.SO_TIMESTAMPNS and len(data) >= 16:
                sec, nsec = struct.unpack("qq", data[:16])
                arrived = min(arrived, sec + nsec * 1e-9 - self._wall_offset - self._t0)
        with self._lock:
            reply = self.model.handle(raw, arrived)
        if reply is None or self.silent:
            return
        if self._take_malform():
            reply = reply[:40]
        self.sock.sendto(reply, addr)

    def _close(self) -> None:
        self.sock.close()


class EmulatorProcess(BaseEmulatorProcess):
    """A PA10Emulator in its own process (`python -m vfd_drivers.pa10.emulator`): its 2 ms
    cycle and watchdog keep time however busy the interpreter that runs the driver is (one
    GIL per process). It stops when its stdin closes, so it never outlives the driver's
    process. `url` is its udp:// endpoint."""

    def __init__(self, q0=None, watchdog_s: float = WATCHDOG_S) -> None:
        args = ["--watchdog-s", str(watchdog_s)]
        if q0 is not None:
            args += ["--q0", ",".join(repr(float(v)) for v in q0)]
        super().__init__("vfd_drivers.pa10.emulator", args, expect="udp://", name="PA-10")
        self.url: str = self.endpoint


def main(argv: list[str] | None = None) -> int:
    """Serve one emulator on a free loopback port; print its URL; stop when stdin closes."""
    import argparse
    import sys

    ap = argparse.ArgumentParser(prog="python -m drivers.pa10.emulator")
    ap.add_argument("--port", type=int, default=0)
    ap.add_argument("--watchdog-s", type=float, default=WATCHDOG_S)
    ap.add_argument("--q0", default=None, help="comma-separated start angles (rad)")
    args = ap.parse_args(argv)
    q0 = None if args.q0 is None else [float(v) for v in args.q0.split(",")]
    em = PA10Emulator(args.port, q0=q0, watchdog_s=args.watchdog_s).start()
    print(em.url, flush=True)
    try:
        sys.stdin.read()  # returns at EOF: the parent closed the pipe or died
    finally:
        em.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
