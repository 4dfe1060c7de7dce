"""ATI Net CAN OEM force/torque sensor over python-can (backend `ft` / `ati-netcan`).

Protocol details and their sources are in `drivers.ati_netcan.protocol`. The driver polls:
each `read()` sends one "read SG data" request and waits at most `timeout_s` for the two
reply frames, so it never blocks longer than that. Configure sets the active calibration
and reads serial number, firmware version, the 6×6 calibration matrix and the counts per
force/torque unit. The bias (tare) lives in software: `tare(n_samples)` averages gauges.

Any status bit, malformed frame, CAN error frame or bus failure raises `DeviceFault` (the
device enters FAULT); a missing answer raises `DeviceTimeout`.

With `emulate: true` the driver starts an `AtiNetCanEmulator` on the same interface and
channel in-process (only `virtual` and `socketcan`, e.g. a vcan interface), so a config runs
the whole loop through this driver with no sensor attached.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Literal

import can
import numpy as np
from pydantic import Field, field_validator, model_validator

from vfd_drivers.ati_netcan import protocol as p
from vfd_drivers.ati_netcan.canbus import FORBIDDEN_INTERFACES, open_bus, to_frame, to_message
from vfd_drivers.ati_netcan.emulator import AtiNetCanEmulator
from vfd_hal.device import ForceTorqueSensor, Params, State
from vfd_hal.errors import DeviceFault, DeviceTimeout, LifecycleError
from vfd_hal.types import Header, Wrench

_DRAIN_LIMIT = 1024  # frames dropped at most before a request (stale replies)


class AtiNetCanParams(Params):
    interface: str = Field("socketcan", description="python-can interface: socketcan, pcan, "
                           "kvaser, virtual, ...")
    channel: str = Field("can0", description="python-can channel, e.g. can0, PCAN_USBBUS1")
    bitrate: int = Field(1_000_000, gt=0, description="bit/s; for socketcan set it with "
                         "`ip link` (python-can ignores it there)")
    base_id: int = Field(0, ge=0, le=p.MAX_BASE_ID, description="sensor base CAN ID (7 bits)")
    timeout_s: float = Field(0.05, gt=0.0, le=5.0, description="answer timeout per request")
    calibration: int = Field(0, ge=0, le=15, description="active calibration index")
    frame_id: str = "ft_sensor"
    emulate: bool = Field(False, description="start an emulated sensor on the same bus")
    emulator_source: Literal["constant", "shared"] = Field(
        "constant", description="constant: serve emulator_wrench; shared: call "
        "context.shared[emulator_shared_key]() for each sample")
    emulator_wrench: tuple[float, float, float, float, float, float] = (0.0,) * 6
    emulator_shared_key: str = "ft.wrench_source"

    @field_validator("interface")
    @classmethod
    def _interface_allowed(cls, v: str) -> str:
        if v in FORBIDDEN_INTERFACES:
            raise ValueError(f"interface {v!r} is not allowed: it is not loopback-only")
        return v

    @model_validator(mode="after")
    def _emulate_needs_shared_bus(self) -> AtiNetCanParams:
        if self.emulate and self.interface not in ("virtual", "socketcan"):
            raise ValueError(
                f"emulate: true needs interface virtual or socketcan (a vcan device), "
                f"not {self.interface!r}: the emulator must open the same bus a second time"
            )
        return self


class AtiNetCanSensor(ForceTorqueSensor):
    """ATI F/T sensor behind a Net CAN OEM board."""

    Params = AtiNetCanParams

    def __init__(self, params=None, context=None) -> None:
        super().__init__(params, context)
        self.params: AtiNetCanParams
        self._bus: can.BusABC | None = None
        self._emulator: AtiNetCanEmulator | None = None
        self._seq = 0
        self.serial: str = ""
        self.firmware: tuple[int, int, int] = (0, 0, 0)
        self.calibration_matrix = np.zeros((6, 6))
        self.counts_per_force = 0
        self.counts_per_torque = 0
        self.bias = np.zeros(6)
        self.last_gauges = np.zeros(6)
        self.last_status: int | None = None  # status word of the latest SG reply

    # -- public extras -------------------------------------------------------------------
    @property
    def emulator(self) -> AtiNetCanEmulator | None:
        """The in-process emulator when `emulate: true` (for tests and HIL wiring)."""
        return self._emulator

    def tare(self, n_samples: int = 100) -> np.ndarray:
        """Average `n_samples` gauge readings into the software bias; returns the bias."""
        if n_samples < 1:
            raise ValueError(f"tare needs n_samples >= 1, got {n_samples}")
        with self._lock:
            if self._state not in (State.INACTIVE, State.ACTIVE):
                raise LifecycleError(f"{self._where()}: tare() needs an inactive or active "
                                     f"device, state is {self._state.value}")
            total = np.zeros(6)
            for _ in range(n_samples):
                total += self._guard(self._read_gauges)
            self.bias = total / n_samples
            return self.bias.copy()

    def clear_bias(self) -> None:
        with self._lock:
            self.bias = np.zeros(6)

    # -- lifecycle hooks -----------------------------------------------------------------
    def _on_configure(self) -> None:
        prm = self.params
        mask = 0x7F << p.OPCODE_BITS
        filters = [{"can_id": prm.base_id << p.OPCODE_BITS, "can_mask": mask,
                    "extended": False}]
        try:
            self._bus = open_bus(prm.interface, prm.channel, prm.bitrate, filters)
        except (can.CanError, OSError, ValueError, ImportError) as exc:
            raise DeviceFault(f"{self._where()}: cannot open the CAN bus: {exc}") from exc
        try:
            if prm.emulate:
                self._emulator = self._start_emulator()
            self._handshake()
        except BaseException:
            self._release()
            raise

    def _on_recover(self) -> None:
        # The cause must be gone: one clean SG read (status 0) or we stay in FAULT.
        if self._bus is None:
            raise DeviceFault(f"{self._where()}: not connected")
        self._read_gauges()

    def _on_close(self) -> None:
        self._release()

    def _read(self) -> Wrench:
        gauges = self._read_gauges()
        w = p.wrench_from_gauges(self.calibration_matrix, gauges, self.bias,
                                 self.counts_per_force, self.counts_per_torque)
        self._seq += 1
        return Wrench(w[:3], w[3:], Header(self.context.now(), self._seq, self.params.frame_id))

    def identity(self) -> dict:
        """Serial number, firmware, active calibration and counts per unit, as the sensor
        answered them at configure, and the status word of the latest reading."""
        prm = self.params
        out = {**super().identity(), "model": "ATI F/T sensor, Net CAN OEM",
               "bus": f"{prm.interface}:{prm.channel}", "base_id": f"0x{prm.base_id:02X}",
               "emulated": prm.emulate, "serial": self.serial or None,
               "firmware": ".".join(map(str, self.firmware)) if any(self.firmware) else None,
               "calibration": prm.calibration,
               "counts_per_force": self.counts_per_force,
               "counts_per_torque": self.counts_per_torque,
               # the Net CAN unit codes are not read yet: the calibration is assumed in SI
               "units": {"force": "N", "torque": "N·m", "source": "assumed, not read"},
               "bias_set": bool(np.any(self.bias))}
        if self.last_status is not None:
            out["status"] = {"word": f"0x{self.last_status:04X}",
                             "bits": p.decode_status(self.last_status) if self.last_status
                             else []}
        return out

    # -- protocol steps ------------------------------------------------------------------
    def _handshake(self) -> None:
        b = self.params.base_id
        want = self.params.calibration
        (reply,) = self._transact(p.request_set_calibration(b, want), 1)
        got = self._decode(p.decode_active_calibration, reply)
        if got != want:
            raise DeviceFault(f"{self._where()}: sensor refused calibration {want} "
                              f"(active calibration is {got})")
        (reply,) = self._transact(p.request(b, p.READ_SERIAL_NUMBER), 1)
        self.serial = self._decode(p.decode_serial, reply)
        (reply,) = self._transact(p.request(b, p.READ_FIRMWARE_VERSION), 1)
        self.firmware = self._decode(p.decode_firmware, reply)
        rows = [self._decode(p.decode_matrix_row, self._transact(p.request_matrix_row(b, r), 3))
                for r in range(6)]
        matrix = np.vstack(rows)
        if not np.all(np.isfinite(matrix)) or abs(np.linalg.det(matrix)) == 0.0:
            raise DeviceFault(f"{self._where()}: calibration {want} matrix is not usable "
                              f"(non-finite or singular)")
        (reply,) = self._transact(p.request(b, p.READ_COUNTS_PER_UNIT), 1)
        cpf, cpt = self._decode(p.decode_counts, reply)
        if cpf == 0 or cpt == 0:
            raise DeviceFault(f"{self._where()}: counts per unit are zero "
                              f"(force {cpf}, torque {cpt})")
        self.calibration_matrix, self.counts_per_force, self.counts_per_torque = matrix, cpf, cpt

    def _read_gauges(self) -> np.ndarray:
        frames = self._transact(p.request_sg(self.params.base_id), 2)
        status, gauges = self._decode(p.decode_sg, *frames)
        self.last_status = status
        if status:
            raise DeviceFault(f"{self._where()}: sensor status {status:#06x}: "
                              + ", ".join(p.decode_status(status)))
        self.last_gauges = gauges
        return gauges

    def _transact(self, request: p.Frame, n_replies: int) -> list[p.Frame]:
        """Send `request`, collect `n_replies` frames within `timeout_s`."""
        bus = self._bus
        if bus is None:
            raise DeviceFault(f"{self._where()}: not connected")
        try:
            for _ in range(_DRAIN_LIMIT):  # drop stale replies to an earlier, timed-out request
                if bus.recv(timeout=0.0) is None:
                    break
            bus.send(to_message(request), timeout=self.params.timeout_s)
        except can.CanError as exc:
            raise DeviceFault(f"{self._where()}: CAN send failed: {exc}") from exc
        name = p.opcode_name(request.opcode)
        replies: list[p.Frame] = []
        deadline = time.monotonic() + self.params.timeout_s
        while len(replies) < n_replies:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise DeviceTimeout(
                    f"{self._where()}: no answer to {name} within "
                    f"{self.params.timeout_s * 1e3:.0f} ms ({len(replies)}/{n_replies} frames)")
            try:
                msg = bus.recv(timeout=remaining)
            except can.CanError as exc:
                raise DeviceFault(f"{self._where()}: CAN receive failed: {exc}") from exc
            if msg is None:
                continue
            if msg.is_error_frame:
                raise DeviceFault(f"{self._where()}: CAN error frame while waiting for {name} "
                                  f"(ID {msg.arbitration_id:#x}, data {bytes(msg.data).hex()})")
            if msg.is_extended_id or msg.arbitration_id >> p.OPCODE_BITS != self.params.base_id:
                continue  # another node's traffic
            replies.append(to_frame(msg))
        return replies

    def _decode(self, fn: Callable, *frames: p.Frame):
        try:
            return fn(*frames)
        except p.ProtocolError as exc:
            raise DeviceFault(f"{self._where()}: malformed frame: {exc}") from exc

    # -- helpers -------------------------------------------------------------------------
    def _start_emulator(self) -> AtiNetCanEmulator:
        prm = self.params
        source = None
        if prm.emulator_source == "shared":
            fn = self.context.shared.get(prm.emulator_shared_key)
            if not callable(fn):
                raise DeviceFault(
                    f"{self._where()}: emulator_source 'shared' needs a callable returning "
                    f"6 floats at context.shared[{prm.emulator_shared_key!r}]")
            source = fn
        emu = AtiNetCanEmulator(prm.channel, prm.base_id, interface=prm.interface,
                                wrench_source=source, n_calibrations=16)
        emu.set_wrench(prm.emulator_wrench)
        return emu.start()

    def _release(self) -> None:
        if self._bus is not None:
            try:
                self._bus.shutdown()
            finally:
                self._bus = None
        if self._emulator is not None:
            self._emulator.stop()
            self._emulator = None

    def _where(self) -> str:
        prm = self.params
        return (f"ft:ati-netcan ({prm.interface}:{prm.channel}, base ID {prm.base_id:#04x})")
