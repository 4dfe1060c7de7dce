"""Robotous RFT force/torque sensor over CAN: the `ft` backend `robotous-rft` (a plugin).

It reaches vfd-hal only through its entry point (`vfd_hal.backends`: `ft.robotous-rft`).
While INACTIVE, `read()` asks for one sample (command 0x0A); `activate()` starts the
sensor's continuous output (0x0B) and `read()` then returns the newest streamed sample,
waiting at most `timeout_s` when none is newer than `timeout_s`; `deactivate()` and
`close()` stop the output (0x0C). Overload bits, malformed frames and bus failures raise
`DeviceFault`, a silent sensor `DeviceTimeout`. Protocol sources: `vfd_robotous_rft.protocol`.
"""

from __future__ import annotations

import time

import can
from pydantic import Field, field_validator, model_validator

from vfd_hal.device import ForceTorqueSensor, Params
from vfd_hal.errors import DeviceFault, DeviceTimeout
from vfd_hal.types import Header, Wrench
from vfd_robotous_rft import protocol as p
from vfd_robotous_rft.emulator import RftEmulator

_DRAIN_LIMIT = 4096


class RobotousRftParams(Params):
    interface: str = Field("socketcan", description="python-can interface")
    channel: str = Field("can0", description="python-can channel")
    bitrate: int = Field(1_000_000, gt=0, description="the RFT's CAN rate is fixed at 1 Mbit/s")
    command_id: int = Field(p.DEFAULT_COMMAND_ID, ge=0, le=0x7FF)
    response_ids: tuple[int, int] = p.DEFAULT_RESPONSE_IDS
    timeout_s: float = Field(0.05, gt=0.0, le=5.0)
    force_divider: float = Field(p.FORCE_DIVIDER, gt=0.0, description="counts per N")
    torque_divider: float = Field(p.TORQUE_DIVIDER, gt=0.0, description="counts per N·m")
    frame_id: str = "ft_sensor"
    emulate: bool = False
    emulator_wrench: tuple[float, float, float, float, float, float] = (0.0,) * 6
    emulator_rate_hz: float = Field(200.0, gt=0.0, le=1000.0)

    @field_validator("interface")
    @classmethod
    def _no_multicast(cls, v: str) -> str:
        if v == "udp_multicast":
            raise ValueError("interface 'udp_multicast' is not allowed: it is not loopback-only")
        return v

    @field_validator("response_ids")
    @classmethod
    def _ids_in_range(cls, v: tuple[int, int]) -> tuple[int, int]:
        if not all(0 <= i <= 0x7FF for i in v) or v[0] == v[1]:
            raise ValueError(f"response_ids must be two different 11-bit IDs, got {v}")
        return v

    @model_validator(mode="after")
    def _check(self) -> RobotousRftParams:
        if self.command_id in self.response_ids:
            raise ValueError(f"command_id {self.command_id:#x} must differ from response_ids")
        if self.emulate and self.interface not in ("virtual", "socketcan"):
            raise ValueError(f"emulate: true needs interface virtual or socketcan, not "
                             f"{self.interface!r}")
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
        self._latest_t = 0.0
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
            self._bus = can.Bus(interface=prm.interface, channel=prm.channel,
                                bitrate=prm.bitrate, receive_own_messages=False,
                                can_filters=filters)
        except (can.CanError, OSError, ValueError, ImportError) as exc:
            raise DeviceFault(f"{self._where()}: cannot open the CAN bus: {exc}") from exc
        try:
            if prm.emulate:
                self._emulator = RftEmulator(
                    prm.channel, prm.command_id, prm.response_ids, interface=prm.interface,
                    rate_hz=prm.emulator_rate_hz)
                self._emulator.set_wrench(prm.emulator_wrench)
                self._emulator.start()
            self._send(p.CMD_FT_CONT_STOP)  # a sensor left streaming by a crashed client
            self.product_name = p.decode_text(self._request(p.CMD_GET_PRODUCT_NAME),
                                              p.CMD_GET_PRODUCT_NAME)
            self.serial = p.decode_text(self._request(p.CMD_GET_SERIAL_NUMBER),
                                        p.CMD_GET_SERIAL_NUMBER)
            self.firmware = p.decode_text(self._request(p.CMD_GET_FIRMWARE_VER),
                                          p.CMD_GET_FIRMWARE_VER)
        except p.ProtocolError as exc:
            self._release()
            raise DeviceFault(f"{self._where()}: malformed response: {exc}") from exc
        except BaseException:
            self._release()
            raise

    def _on_activate(self) -> None:
        self._drain()
        self._latest = None
        self._send(p.CMD_FT_CONT)
        self._streaming = True
        self._latest_t = time.monotonic()  # the stream gets timeout_s to deliver a sample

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
        return Wrench(sample.force, sample.torque,
                      Header(self.context.now(), self._seq, self.params.frame_id))

    # -- protocol steps ------------------------------------------------------------------
    def _one_shot(self) -> p.FtSample:
        return self._decode(self._request(p.CMD_FT_ONCE))

    def _next_streamed(self) -> p.FtSample:
        self._collect(block_until=None)
        if self._latest is None or time.monotonic() - self._latest_t > self.params.timeout_s:
            had = self._latest
            self._collect(block_until=time.monotonic() + self.params.timeout_s)
            if self._latest is had:
                raise DeviceTimeout(f"{self._where()}: no F/T data streamed for "
                                    f"{self.params.timeout_s * 1e3:.0f} ms")
        assert self._latest is not None
        return self._latest

    def _collect(self, block_until: float | None) -> None:
        """Take streamed frames: all waiting ones, or until one new sample / the deadline."""
        bus = self._require_bus()
        got_new = False
        for _ in range(_DRAIN_LIMIT):
            if block_until is None:
                timeout = 0.0
            else:
                if got_new:
                    return
                timeout = block_until - time.monotonic()
                if timeout <= 0:
                    return
            field = self._recv_field(bus, timeout)
            if field is None:
                if block_until is None:
                    return
                continue
            if field[0] in (p.CMD_FT_CONT, p.CMD_FT_ONCE):
                self._latest = self._decode(field)
                self._latest_t = time.monotonic()
                got_new = True

    def _request(self, code: int) -> bytes:
        """Send one command and return the 16-byte response to it within `timeout_s`."""
        bus = self._require_bus()
        self._drain()
        self._send(code)
        deadline = time.monotonic() + self.params.timeout_s
        while (remaining := deadline - time.monotonic()) > 0:
            field = self._recv_field(bus, remaining)
            if field is not None and field[0] == code:
                return field
        raise DeviceTimeout(f"{self._where()}: no response to command {code:#04x} within "
                            f"{self.params.timeout_s * 1e3:.0f} ms")

    def _recv_field(self, bus: can.BusABC, timeout: float) -> bytes | None:
        """One frame; returns a complete 16-byte field when it completes a pair."""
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
                return field
        except p.ProtocolError as exc:
            self._pending_first = None
            raise DeviceFault(f"{self._where()}: malformed frame on ID "
                              f"{msg.arbitration_id:#x}: {exc}") from exc
        return None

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
        bus = self._require_bus()
        self._pending_first = None
        for _ in range(_DRAIN_LIMIT):
            if bus.recv(timeout=0.0) is None:
                return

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
        prm = self.params
        return f"ft:robotous-rft ({prm.interface}:{prm.channel}, command ID {prm.command_id:#x})"
