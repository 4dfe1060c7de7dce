"""An emulated PA-10 servo controller on the UDP link (one datagram per 256-byte packet).

`ControllerModel` is the controller's behaviour with time passed in (pure, testable in
controller time). `PA10Emulator` runs it in a thread on a loopback UDP port.

Behaviour (see protocol.py for the packet sources):
* 'S' starts control with the brakes on; 'T' releases the brakes; 'C' sets per-axis speed
  commands; axes move only with control started, brakes released, and, in the command,
  servo power on and brake bit clear. 'E' stops control, zeroes the speeds and applies the
  brakes. 'A' clears one axis' alarm; once no axis has an alarm, the controller's own alarm
  clears too and it waits for 'S'.
* Every command gets a reply carrying the 7-axis status block, with the command's sequence
  number and type.
* The speeds are integrated at the 2 ms cycle.
* Joint limits: an axis that would pass its limit stops at the limit. Its status gets the
  limit bit and alarm 0x0080. Every axis then stops and brakes.
* Watchdog: under control, no 'C' for `watchdog_s` (10 ms) of controller time stops and
  brakes every axis. Each axis gets alarm 0x0FF0 and the controller gets 0x0050.
* Fault injection: `silence`, `malformed` (a truncated reply), `inject_alarm(axis, code)`.
Torques are reported as 0: the emulator has no dynamics.
"""

from __future__ import annotations

import socket
import struct
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from vfd_drivers.pa10 import protocol as P
from vfd_drivers.pa10.model import PA10, READY_Q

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
        """Process one host packet at controller time `now`; the reply (None if unparsable)."""
        self.advance(now)
        try:
            pkt = P.decode(raw)
        except P.ProtocolError:
            return None  # a real controller drops frames it cannot parse
        if pkt.sender != P.HOST_ID or pkt.receiver != P.CONTROLLER_ID:
            return None
        self.packets += 1
        if pkt.type == P.START and not self.alarm:
            self.control = True
            self.brakes_released = False
            self.cmd[:] = 0.0
            self.last_command_t = now
        elif pkt.type == P.BRAKE_RELEASE and self.control and not self.alarm:
            self.brakes_released = True
            self.last_command_t = now
        elif pkt.type == P.STOP:
            self.control = False
            self._brake(now)
        elif pkt.type == P.ALARM_CLEAR:
            axis = P.decode_alarm_clear(pkt)
            self.axis_alarm[axis - 1] = 0
            self.limit_bits[axis - 1] = 0
            if not self.axis_alarm.any():
                self.comm_alarm = 0
        elif pkt.type == P.COMMAND:
            axes, _comm = P.decode_motion_command(pkt)
            self.last_command_t = now
            for i, a in enumerate(axes):
                on = bool(a.status & P.CMD_POWER_ON) and not a.status & P.CMD_BRAKE_ON
                torque_mode = bool(a.status & P.CMD_TORQUE_MODE)
                # torque mode needs dynamics the emulator does not have: such an axis holds
                self.cmd_active[i] = on and not torque_mode
                self.cmd[i] = a.speed * P.RADS_PER_SPEED_COUNT if self.cmd_active[i] else 0.0
        return self.reply(pkt.type, pkt.seq)

    def reply(self, kind: bytes, seq: int) -> bytes:
        moving = self.control and self.brakes_released
        axes = []
        for i in range(P.N_AXES):
            status = int(self.axis_alarm[i]) | int(self.limit_bits[i])
            if not moving:
                status |= P.ST_POWER_OFF
            axes.append(P.AxisState(status, int(round(self.q[i] / P.RAD_PER_COUNT)),
                                    int(round(self.qdot[i] / P.RADS_PER_SPEED_COUNT)), 0))
        comm = self.comm_alarm | 0x0004 | 0x0008 | 0x2000  # 100 V on, e-stop & limit sw. open
        return P.encode_reply(kind, seq, axes, comm)


class PA10Emulator:
    """The controller model behind a loopback UDP socket, in a background thread."""

    def __init__(self, port: int = 0, *, q0=None, watchdog_s: float = WATCHDOG_S,
                 cycle_s: float = CYCLE_S, host: str = "127.0.0.1") -> None:
        self.model = ControllerModel(READY_Q.copy() if q0 is None else np.asarray(q0, float),
                                     watchdog_s=watchdog_s, cycle_s=cycle_s)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host, port))
        self.sock.settimeout(cycle_s)
        # kernel receive timestamps: the watchdog judges packets by when they arrived, not by
        # when this (Python) thread got round to them, so emulator scheduling delays on a
        # busy machine do not fake a silent host
        self._stamped = hasattr(socket, "SO_TIMESTAMPNS")
        if self._stamped:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_TIMESTAMPNS, 1)
        self._wall_offset = time.time() - time.monotonic()
        self.address = self.sock.getsockname()
        self.url = f"udp://{self.address[0]}:{self.address[1]}"
        self.silence = False
        self.malformed = False
        self.lock = threading.Lock()
        self._stop = threading.Event()
        self._t0 = time.monotonic()
        self._thread = threading.Thread(target=self._run, name="pa10-emulator", daemon=True)

    def now(self) -> float:
        return time.monotonic() - self._t0

    def start(self) -> PA10Emulator:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        self.sock.close()

    def __enter__(self) -> PA10Emulator:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def inject_alarm(self, axis: int, code: int) -> None:
        """Raise alarm `code` on `axis` (1 … 7): the controller stops and brakes."""
        with self.lock:
            self.model.advance(self.now())
            self.model.axis_alarm[axis - 1] = code
            self.model._brake(self.model.time, end_control=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                raw, anc, _flags, addr = self.sock.recvmsg(4096, 64)
            except TimeoutError:
                with self.lock:
                    self.model.advance(self.now())
                continue
            except OSError:
                return
            arrived = self.now()
            for level, kind, data in anc:
                if level == socket.SOL_SOCKET and kind == socket.SO_TIMESTAMPNS and len(data) >= 16:
                    sec, nsec = struct.unpack("qq", data[:16])
                    arrived = min(arrived, sec + nsec * 1e-9 - self._wall_offset - self._t0)
            with self.lock:
                reply = self.model.handle(raw, arrived)
                silent, malformed = self.silence, self.malformed
            if reply is None or silent:
                continue
            if malformed:
                reply = reply[:100]
            try:
                self.sock.sendto(reply, addr)
            except OSError:
                return



class EmulatorProcess:
    """A PA10Emulator in its own process (`python -m drivers.pa10.emulator`): its 2 ms cycle
    and watchdog keep time however busy the interpreter that runs the driver is (one GIL per
    process). It stops when its stdin closes, so it never outlives the driver's process."""

    def __init__(self, q0=None, watchdog_s: float = WATCHDOG_S) -> None:
        import subprocess
        import sys

        cmd = [sys.executable, "-m", "vfd_drivers.pa10.emulator", "--watchdog-s", str(watchdog_s)]
        if q0 is not None:
            cmd += ["--q0", ",".join(repr(float(v)) for v in q0)]
        self._proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                      text=True)
        line = self._proc.stdout.readline().strip()
        if not line.startswith("udp://"):
            self._proc.kill()
            raise RuntimeError(f"PA-10 emulator process did not start (said {line!r})")
        self.url: str = line

    def stop(self) -> None:
        try:
            self._proc.stdin.close()
        except OSError:
            pass
        try:
            self._proc.wait(timeout=2.0)
        except Exception:  # noqa: BLE001 - it must go
            self._proc.kill()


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
