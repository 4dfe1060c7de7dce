"""ATI Net CAN OEM force/torque sensor over python-can (backend `ft` / `ati-netcan`).

Protocol details and their sources are in `vfd_drivers.ati_netcan.protocol`. The driver
polls: each `read()` sends one "read SG data" request and waits at most `timeout_s` for the
two reply frames, so it never blocks longer than that. Configure follows the manual's start-up
steps (9610-05-1030 §10.1): set and verify the active calibration, read serial number,
firmware version, the 6×6 calibration matrix, and — from firmware 3.7 on — the counts per
force/torque unit and the unit codes. Older firmware uses 1,000,000 counts for both and
cannot report its units: give `force_unit` and `torque_unit` from the calibration file.
Wrenches are returned in N and N·m whatever the calibration's units; an unknown unit code
refuses to configure.

With `prefetch_s` > 0 the next request goes out as soon as a reply is taken: the sensor
answers while the node publishes and sleeps, and the next `read()` takes that answer if it
comes within `prefetch_s` of the request (else it asks afresh). A 1 kHz poll then does not
wait a round trip per cycle (in HIL on 2 shared cores the round trip to the emulator's
process took 0.6 ms of the 1 ms period); the price is a reading up to `prefetch_s` old,
stamped with its request's time. The manual's protocol is request/reply with one request
outstanding at a time, which this keeps (§7.2: the sensor answers each "read SG data").

Bias (tare) lives in software: `tare(n_samples)` averages gauges.

Faults: a critical status bit (manual table 4.3: data unusable), a malformed frame, a CAN
error frame or a bus failure raises `DeviceFault`; a missing answer `DeviceTimeout`.
Non-critical status bits (watchdog reset, invalid configuration, CAN bus error) leave the
data valid: they are logged once per new status word and kept in `status_warnings`.
Frames that are not the awaited reply (another node's request on the sensor's IDs, a late
reply to an earlier, timed-out request) are skipped; at most `_DRAIN_LIMIT` queued frames are
dropped before each request, so a flood delays a read by a bounded amount, and `recover()`
empties the receive queue before it checks the sensor.

With `emulator: {...}` (`AtiNetCanEmulatorParams`) the driver starts an `AtiNetCanEmulator`
on the same interface and channel in-process (only `virtual` and `socketcan`, e.g. a vcan
interface), so a config runs the whole loop through this driver with no sensor attached.
With `emulator: {process: true}` and `interface: socketcand` the emulator runs in a process
of its own (`AtiEmulatorProcess`, stopped with the driver and never outliving its process)
that serves a socketcand server on a free loopback port, and the driver opens python-can's
`socketcand` interface to it: each 1 kHz request/reply then costs two loopback TCP writes
instead of two hand-overs of this interpreter's lock to an emulator thread.

The wrench of `source: shared` in process mode: the driver's own thread calls
`context.shared[shared_key]()` just before each SG request and writes the result to a
`vfd_hal.shared_vector.SharedVector` (a seqlock in shared memory, 6 float64) that the child
reads when the request arrives. Why there and not in a thread at the sensor's rate: the
value served is then the one for the moment of the request, as with the in-process emulator
(no extra latency, no sampling alias between two 1 kHz clocks), it costs no thread and no
wake-ups in the driver's process, and neither process ever waits for the other (the writer
stores, the reader takes the newest complete copy). A child that died is a `DeviceFault`
within `timeout_s` of the next request (python-can's socketcand client does not report the
closed connection: the request times out, or the send fails, and the driver then finds the
child gone; it is not polled per request, which cost 3 % of a read).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Literal

import can
import numpy as np
from pydantic import Field

from vfd_drivers.ati_netcan import protocol as p
from vfd_drivers.ati_netcan.emulator import AtiEmulatorProcess, AtiNetCanEmulator
from vfd_hal.device import ForceTorqueSensor, State
from vfd_hal.emulation import (
    CanBusParams,
    EmulatorParams,
    drain_can,
    moved_to_emulator,
    open_can_bus,
)
from vfd_hal.errors import DeviceFault, DeviceTimeout, LifecycleError
from vfd_hal.types import Header, Wrench

log = logging.getLogger(__name__)

_DRAIN_LIMIT = 1024  # frames dropped at most before a request (stale replies)
_RECOVER_DRAIN_S = 2.0  # time recover() may spend emptying the receive queue
_LATE_FRAMES = 16  # queued frames still looked at once a reply's deadline has passed

ForceUnit = Literal["lbf", "N", "klbf", "kN", "kgf", "gf"]
TorqueUnit = Literal["lbf-in", "lbf-ft", "N-m", "N-mm", "kgf-cm", "kN-m"]


class AtiNetCanEmulatorParams(EmulatorParams):
    """The `AtiNetCanEmulator` the driver starts on its own interface and channel."""

    source: Literal["constant", "shared"] = Field(
        "constant", description="constant: serve `wrench`; shared: call "
        "context.shared[shared_key]() for each sample")
    wrench: tuple[float, float, float, float, float, float] = Field(
        (0.0,) * 6, description="the emulator's constant wrench (N, N·m)")
    shared_key: str = Field("ft.wrench_source", description="context.shared key of the "
                            "emulator's wrench source (source: shared)")
    process: bool = Field(False, description="run the emulator in its own process, reached "
                          "through interface socketcand on a free loopback port (a 1 kHz poll "
                          "does not share this interpreter with it)")


class AtiNetCanParams(CanBusParams):
    base_id: int = Field(0, ge=0, le=p.MAX_BASE_ID, description="sensor base CAN ID (7 bits; "
                         "the board's default is 0x20)")
    calibration: int = Field(0, ge=0, le=15, description="active calibration index")
    force_unit: ForceUnit | None = Field(None, description="force unit of the calibration, "
                                         "for firmware before 3.7 (newer firmware reports it)")
    torque_unit: TorqueUnit | None = Field(None, description="torque unit of the calibration, "
                                           "for firmware before 3.7")
    frame_id: str = Field("ft_sensor", description="frame_id of the published wrenches")
    prefetch_s: float = Field(
        0.0, ge=0.0, le=1.0, description="send the next 'read SG data' request as soon as a "
        "reply is taken and use its answer at the next read if that read comes within this "
        "many seconds of the request (0: off, every read one request and its reply). The "
        "reading is then up to this old; its stamp is the request's time")
    emulator: AtiNetCanEmulatorParams | None = Field(
        None, description="start an ATI Net CAN emulator on the same bus: in-process "
        "(interface virtual or socketcan) or with `process: true` in its own process "
        "(interface socketcand); absent or null: the real sensor")

    moved_keys = moved_to_emulator(emulator_source="source", emulator_wrench="wrench",
                                   emulator_shared_key="shared_key")


class AtiNetCanSensor(ForceTorqueSensor):
    """ATI F/T sensor behind a Net CAN OEM board."""

    Params = AtiNetCanParams

    def __init__(self, params=None, context=None) -> None:
        super().__init__(params, context)
        self.params: AtiNetCanParams
        self._bus: can.BusABC | None = None
        self._emulator: AtiNetCanEmulator | AtiEmulatorProcess | None = None
        self._wrench_feed = None  # (source, SharedVector): process mode with source shared
        # a prefetched SG request (prefetch_s > 0): (monotonic time, context time) of its send
        self._pending: tuple[float, float] | None = None
        self._seq = 0
        self.serial: str = ""
        self.firmware: tuple[int, int, int] = (0, 0, 0)
        self.calibration_matrix = np.zeros((6, 6))
        self.counts_per_force = 0
        self.counts_per_torque = 0
        self.force_unit = ""
        self.torque_unit = ""
        self.unit_scale = np.ones(6)  # calibration units -> N, N·m
        self.bias = np.zeros(6)
        self.last_gauges = np.zeros(6)
        self.last_status = 0
        self.status_warnings: list[str] = []

    # -- public extras -------------------------------------------------------------------
    @property
    def emulator(self) -> AtiNetCanEmulator | AtiEmulatorProcess | None:
        """The emulator when `emulator` is given (for tests and HIL wiring): the in-process
        `AtiNetCanEmulator`, or with `process: true` the `AtiEmulatorProcess`."""
        return self._emulator

    def tare(self, n_samples: int = 100) -> np.ndarray:
        """Average `n_samples` gauge readings into the software bias; returns the bias."""
        if n_samples < 1:
            raise ValueError(f"tare needs n_samples >= 1, got {n_samples}")
        with self._lock:
            if self._state not in (State.INACTIVE, State.ACTIVE):
                raise LifecycleError(f"{self.describe()}: tare() needs an inactive or active "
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
        host, port = prm.host, prm.port
        # a failure below is undone by the base class (_on_close releases what is open)
        if prm.emulator is not None and prm.emulator.process:
            proc = self._emulator = self._start_emulator_process()
            host, port = proc.host, proc.port
        try:
            self._bus = open_can_bus(prm.interface, prm.channel, bitrate=prm.bitrate,
                                     filters=filters, host=host, port=port)
        except (can.CanError, OSError, ValueError, ImportError) as exc:
            raise DeviceFault(f"{self._where()}: cannot open the CAN bus: {exc}") from exc
        if prm.emulator is not None and not prm.emulator.process:
            self._emulator = self._start_emulator()
        self._handshake()

    def _on_recover(self) -> None:
        # Empty the receive queue (a flood may have left thousands of stale frames), then
        # the cause must be gone: one clean SG read (no critical status) or we stay in FAULT.
        bus = self._require_bus()
        self._pending = None  # its reply, if any, is drained below
        dropped, empty = drain_can(bus, budget_s=_RECOVER_DRAIN_S)
        if not empty:
            raise DeviceFault(f"{self._where()}: the receive queue is still filling after "
                              f"{dropped} stale frames were dropped in {_RECOVER_DRAIN_S:g} s: "
                              f"the bus is flooded")
        self._read_gauges()

    def _on_close(self) -> None:
        self._release()

    def _read(self) -> Wrench:
        if self.params.prefetch_s > 0.0:
            gauges, stamp = self._read_gauges_prefetched()
        else:
            gauges, stamp = self._read_gauges(), self.context.now()
        w = p.wrench_from_gauges(self.calibration_matrix, gauges, self.bias,
                                 self.counts_per_force, self.counts_per_torque) * self.unit_scale
        self._seq += 1
        return Wrench(w[:3], w[3:], Header(stamp, self._seq, self.params.frame_id))

    def identity(self) -> dict:
        """Serial number, firmware, active calibration and counts per unit, as the sensor
        answered them at configure, and the status word of the latest reading."""
        prm = self.params
        out = {**super().identity(), "model": "ATI F/T sensor, Net CAN OEM",
               "bus": self._bus_name(), "base_id": f"0x{prm.base_id:02X}",
               "emulated": prm.emulator is not None, "serial": self.serial or None,
               "firmware": ".".join(map(str, self.firmware)) if any(self.firmware) else None,
               "calibration": prm.calibration,
               "counts_per_force": self.counts_per_force,
               "counts_per_torque": self.counts_per_torque,
               # what the sensor's calibration is in (read at configure); readings are
               # converted to N and N·m
               "units": {"calibration": {"force": self.force_unit or None,
                                         "torque": self.torque_unit or None},
                         "returned": {"force": "N", "torque": "N·m"}},
               "bias_set": bool(np.any(self.bias))}
        out["status"] = {"word": f"0x{self.last_status:04X}",
                         "bits": p.decode_status(self.last_status) if self.last_status else [],
                         "critical": bool(p.critical_status(self.last_status))}
        return out

    # -- protocol steps ------------------------------------------------------------------
    def _handshake(self) -> None:
        b = self.params.base_id
        want = self.params.calibration
        (reply,) = self._transact(p.request_set_calibration(b, want), [p.SET_ACTIVE_CALIBRATION])
        got = self._decode(p.decode_active_calibration, reply)
        if got != want:
            raise DeviceFault(f"{self._where()}: sensor refused calibration {want} "
                              f"(active calibration is {got})")
        (reply,) = self._transact(p.request(b, p.READ_SERIAL_NUMBER), [p.READ_SERIAL_NUMBER])
        self.serial = self._decode(p.decode_serial, reply)
        (reply,) = self._transact(p.request(b, p.READ_FIRMWARE_VERSION),
                                  [p.READ_FIRMWARE_VERSION])
        self.firmware = self._decode(p.decode_firmware, reply)
        row_ops = [p.READ_MATRIX_ROW_A, p.READ_MATRIX_ROW_B, p.READ_MATRIX_ROW_C]
        rows = [self._decode(p.decode_matrix_row, self._transact(p.request_matrix_row(b, r),
                                                                 row_ops))
                for r in range(6)]
        matrix = np.vstack(rows)
        if not np.all(np.isfinite(matrix)) or abs(np.linalg.det(matrix)) == 0.0:
            raise DeviceFault(f"{self._where()}: calibration {want} matrix is not usable "
                              f"(non-finite or singular)")
        cpf, cpt, fcode, tcode = self._counts_and_units()
        try:
            scale = p.si_scale(fcode, tcode)
        except p.ProtocolError as exc:
            raise DeviceFault(f"{self._where()}: calibration {want}: {exc}; cannot convert "
                              f"to N and N·m") from exc
        if cpf == 0 or cpt == 0:
            raise DeviceFault(f"{self._where()}: counts per unit are zero "
                              f"(force {cpf}, torque {cpt})")
        self.calibration_matrix, self.counts_per_force, self.counts_per_torque = matrix, cpf, cpt
        self.force_unit, self.torque_unit = p.FORCE_UNITS[fcode][0], p.TORQUE_UNITS[tcode][0]
        self.unit_scale = scale

    def _counts_and_units(self) -> tuple[int, int, int, int]:
        """Counts per force/torque and unit codes: from the sensor, or for older firmware the
        manual's 1,000,000 and the configured units."""
        prm, b = self.params, self.params.base_id
        if self.firmware[:2] < p.FIRMWARE_WITH_UNITS:
            if prm.force_unit is None or prm.torque_unit is None:
                raise DeviceFault(
                    f"{self._where()}: firmware {'.'.join(map(str, self.firmware))} cannot "
                    f"report its units (needs 3.7 or later): set force_unit and torque_unit "
                    f"from the sensor's calibration file")
            return (p.LEGACY_COUNTS_PER_UNIT, p.LEGACY_COUNTS_PER_UNIT,
                    p.FORCE_UNIT_CODES[prm.force_unit], p.TORQUE_UNIT_CODES[prm.torque_unit])
        (reply,) = self._transact(p.request(b, p.READ_COUNTS_PER_UNIT), [p.READ_COUNTS_PER_UNIT])
        cpf, cpt = self._decode(p.decode_counts, reply)
        (reply,) = self._transact(p.request(b, p.READ_UNIT_CODES), [p.READ_UNIT_CODES])
        fcode, tcode = self._decode(p.decode_units, reply)
        for name, given, code, table in (("force_unit", prm.force_unit, fcode, p.FORCE_UNITS),
                                         ("torque_unit", prm.torque_unit, tcode,
                                          p.TORQUE_UNITS)):
            if given is not None and table.get(code, ("?",))[0] != given:
                raise DeviceFault(f"{self._where()}: {name} is set to {given!r} but the sensor "
                                  f"reports unit code {code} "
                                  f"({table.get(code, ('unknown',))[0]})")
        return cpf, cpt, fcode, tcode

    def _read_gauges(self) -> np.ndarray:
        """One SG request and its reply (a prefetched request's reply, if one is still to
        come, is skipped as stale or drained before the next request)."""
        self._pending = None
        self._feed_wrench()
        frames = self._transact(p.request_sg(self.params.base_id), [p.READ_SG_A, p.READ_SG_B])
        return self._gauges(frames)

    def _read_gauges_prefetched(self) -> tuple[np.ndarray, float]:
        """The reply to the request sent at the end of the previous read, if that was within
        `prefetch_s` (else a fresh request and reply); then the next request goes out, so
        the sensor answers while the caller publishes and waits for its next cycle instead
        of within the read. Returns the gauges and the time of their request."""
        pending = self._pending
        request = p.request_sg(self.params.base_id)
        if pending is not None and time.monotonic() - pending[0] <= self.params.prefetch_s:
            self._pending = None
            gauges = self._gauges(self._replies(request, [p.READ_SG_A, p.READ_SG_B],
                                                pending[0] + self.params.timeout_s))
            stamp = pending[1]
        else:  # none outstanding, or too old: its reply is drained as stale
            stamp = self.context.now()
            gauges = self._read_gauges()
        self._feed_wrench()
        self._send(request)
        self._pending = (time.monotonic(), self.context.now())
        return gauges, stamp

    def _feed_wrench(self) -> None:
        """Process mode, source shared: the model's wrench of this moment, for the request
        about to go out."""
        if self._wrench_feed is not None:
            source, shared = self._wrench_feed
            shared.write(np.asarray(source(), dtype=np.float64).reshape(6))

    def _gauges(self, frames: list[p.Frame]) -> np.ndarray:
        """Gauges of an SG reply; a critical status bit is a DeviceFault."""
        status, gauges = self._decode(p.decode_sg, *frames)
        critical = p.critical_status(status)
        if critical:
            raise DeviceFault(f"{self._where()}: sensor status {status:#06x}: "
                              + ", ".join(p.decode_status(status)), code=status)
        if status != self.last_status:
            self.status_warnings = p.decode_status(status)
            if status:
                log.warning("%s: sensor status %#06x (%s): data still valid", self._where(),
                            status, ", ".join(self.status_warnings))
        self.last_status = status
        self.last_gauges = gauges
        return gauges

    def _transact(self, request: p.Frame, opcodes: list[int]) -> list[p.Frame]:
        """Send `request`, collect one reply frame per opcode of `opcodes`, in that order,
        within `timeout_s`. Frames that cannot belong to this reply are skipped."""
        try:
            drain_can(self._require_bus(), max_frames=_DRAIN_LIMIT)  # stale earlier replies
        except (can.CanError, OSError) as exc:  # OSError: socketcand's TCP link is gone
            self._check_emulator_process()
            raise DeviceFault(f"{self._where()}: CAN send failed: {exc}") from exc
        self._send(request)
        return self._replies(request, opcodes, time.monotonic() + self.params.timeout_s)

    def _send(self, request: p.Frame) -> None:
        bus = self._require_bus()
        try:
            bus.send(can.Message(arbitration_id=request.arbitration_id, data=request.data,
                                 is_extended_id=False), timeout=self.params.timeout_s)
        except (can.CanError, OSError) as exc:  # OSError: socketcand's TCP link is gone
            self._check_emulator_process()
            raise DeviceFault(f"{self._where()}: CAN send failed: {exc}") from exc

    def _replies(self, request: p.Frame, opcodes: list[int], deadline: float) -> list[p.Frame]:
        """One reply frame per opcode of `opcodes` to `request` (sent), by `deadline`
        (time.monotonic)."""
        bus = self._require_bus()
        name = p.opcode_name(request.opcode)
        replies: list[p.Frame] = []
        late = 0  # frames taken after the deadline
        while len(replies) < len(opcodes):
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                late += 1
            msg = None
            if late <= _LATE_FRAMES:
                # past the deadline, frames that had arrived by then still count (without
                # waiting): a stall of this thread must not lose a reply already queued
                try:
                    msg = bus.recv(timeout=max(remaining, 0.0))
                except (can.CanError, OSError) as exc:
                    self._check_emulator_process()
                    raise DeviceFault(f"{self._where()}: CAN receive failed: {exc}") from exc
            if msg is None:
                if remaining > 0:
                    continue
                self._check_emulator_process()
                raise DeviceTimeout(
                    f"{self._where()}: no answer to {name} within "
                    f"{self.params.timeout_s * 1e3:.0f} ms ({len(replies)}/{len(opcodes)} "
                    f"frames)")
            if msg.is_error_frame:
                raise DeviceFault(f"{self._where()}: CAN error frame while waiting for {name} "
                                  f"(ID {msg.arbitration_id:#x}, data {bytes(msg.data).hex()})")
            if msg.is_extended_id or msg.arbitration_id >> p.OPCODE_BITS != self.params.base_id:
                continue  # another node's traffic
            frame = p.Frame(msg.arbitration_id, bytes(msg.data[: msg.dlc]))
            if frame == request and len(request.data) != p.REPLY_DLC.get(request.opcode):
                continue  # another master's identical request on the sensor's ID
            if frame.opcode == opcodes[len(replies)]:
                replies.append(frame)
            elif frame.opcode == opcodes[0]:
                replies = [frame]  # a new reply starts: the frames before were stale
            # else: a frame of another reply (late, to an earlier request): skip it
        return replies

    def _decode(self, fn: Callable, *frames: p.Frame):
        try:
            return fn(*frames)
        except p.ProtocolError as exc:
            raise DeviceFault(f"{self._where()}: malformed frame: {exc}") from exc

    # -- helpers -------------------------------------------------------------------------
    def _require_bus(self) -> can.BusABC:
        if self._bus is None:
            raise DeviceFault(f"{self._where()}: not connected")
        return self._bus

    def _start_emulator(self) -> AtiNetCanEmulator:
        prm = self.params
        assert prm.emulator is not None
        source = self._shared_source() if prm.emulator.source == "shared" else None
        emu = AtiNetCanEmulator(prm.channel, prm.base_id, interface=prm.interface,
                                wrench_source=source, n_calibrations=16)
        emu.set_wrench(prm.emulator.wrench)
        return emu.start()

    def _start_emulator_process(self) -> AtiEmulatorProcess:
        prm = self.params
        assert prm.emulator is not None
        shared = None
        if prm.emulator.source == "shared":
            fn = self._shared_source()
            from vfd_hal.shared_vector import SharedVector

            shared = SharedVector(6)
            self._wrench_feed = (fn, shared)
        try:
            return AtiEmulatorProcess(prm.channel, prm.base_id, wrench=prm.emulator.wrench,
                                      shared=None if shared is None else shared.name,
                                      n_calibrations=16)
        except (RuntimeError, OSError) as exc:
            raise DeviceFault(f"{self._where()}: {exc}") from exc

    def _check_emulator_process(self) -> None:
        """After a failed exchange: DeviceFault if the emulator's process has exited (it
        serves the bus), waiting for it a moment (see `EmulatorProcess.exited`)."""
        emu = self._emulator
        if not isinstance(emu, AtiEmulatorProcess):
            return
        code = emu.exited(wait_s=min(0.25, self.params.timeout_s))
        if code is not None:
            raise DeviceFault(f"{self._where()}: the emulator process (pid {emu.pid}) exited "
                              f"with code {code}")

    def _shared_source(self) -> Callable:
        key = self.params.emulator.shared_key
        fn = self.context.shared.get(key)
        if not callable(fn):
            raise DeviceFault(f"{self._where()}: emulator source 'shared' needs a callable "
                              f"returning 6 floats at context.shared[{key!r}]")
        return fn

    def _release(self) -> None:
        if self._bus is not None:
            try:
                self._bus.shutdown()
            finally:
                self._bus = None
        if self._emulator is not None:
            self._emulator.stop()
            self._emulator = None
        if self._wrench_feed is not None:
            self._wrench_feed[1].close()
            self._wrench_feed = None

    def _bus_name(self) -> str:
        prm = self.params
        if prm.interface == "socketcand":
            emu = self._emulator
            host, port = ((emu.host, emu.port) if isinstance(emu, AtiEmulatorProcess)
                          else (prm.host, prm.port))
            return f"socketcand:{prm.channel}@{host}:{port}"
        return f"{prm.interface}:{prm.channel}"

    def _where(self) -> str:
        """Where on the bus (the base class adds the ``ft:ati-netcan`` prefix)."""
        return f"{self._bus_name()}, base ID {self.params.base_id:#04x}"
