"""An ATI Net CAN OEM node on a python-can bus, for hardware-in-the-loop tests.

It answers the requests listed in `drivers.ati_netcan.protocol` with the same frames a
sensor sends, from a background thread. The wrench it serves becomes strain gauges through
the inverse of its calibration, gauges = C⁻¹·(wrench·counts) + offset, rounded to int16 as
on the wire, so a driver applying C recovers the wrench to within the rounding.

Fault injection: `silence()` (stop answering until `resume()`), `set_status(bits)` (status
word in SG replies), `malform_next(n)` (the next n reply frames lose their last byte, i.e.
a wrong DLC) and `bus_error_next(n)` (the next n replies are CAN error frames).
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence

import can
import numpy as np

from vfd_drivers.ati_netcan import protocol as p
from vfd_drivers.ati_netcan.canbus import open_bus, to_message

WrenchSource = Callable[[], Sequence[float] | np.ndarray]

GAUGE_MIN, GAUGE_MAX = -32768, 32767


def default_calibration(counts_per_force: int = 1_000_000, counts_per_torque: int = 1_000_000,
                        force_range: float = 580.0, torque_range: float = 20.0,
                        seed: int = 7) -> np.ndarray:
    """A plausible, well-conditioned 6×6 calibration (as float32 values, like on the wire).

    Full-scale gauges (about ±32000 counts) map to ±`force_range` N and ±`torque_range` N·m;
    off-diagonal coupling of a few percent mimics a real matrix.
    """
    rng = np.random.default_rng(seed)
    scale = np.array([force_range * counts_per_force] * 3
                     + [torque_range * counts_per_torque] * 3) / 32000.0
    matrix = scale[:, None] * (np.eye(6) + 0.05 * rng.standard_normal((6, 6)))
    return matrix.astype(np.float32).astype(np.float64)


class AtiNetCanEmulator:
    """Serves one Net CAN OEM sensor at `base_id` on `bus_or_channel`.

    `bus_or_channel` is an open python-can bus (not closed by the emulator) or a channel
    name, opened with `interface` (default `virtual`). `wrench_source` is called for each SG
    request and returns (Fx, Fy, Fz, Tx, Ty, Tz) in N and N·m; without it the emulator
    serves `set_wrench(...)`'s value (zero at start).
    """

    def __init__(self, bus_or_channel: can.BusABC | str, base_id: int = 0,
                 calibration: np.ndarray | None = None, counts_per_force: int = 1_000_000,
                 counts_per_torque: int = 1_000_000, serial: str = "FT27182",
                 wrench_source: WrenchSource | None = None, *, interface: str = "virtual",
                 firmware: tuple[int, int, int] = (1, 0, 42), n_calibrations: int = 1,
                 gauge_offset: Sequence[float] | None = None) -> None:
        p.can_id(base_id, 0)  # validates base_id
        if isinstance(bus_or_channel, str):
            self._bus = open_bus(interface, bus_or_channel)
            self._owns_bus = True
        else:
            self._bus = bus_or_channel
            self._owns_bus = False
        self.base_id = base_id
        self.counts_per_force = int(counts_per_force)
        self.counts_per_torque = int(counts_per_torque)
        matrix = (default_calibration(self.counts_per_force, self.counts_per_torque)
                  if calibration is None else np.asarray(calibration, dtype=np.float64))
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
        self._silent = False
        self._malform = 0
        self._bus_errors = 0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # -- control -------------------------------------------------------------------------
    def start(self) -> AtiNetCanEmulator:
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="ati-netcan-emulator",
                                            daemon=True)
            self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the thread (joined) and close the bus if the emulator opened it."""
        if self._thread is not None:
            self._stop.set()
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._owns_bus:
            self._bus.shutdown()
            self._owns_bus = False

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def __enter__(self) -> AtiNetCanEmulator:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def set_wrench(self, wrench: Sequence[float]) -> None:
        w = np.asarray(wrench, dtype=np.float64)
        if w.shape != (6,):
            raise ValueError(f"wrench must have 6 values (Fx..Tz), got shape {w.shape}")
        with self._lock:
            self._wrench = w

    def silence(self) -> None:
        with self._lock:
            self._silent = True

    def resume(self) -> None:
        with self._lock:
            self._silent = False

    def set_status(self, bits: int) -> None:
        with self._lock:
            self._status = bits & 0xFFFF

    def malform_next(self, n: int = 1) -> None:
        with self._lock:
            self._malform += n

    def bus_error_next(self, n: int = 1) -> None:
        with self._lock:
            self._bus_errors += n

    def gauges_for(self, wrench: Sequence[float]) -> np.ndarray:
        """The int16 gauges this emulator sends for `wrench`."""
        g = p.gauges_from_wrench(self.calibration, np.asarray(wrench, dtype=np.float64),
                                 self.gauge_offset, self.counts_per_force,
                                 self.counts_per_torque)
        return np.clip(np.rint(g), GAUGE_MIN, GAUGE_MAX)

    # -- thread --------------------------------------------------------------------------
    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self._bus.recv(timeout=0.02)
            except can.CanError:
                continue
            if msg is None or msg.is_error_frame or msg.is_extended_id or msg.is_remote_frame:
                continue
            if msg.arbitration_id >> p.OPCODE_BITS != self.base_id:
                continue
            with self._lock:
                if self._silent:
                    continue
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
        if opcode == p.READ_COUNTS_PER_UNIT and not data:
            return [p.encode_counts(b, self.counts_per_force, self.counts_per_torque)]
        if opcode == p.READ_FIRMWARE_VERSION and not data:
            return [p.encode_firmware(b, *self.firmware)]
        return []

    def _send(self, frames: list[p.Frame]) -> None:
        for frame in frames:
            with self._lock:
                bus_error = self._bus_errors > 0
                malform = not bus_error and self._malform > 0
                if bus_error:
                    self._bus_errors -= 1
                elif malform:
                    self._malform -= 1
            if bus_error:
                msg = can.Message(arbitration_id=frame.arbitration_id, is_error_frame=True,
                                  is_extended_id=False, data=b"\x00" * 8)
            elif malform:
                msg = to_message(p.Frame(frame.arbitration_id, frame.data[:-1]))
            else:
                msg = to_message(frame)
            try:
                self._bus.send(msg, timeout=0.1)
            except can.CanError:
                return
