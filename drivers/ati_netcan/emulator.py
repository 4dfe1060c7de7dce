"""An ATI Net CAN OEM node on a python-can bus, for hardware-in-the-loop tests.

It answers the requests listed in `vfd_drivers.ati_netcan.protocol` with the frames a
sensor sends, from a background thread (`vfd_hal.emulation.CanEmulator`). The wrench it
serves (N, N·m) is expressed in its calibration's units (`force_unit`, `torque_unit`: the
manual's unit codes), then becomes strain gauges through the inverse of its calibration,
gauges = C⁻¹·(wrench·counts) + offset, rounded to int16 as on the wire.

Defaults: a metric calibration in N and N·mm (unit codes 2 and 4) with 1,000,000 counts per
N and 1,000 counts per N·mm — the resolution of the 1,000,000 counts per N and per N·m of a
real Mini45 calibration (manual 9610-05-1030 §10.3), with the torque in N·mm so that the two
counts differ and a driver that mixes them up, or ignores the units, is wrong by 1000×.
Firmware 3.8.1: counts per unit and unit codes are answered from 3.7 on; an emulator given
an older firmware does not answer them (as the manual says).

In a process of its own (`python -m vfd_drivers.ati_netcan.emulator`, started by
`AtiEmulatorProcess`), the emulator's bus is a socketcand server on a free loopback port
(`vfd_hal.socketcand.SocketcandServerBus`), which the driver reaches with python-can's
`socketcand` interface; the wrench is a constant or the newest value of a
`vfd_hal.shared_vector.SharedVector` that the driver's process writes.

Fault injection: `silence()` (stop answering until `resume()`), `set_status(bits)` (status
word in SG replies), `malform_next(n)` (the next n reply frames lose their last byte, i.e.
a wrong DLC) and `bus_error_next(n)` (the next n replies are CAN error frames).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import can
import numpy as np

from vfd_drivers.ati_netcan import protocol as p
from vfd_hal.emulation import CanEmulator, EmulatorProcess

WrenchSource = Callable[[], Sequence[float] | np.ndarray]

GAUGE_MIN, GAUGE_MAX = -32768, 32767


def default_calibration(counts_per_force: int = 1_000_000, counts_per_torque: int = 1_000,
                        force_range: float = 580.0, torque_range: float = 20_000.0,
                        seed: int = 7) -> np.ndarray:
    """A plausible, well-conditioned 6×6 calibration (as float32 values, like on the wire).

    Full-scale gauges (about ±32000 counts) map to ±`force_range` and ±`torque_range` in the
    calibration's units (defaults: 580 N and 20,000 N·mm, a Mini45 SI-580-20's ranges);
    off-diagonal coupling of a few percent mimics a real matrix.
    """
    rng = np.random.default_rng(seed)
    scale = np.array([force_range * counts_per_force] * 3
                     + [torque_range * counts_per_torque] * 3) / 32000.0
    matrix = scale[:, None] * (np.eye(6) + 0.05 * rng.standard_normal((6, 6)))
    return matrix.astype(np.float32).astype(np.float64)


class AtiNetCanEmulator(CanEmulator):
    """Serves one Net CAN OEM sensor at `base_id` on `bus_or_channel`.

    `bus_or_channel` is an open python-can bus (not closed by the emulator) or a channel
    name, opened with `interface` (default `virtual`). `wrench_source` is called for each SG
    request and returns (Fx, Fy, Fz, Tx, Ty, Tz) in N and N·m; without it the emulator
    serves `set_wrench(...)`'s value (zero at start).
    """

    thread_name = "ati-netcan-emulator"

    def __init__(self, bus_or_channel: can.BusABC | str, base_id: int = 0,
                 calibration: np.ndarray | None = None, counts_per_force: int = 1_000_000,
                 counts_per_torque: int = 1_000, serial: str = "FT27182",
                 wrench_source: WrenchSource | None = None, *, interface: str = "virtual",
                 firmware: tuple[int, int, int] = (3, 8, 1), n_calibrations: int = 1,
                 gauge_offset: Sequence[float] | None = None, force_unit: int = 2,
                 torque_unit: int = 4) -> None:
        p.can_id(base_id, 0)  # validates base_id
        self.unit_scale = p.si_scale(force_unit, torque_unit)  # validates the codes
        super().__init__(bus_or_channel, interface=interface)
        self.base_id = base_id
        self.force_unit, self.torque_unit = force_unit, torque_unit
        self.counts_per_force = int(counts_per_force)
        self.counts_per_torque = int(counts_per_torque)
        if calibration is None:
            matrix = default_calibration(self.counts_per_force, self.counts_per_torque,
                                         580.0 / self.unit_scale[0], 20.0 / self.unit_scale[3])
        else:
            matrix = np.asarray(calibration, dtype=np.float64)
        if matrix.shape != (6, 6):
            raise ValueError(f"calibration must be 6×6, got shape {matrix.shape}")
        # What the wire carries is float32; the inverse must match it exactly.
        self.calibration = matrix.astype(np.float32).astype(np.float64)
        self.serial = serial
        self.firmware = firmware
        self.n_calibrations = n_calibrations
        self.active_calibration = 0
        self.wrench_source = wrench_source
        self.gauge_offset = np.zeros(6) if gauge_offset is None else np.asarray(
            gauge_offset, dtype=np.float64)
        self.requests_served = 0
        self._wrench = np.zeros(6)
        self._status = 0
        self._bus_errors = 0

    # -- control -------------------------------------------------------------------------
    def set_wrench(self, wrench: Sequence[float]) -> None:
        w = np.asarray(wrench, dtype=np.float64)
        if w.shape != (6,):
            raise ValueError(f"wrench must have 6 values (Fx..Tz), got shape {w.shape}")
        with self._lock:
            self._wrench = w

    def set_status(self, bits: int) -> None:
        with self._lock:
            self._status = bits & 0xFFFF

    def bus_error_next(self, n: int = 1) -> None:
        with self._lock:
            self._bus_errors += n

    def gauges_for(self, wrench: Sequence[float]) -> np.ndarray:
        """The int16 gauges this emulator sends for `wrench` (N, N·m)."""
        in_units = np.asarray(wrench, dtype=np.float64) / self.unit_scale
        g = p.gauges_from_wrench(self.calibration, in_units, self.gauge_offset,
                                 self.counts_per_force, self.counts_per_torque)
        return np.clip(np.rint(g), GAUGE_MIN, GAUGE_MAX)

    # -- thread --------------------------------------------------------------------------
    def _handle(self, msg: can.Message | None) -> None:
        if msg is None or msg.is_error_frame or msg.is_extended_id or msg.is_remote_frame:
            return
        if msg.arbitration_id >> p.OPCODE_BITS != self.base_id or self.silent:
            return
        replies = self._answer(msg.arbitration_id & 0xF, bytes(msg.data[: msg.dlc]))
        if replies:
            self.requests_served += 1
            self._send(replies)

    def _answer(self, opcode: int, data: bytes) -> list[p.Frame]:
        b = self.base_id
        # Only request-shaped frames are answered (another node's replies share the IDs).
        if opcode == p.READ_SG_A and not data:
            if self.wrench_source is not None:
                wrench = np.asarray(self.wrench_source(), dtype=np.float64).reshape(6)
            else:
                with self._lock:
                    wrench = self._wrench
            with self._lock:
                status = self._status
            return p.encode_sg(b, status, self.gauges_for(wrench))
        if opcode == p.READ_MATRIX_ROW_A and len(data) == 1 and data[0] <= 5:
            return p.encode_matrix_row(b, self.calibration[data[0]])
        if opcode == p.READ_SERIAL_NUMBER and not data:
            return [p.encode_serial(b, self.serial)]
        if opcode == p.SET_ACTIVE_CALIBRATION and len(data) == 1:
            if data[0] < self.n_calibrations:
                self.active_calibration = data[0]
            return [p.encode_active_calibration(b, self.active_calibration)]
        if self.firmware[:2] >= p.FIRMWARE_WITH_UNITS:
            if opcode == p.READ_COUNTS_PER_UNIT and not data:
                return [p.encode_counts(b, self.counts_per_force, self.counts_per_torque)]
            if opcode == p.READ_UNIT_CODES and not data:
                return [p.encode_units(b, self.force_unit, self.torque_unit)]
        if opcode == p.READ_FIRMWARE_VERSION and not data:
            return [p.encode_firmware(b, *self.firmware)]
        return []

    def _send(self, frames: list[p.Frame]) -> None:
        for frame in frames:
            with self._lock:
                bus_error = self._bus_errors > 0
                if bus_error:
                    self._bus_errors -= 1
            if bus_error:
                ok = self.send_frame(frame.arbitration_id, b"\x00" * 8, error_frame=True)
            elif self._take_malform():
                ok = self.send_frame(frame.arbitration_id, frame.data[:-1])
            else:
                ok = self.send_frame(frame.arbitration_id, frame.data)
            if not ok:
                return


class AtiEmulatorProcess(EmulatorProcess):
    """An `AtiNetCanEmulator` in its own process, served over socketcand on 127.0.0.1.

    Its requests are answered by another interpreter, so a 1 kHz poll does not wait for
    the driver's interpreter lock. `wrench` is served until `shared` (the name of a
    `SharedVector` of 6 values, N and N·m) has been written once; from then on each SG
    request is answered with its newest value. `host`, `port`, `channel`: where to connect.
    """

    def __init__(self, channel: str, base_id: int = 0, *, wrench: Sequence[float] = (0.0,) * 6,
                 shared: str | None = None, n_calibrations: int = 1) -> None:
        args = ["--channel", channel, "--base-id", str(base_id), "--n-calibrations",
                str(n_calibrations), "--wrench", ",".join(repr(float(v)) for v in wrench)]
        if shared is not None:
            args += ["--shared", shared]
        super().__init__("vfd_drivers.ati_netcan.emulator", args, expect="socketcand://",
                         name="ATI Net CAN")
        from urllib.parse import urlsplit

        url = urlsplit(self.endpoint)
        self.host, self.port, self.channel = url.hostname, url.port, channel


def shared_wrench_source(shared, fallback: Sequence[float]) -> WrenchSource:
    """A wrench source reading a `SharedVector` of 6; `fallback` until it is first written."""
    constant = np.asarray(fallback, dtype=np.float64)

    def source() -> np.ndarray:
        seq, values = shared.read()
        return values if seq else constant

    return source


def main(argv: list[str] | None = None) -> int:
    """Serve one emulated sensor over socketcand on a free loopback port; print its URL; stop
    when stdin closes (the driver closed the pipe, or its process died)."""
    import argparse
    import sys

    from vfd_hal.shared_vector import SharedVector
    from vfd_hal.socketcand import SocketcandServerBus

    ap = argparse.ArgumentParser(prog="python -m vfd_drivers.ati_netcan.emulator")
    ap.add_argument("--channel", default="vcan0")
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=0)
    ap.add_argument("--base-id", type=int, default=0)
    ap.add_argument("--n-calibrations", type=int, default=1)
    ap.add_argument("--wrench", default="0,0,0,0,0,0", help="6 comma-separated values, N, N·m")
    ap.add_argument("--shared", default=None, help="name of a 6-value SharedVector to serve")
    args = ap.parse_args(argv)
    wrench = [float(v) for v in args.wrench.split(",")]
    if len(wrench) != 6:
        ap.error(f"--wrench needs 6 values, got {len(wrench)}")
    shared = None if args.shared is None else SharedVector(6, args.shared)
    bus = SocketcandServerBus(args.channel, args.host, args.port)
    source = None if shared is None else shared_wrench_source(shared, wrench)
    em = AtiNetCanEmulator(bus, args.base_id, wrench_source=source,
                           n_calibrations=args.n_calibrations)
    em.set_wrench(wrench)
    em.start()
    print(bus.url, flush=True)
    try:
        sys.stdin.read()  # returns at EOF: the parent closed the pipe or died
    finally:
        em.stop()
        bus.shutdown()
        if shared is not None:
            shared.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
