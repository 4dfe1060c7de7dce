"""Robotous RFT force/torque sensor over CAN: the `ft` backend `robotous-rft` (a plugin).

It reaches vfd-hal only through its entry point (`vfd_hal.backends`: `ft.robotous-rft`).
While INACTIVE, `read()` asks for one sample (command 0x0A); `activate()` starts the
sensor's continuous output (0x0B, 200 Hz by default) and each `read()` then takes every
complete two-frame response that has arrived (at most `_DRAIN_LIMIT` frames per read, so a
flood cannot hold it) and returns the newest, however slowly the caller reads. A sample is
stamped with its arrival time (the CAN frame's receive timestamp, mapped onto the device
clock), and the staleness check uses that arrival time: when the newest sample is older
than `timeout_s`, `read()` waits at most `timeout_s` for a new one, then raises
`DeviceTimeout`. `deactivate()` and `close()` stop the output (0x0C). Overload bits,
malformed frames and bus failures raise `DeviceFault`. Protocol sources:
`vfd_robotous_rft.protocol`. Params (the nested `emulator` model on `EmulatorParams`) and
the bus come from vfd-hal's shared CAN helpers (`vfd_hal.emulation`), which any plugin may
use.
"""

from __future__ import annotations

import time

import can
from pydantic import Field, field_validator, model_validator

from vfd_hal.device import ForceTorqueSensor
from vfd_hal.emulation import (
    CanBusParams,
    EmulatorParams,
    drain_can,
    moved_to_emulator,
    open_can_bus,
)
from vfd_hal.errors import DeviceFault, DeviceTimeout
from vfd_hal.types import Header, Wrench
from vfd_robotous_rft import protocol as p
from vfd_robotous_rft.emulator import RftEmulator

_DRAIN_LIMIT = 4096  # frames taken at most per read (a flood cannot hold a read)
_PARTIAL = ("partial",)  # _recv_field: a frame arrived but completes no response yet


class RftEmulatorParams(EmulatorParams):
    """The `RftEmulator` the driver starts on its own interface and channel."""

    wrench: tuple[float, float, float, float, float, float] = Field(
        (0.0,) * 6, description="the emulator's constant wrench (N, N·m)")
    rate_hz: float = Field(200.0, gt=0.0, le=1000.0,
                           description="the emulator's streaming rate, Hz")


class RobotousRftParams(CanBusParams):
    bitrate: int = Field(1_000_000, gt=0, description="the RFT's CAN rate is fixed at 1 Mbit/s")
    command_id: int = Field(p.DEFAULT_COMMAND_ID, ge=0, le=0x7FF,
                            description="the sensor's receive (command) CAN ID")
    response_ids: tuple[int, int] = Field(p.DEFAULT_RESPONSE_IDS, description="the sensor's "
                                          "two transmit CAN IDs (first, second frame)")
    force_divider: float = Field(p.FORCE_DIVIDER, gt=0.0, description="counts per N")
    torque_divider: float = Field(p.TORQUE_DIVIDER, gt=0.0, description="counts per N·m")
    frame_id: str = Field("ft_sensor", description="frame_id of the published wrenches")
    emulator: RftEmulatorParams | None = Field(
        None, description="start an RFT emulator in-process on the same bus (interface "
        "virtual or socketcan); absent or null: the real sensor")

    moved_keys = moved_to_emulator(emulator_wrench="wrench", emulator_rate_hz="rate_hz")

    @field_validator("response_ids")
    @classmethod
    def _ids_in_range(cls, v: tuple[int, int]) -> tuple[int, int]:
        if not all(0 <= i <= 0x7FF for i in v) or v[0] == v[1]:
            raise ValueError(f"response_ids must be two different 11-bit IDs, got {v}")
        return v

    @model_validator(mode="after")
    def _check_ids(self) -> RobotousRftParams:
        if self.command_id in self.response_ids:
            raise ValueError(f"command_id {self.command_id:#x} must differ from response_ids")
        return self


class RobotousRft(ForceTorqueSensor):
    """Robotous RFT series 6-axis F/T sensor (CAN version)."""

    summary = "Robotous RFT series F/T sensor over python-can"  # shown by `vfd backends`

    Params = RobotousRftParams

    def __init__(self, params=None, context=None) -> None:
        super().__init__(params, context)
        self.params: RobotousRftParams
        self._bus: can.BusABC | None = None
        self._emulator: RftEmulator | None = None
        self._streaming = False
        self._pending_first: bytes | None = None
        self._latest: p.FtSample | None = None
        self._latest_wall = 0.0  # arrival of the newest sample (CAN timestamp, time.time())
        self._seq = 0
        self.product_name = ""
        self.serial = ""
        self.firmware = ""

    @property
    def emulator(self) -> RftEmulator | None:
        return self._emulator

    # -- lifecycle hooks -----------------------------------------------------------------
    def _on_configure(self) -> None:
        prm = self.params
        filters = [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in prm.response_ids]
        try:
            self._bus = open_can_bus(prm.interface, prm.channel, bitrate=prm.bitrate,
                                     filters=filters)
        except (can.CanError, OSError, ValueError, ImportError) as exc:
            raise DeviceFault(f"{self._where()}: cannot open the CAN bus: {exc}") from exc
        # a failure below is undone by the base class (_on_close releases what is open)
        if prm.emulator is not None:
            self._emulator = RftEmulator(
                prm.channel, prm.command_id, prm.response_ids, interface=prm.interface,
                rate_hz=prm.emulator.rate_hz)
            self._emulator.set_wrench(prm.emulator.wrench)
            self._emulator.start()
        self._send(p.CMD_FT_CONT_STOP)  # a sensor left streaming by a crashed client
        try:
            self.product_name, self.serial, self.firmware = (
                p.decode_text(self._request(code), code) for code in (
                    p.CMD_GET_PRODUCT_NAME, p.CMD_GET_SERIAL_NUMBER, p.CMD_GET_FIRMWARE_VER))
        except p.ProtocolError as exc:
            raise DeviceFault(f"{self._where()}: malformed response: {exc}") from exc

    def _on_activate(self) -> None:
        self._drain()
        self._latest = None
        self._send(p.CMD_FT_CONT)
        self._streaming = True
        self._latest_wall = time.time()  # the stream gets timeout_s to deliver a sample

    def _on_deactivate(self) -> None:
        self._stop_stream()

    def _on_recover(self) -> None:
        if self._bus is None:
            raise DeviceFault(f"{self._where()}: not connected")
        self._stop_stream()
        self._one_shot()

    def _on_close(self) -> None:
        try:
            if self._bus is not None and self._streaming:
                self._stop_stream()
        except DeviceFault:
            pass  # closing must finish
        finally:
            self._release()

    def _read(self) -> Wrench:
        sample = self._next_streamed() if self._streaming else self._one_shot()
        if sample.overload:
            raise DeviceFault(f"{self._where()}: overload on "
                              + ", ".join(sample.overloaded_axes())
                              + f" (status {sample.overload:#04x})")
        self._seq += 1
        age = max(0.0, time.time() - self._latest_wall)  # stamp at arrival, in device time
        return Wrench(sample.force, sample.torque,
                      Header(self.context.now() - age, self._seq, self.params.frame_id))

    # -- protocol steps ------------------------------------------------------------------
    def _one_shot(self) -> p.FtSample:
        field = self._request(p.CMD_FT_ONCE)
        return self._decode(field)

    def _next_streamed(self) -> p.FtSample:
        self._collect(block_until=None)
        if self._latest is None or time.time() - self._latest_wall > self.params.timeout_s:
            had = self._latest
            self._collect(block_until=time.monotonic() + self.params.timeout_s)
            if self._latest is had:
                raise DeviceTimeout(f"{self._where()}: no F/T data streamed for "
                                    f"{self.params.timeout_s * 1e3:.0f} ms")
        assert self._latest is not None
        return self._latest

    def _collect(self, block_until: float | None) -> None:
        """Take every streamed response already queued and keep the newest; with
        `block_until`, also wait until one new response arrives or the deadline passes."""
        bus = self._require_bus()
        got_new = False
        for _ in range(_DRAIN_LIMIT):
            timeout = 0.0
            if block_until is not None and not got_new:
                timeout = max(0.0, block_until - time.monotonic())
            received = self._recv_field(bus, timeout)
            if received is _PARTIAL:
                continue
            if received is None:
                if timeout == 0.0:
                    return  # queue empty (and, when blocking, the deadline passed)
                continue
            field, arrived = received
            if field[0] in (p.CMD_FT_CONT, p.CMD_FT_ONCE):
                self._latest = self._decode(field)
                self._latest_wall = arrived
                got_new = True

    def _request(self, code: int) -> bytes:
        """Send one command and return the 16-byte response to it within `timeout_s`."""
        bus = self._require_bus()
        self._drain()
        self._send(code)
        deadline = time.monotonic() + self.params.timeout_s
        while (remaining := deadline - time.monotonic()) > 0:
            received = self._recv_field(bus, remaining)
            if received is not None and received is not _PARTIAL and received[0][0] == code:
                self._latest_wall = received[1]
                return received[0]
        raise DeviceTimeout(f"{self._where()}: no response to command {code:#04x} within "
                            f"{self.params.timeout_s * 1e3:.0f} ms")

    def _recv_field(self, bus: can.BusABC, timeout: float):
        """One frame: None when none came, `_PARTIAL` when it completes no response, else
        the 16-byte field and its arrival time (the second frame's receive timestamp, on
        the time.time() scale)."""
        try:
            msg = bus.recv(timeout=timeout)
        except can.CanError as exc:
            raise DeviceFault(f"{self._where()}: CAN receive failed: {exc}") from exc
        if msg is None:
            return None
        if msg.is_error_frame:
            raise DeviceFault(f"{self._where()}: CAN error frame (ID {msg.arbitration_id:#x})")
        first_id, second_id = self.params.response_ids
        data = bytes(msg.data[: msg.dlc])
        try:
            if msg.arbitration_id == first_id:
                p.join_response(data, bytes(8))  # checks the length only
                self._pending_first = data
            elif msg.arbitration_id == second_id and self._pending_first is not None:
                field = p.join_response(self._pending_first, data)
                self._pending_first = None
                return field, (msg.timestamp or time.time())
        except p.ProtocolError as exc:
            self._pending_first = None
            raise DeviceFault(f"{self._where()}: malformed frame on ID "
                              f"{msg.arbitration_id:#x}: {exc}") from exc
        return _PARTIAL

    def _decode(self, field: bytes) -> p.FtSample:
        try:
            return p.decode_ft(field, self.params.force_divider, self.params.torque_divider)
        except p.ProtocolError as exc:
            raise DeviceFault(f"{self._where()}: malformed response: {exc}") from exc

    def _send(self, code: int) -> None:
        bus = self._require_bus()
        try:
            bus.send(can.Message(arbitration_id=self.params.command_id, data=p.command(code),
                                 is_extended_id=False), timeout=self.params.timeout_s)
        except can.CanError as exc:
            raise DeviceFault(f"{self._where()}: CAN send failed: {exc}") from exc

    def _stop_stream(self) -> None:
        self._streaming = False
        self._send(p.CMD_FT_CONT_STOP)

    def _drain(self) -> None:
        self._pending_first = None
        drain_can(self._require_bus(), max_frames=_DRAIN_LIMIT)

    def _require_bus(self) -> can.BusABC:
        if self._bus is None:
            raise DeviceFault(f"{self._where()}: not connected")
        return self._bus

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
        """Where on the bus (the base class adds the ``ft:robotous-rft`` prefix)."""
        prm = self.params
        return f"{prm.interface}:{prm.channel}, command ID {prm.command_id:#x}"
